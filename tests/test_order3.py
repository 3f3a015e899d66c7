"""The order-3 example plant of examples/: a user-defined plant runs end to end."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import jax
import numpy as np
import pytest

import iblf_jax as ib
from iblf_jax import metrics as mt
from iblf_jax.batching import batched_rollout


def load_example(relpath: str):
    """A file under examples/, loaded by its path (no sys.path change, nothing registered)."""
    path = Path(__file__).resolve().parents[1] / "examples" / relpath
    spec = importlib.util.spec_from_file_location(f"example_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


EXAMPLE = load_example("order3/plant.py")  # examples/order3/plant.py
ORDER3 = EXAMPLE.ORDER3


def test_order3_names_and_shapes():
    names = ib.param_names(ORDER3)
    for expected in ("k4", "tau3", "p3", "c_theta3", "kc3", "x3_0", "a3", "b"):
        assert expected in names
    assert "margin_alpha3d" in mt.metric_names(ORDER3, "iblf")


@pytest.mark.slow
def test_order3_tracks_and_keeps_its_bounds():
    spec = ib.Spec.from_times(ORDER3, 8.0, 1e-3, 4.0)
    values = ib.default_params(ORDER3)
    cols, rec = ib.compiled_simulate(spec, 10)(ib.as_params(values, spec))
    row = mt.decode(jax.device_get(cols), ORDER3)
    assert row["status"] == "ok"
    assert row["margin_rel_min"] > 0
    # tracking: the tail error is far below the reference amplitude
    assert row["z1_tail_max"] < 0.05 * values["yd_amp"]
    # the recorded states respect their constraints, independently of the metrics
    x = np.asarray(rec.state.x)
    for i in range(3):
        assert np.all(np.abs(x[:, i]) < values[f"kc{i + 1}"])
    # the third network really learns and stays in its ball
    theta3 = np.linalg.norm(np.asarray(rec.state.theta[2]), axis=-1)
    assert theta3.max() > 0 and theta3.max() <= values["c_theta3"] * (1 + 1e-12)


@pytest.mark.slow
def test_the_example_runs_from_a_config(tmp_path):
    """`main(short=True)` registers the plant and runs `plant = "order3"` from a config,
    on the spec (8 s, record every 10 steps) of the test above: no compile of its own."""
    result = EXAMPLE.main(out=tmp_path / "run", short=True)
    assert result.metrics["status"] == "ok" and result.metrics["margin_rel_min"] > 0
    assert ib.get_plant("order3") is ORDER3
    assert (tmp_path / "run" / "trajectory.parquet").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("x1_0", [0.2])
def test_order3_initial_error_breaks_it_and_batches(x1_0):
    """With an initial tracking error the fast filters saturate u (see the plant's note);
    the batched fast path agrees with the single run on it."""
    spec = ib.Spec.from_times(ORDER3, 1.0, 1e-3, 0.5)
    values = dict(ib.default_params(ORDER3), x1_0=x1_0)
    single = mt.decode(
        jax.device_get(ib.compiled_simulate(spec)(ib.as_params(values, spec))), ORDER3
    )
    batch = {k: np.asarray([v, ib.default_params(ORDER3)[k]]) for k, v in values.items()}
    factored = dataclasses.replace(spec, step="factored")
    rows = mt.decode(jax.device_get(batched_rollout(factored)(batch)), ORDER3)
    assert single["status"] != "ok"
    assert rows["status"][0] == single["status"] and rows["status"][1] == "ok"
    assert rows["fail_var"][0] == single["fail_var"]


@pytest.mark.slow
def test_a_redefined_plant_is_not_served_a_stale_compile():
    """Plants compare their f_i by identity, so the per-spec compile cache cannot hand a
    redefined plant of the same name the rollout of the old one."""
    import dataclasses

    faster = dataclasses.replace(ORDER3, drift=lambda x, p: 2.0 * ORDER3.drift(x, p))
    assert faster != ORDER3
    spec_a = ib.Spec.from_times(ORDER3, 0.2, 1e-3, 0.1)
    spec_b = ib.Spec.from_times(faster, 0.2, 1e-3, 0.1)
    values = ib.default_params(ORDER3)
    a = ib.compiled_simulate(spec_a)(ib.as_params(values, spec_a))
    b = ib.compiled_simulate(spec_b)(ib.as_params(values, spec_b))
    assert ib.compiled_simulate(spec_a) is not ib.compiled_simulate(spec_b)
    assert float(a["u_abs_max"]) != float(b["u_abs_max"])
