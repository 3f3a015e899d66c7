"""The search objective for every controller: its documented range and order.

- `robustness` is > 0 for every `ok` sample and <= 0 for every failed one, whatever the
  controller: only the quantities the controller bounds count (the IBLF's filter states,
  the BLF's error bounds `kb_i`, the quadratic design's states alone).
- `tracking` orders every constraint failure below every tracking violation below every
  sample that meets the specification.
- The BLF's `margin_z{i}` columns are the minimum over the step ends of `kb_i - |z_i|`,
  recomputed here in numpy from the recorded trajectory (with `b_hat != 1`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import pytest

import iblf_jax as ib
from iblf_jax import metrics as mt
from iblf_jax.search import objective as ob

T, DT, SETTLE = 1.0, 1e-3, 0.5
N = 48


def spec_of(controller: str) -> ib.Spec:
    return ib.Spec.from_times(ib.CASE1, T, DT, SETTLE, controller=controller)


@functools.lru_cache
def batch_fn(spec):
    factored = dataclasses.replace(spec, step="factored")
    return jax.jit(jax.vmap(lambda q: ib.simulate(q, factored)))


def batch(controller: str, seed: int = 0, **fixed) -> dict:
    """`N` samples of a box wide enough that some fail and some stay `ok`."""
    spec = spec_of(controller)
    rng = np.random.default_rng(seed)
    base = ib.default_params(ib.CASE1, controller)
    wide = controller == "quadratic"  # nothing but the states can fail: push them
    draws = {
        "x1_0": rng.uniform(-0.78, 0.78, N) if wide else rng.uniform(-0.5, 0.5, N),
        "x2_0": rng.uniform(-2.4, 2.4, N) if wide else rng.uniform(-0.9, 0.9, N),
        "k1": rng.uniform(0.5, 3.0, N),
        "d_amp": rng.uniform(0.0, 6.0 if wide else 1.5, N),
    }
    draws["x1_0"][:2] = [0.245, 0.245]  # the blf sample (ok, filters past kc)
    draws["x2_0"][:2] = [0.405, 0.405]
    draws["k1"][:2] = [0.9, 0.9]
    p = {k: np.full(N, v, dtype=np.float64) for k, v in base.items()}
    p.update(draws)
    p.update({k: np.full(N, v, dtype=np.float64) for k, v in fixed.items()})
    cols = jax.device_get(batch_fn(spec)({k: np.asarray(v) for k, v in p.items()}))
    cols = {k: np.asarray(v) for k, v in cols.items()}
    return {**cols, **p}


def objective(kind: str, controller: str, **kw) -> ob.Objective:
    return ob.Objective(kind=kind, t_final=T, order=2, controller=controller, **kw)


@pytest.fixture(scope="module", params=["iblf", "blf", "quadratic"])
def sample(request):
    controller = request.param
    fixed = {"b_hat": 1.3} if controller == "blf" else {}
    return controller, batch(controller, **fixed)


@pytest.mark.slow
def test_robustness_is_positive_exactly_for_ok_samples(sample):
    controller, cols = sample
    value = ob.evaluate(objective("robustness", controller), cols)
    ok = cols["status"] == mt.OK
    assert 0 < ok.sum() < N, "the box must hold ok and failed samples"
    assert np.all(value[ok] > 0), value[ok].min()
    assert np.all(value[ok] <= 1)
    assert np.all(value[~ok] <= 0) and np.all(value[~ok] >= -1)


@pytest.mark.slow
def test_robustness_counts_only_the_controllers_bounds(sample):
    """The smallest relative margin over exactly the checked quantities, by hand."""
    controller, cols = sample
    ok = cols["status"] == mt.OK
    value = ob.evaluate(objective("robustness", controller), cols)
    rel = [cols["margin_x1"] / cols["kc1"], cols["margin_x2"] / cols["kc2"]]
    if controller != "quadratic":
        rel.append(cols["margin_u"] / cols["uc"])
    if controller == "iblf":
        rel += [cols["margin_alpha1d"] / cols["kc2"], cols["margin_alpha2d"] / cols["uc"]]
    if controller == "blf":
        rel += [cols[f"margin_z{i}"] / cols[f"kb{i}"] for i in (1, 2, 3)]
        assert "margin_alpha1d" in cols  # recorded, but not a bound of the blf
    np.testing.assert_array_equal(value[ok], np.min(rel, axis=0)[ok])


@pytest.mark.slow
def test_tracking_orders_failures_below_violations_below_feasible(sample):
    controller, cols = sample
    ok = cols["status"] == mt.OK
    tail = cols["z1_tail_max"]
    bound = float(np.median(tail[ok]))  # half the ok samples violate the tracking clause
    value = ob.evaluate(objective("tracking", controller, z1_bound=bound), cols)
    met, violated = ok & (tail < bound), ok & (tail > bound)
    assert met.any() and violated.any() and (~ok).any()
    assert value[~ok].max() < value[violated].min()
    assert value[violated].max() < value[met].min()
    assert np.all(value[~ok] >= -2) and np.all(value[~ok] <= -1)
    assert np.all((value[violated] > -1) & (value[violated] < 0))
    assert np.all(value[met] > 0)
    # earlier failures are worse, as for robustness
    failed = np.flatnonzero(~ok)
    order = np.argsort(cols["t_fail"][failed])
    assert np.all(np.diff(value[failed][order]) >= 0)


def test_tracking_violation_is_monotone_in_the_tail_error():
    tail = np.array([0.5, 1.0, 2.0, 4.0, 1e6])  # bound 1: met, on it, violated ...
    value = ob.tracking_clause(tail, 1.0, np)
    assert value[0] == 0.5 and value[1] == 0.0
    assert np.all(np.diff(value) < 0) and value[-1] > -1


def test_an_undefined_tail_or_margin_is_the_worst_value_never_nan():
    """An undefined tail error (NaN) is the worst tracking violation, -1; an undefined
    constraint margin of an `ok` sample counts as the worst failure, -1 (never NaN, never
    a feasible value). Hand-built columns: every other margin is half its bound."""
    assert ob.tracking_clause(np.array([np.nan, np.inf]), 0.5, np).tolist() == [-1.0, -1.0]
    cols = {"status": np.array([mt.OK, mt.OK]), "t_fail": np.full(2, np.nan),
            "z1_tail_max": np.array([np.nan, 0.25])}  # fmt: skip
    for m, b in ob.bounded("iblf", 2):
        cols[b] = np.full(2, 2.0)
        cols[m] = np.full(2, 1.0)
    tracking = ob.evaluate(objective("tracking", "iblf", z1_bound=0.5), cols)
    assert tracking.tolist() == [-1.0, 0.5]  # min(0.5, r): r = -1 and r = (0.5 - 0.25) / 0.5
    cols["margin_x1"] = np.array([np.nan, 1.0])
    assert ob.evaluate(objective("robustness", "iblf"), cols).tolist() == [-1.0, 0.5]


@pytest.mark.slow
def test_require_ok_metric_ranks_failed_samples_above_every_feasible_one(sample):
    controller, cols = sample
    ok = cols["status"] == mt.OK
    for direction in ("min", "max"):
        obj = objective("metric", controller, metric="z1_max", direction=direction,
                        require_ok=True)  # fmt: skip
        value = ob.evaluate(obj, cols)
        assert value[~ok].min() > value[ok].max()
        assert np.all(value[~ok] >= ob.FAIL_VALUE)


@pytest.mark.slow
def test_blf_error_margins_against_the_recorded_trajectory():
    """`margin_z{i}` = min over step ends of `kb_i - |z_i|` (z_3 = b_hat u - alpha_2d, in
    units of u), recomputed in numpy from every recorded step end."""
    spec = spec_of("blf")
    v = {**ib.default_params(ib.CASE1, "blf"), "b_hat": 1.3, "x1_0": 0.2, "d_amp": 0.4}
    cols, rec = ib.compiled_simulate(spec, 1)(ib.as_params(v, spec))
    cols, rec = jax.device_get(cols), jax.tree.map(np.asarray, rec)
    assert cols["status"] == mt.OK
    t, x, u, ad = rec.t, rec.state.x, rec.state.u, rec.state.alpha_d
    assert len(t) == spec.n_steps + 1
    yd = v["yd_amp"] * np.sin(v["yd_freq"] * t)
    z = [x[:, 0] - yd, x[:, 1] - ad[:, 0], v["b_hat"] * u - ad[:, 1]]
    bound = [v["kb1"], v["kb2"], v["b_hat"] * v["kb3"]]
    want = [(b - np.abs(zi)).min() for zi, b in zip(z, bound, strict=True)]
    want[2] /= v["b_hat"]
    got = [float(cols[f"margin_z{i}"]) for i in (1, 2, 3)]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
