"""Failed lanes dropped between segments of the horizon (`segments.py`,
`[sweep] drop_failed`): the segmented rollout against the one scan, row for row, through
the sweep, and the setting (the located projection: `test_located.py`)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import iblf_jax as ib
from iblf_jax import metrics as mt
from iblf_jax import segments
from iblf_jax.batching import batch_sharding, batched_rollout
from iblf_jax.config import parse_config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.sweep.runner import read_rows, run_sweep
from iblf_jax.sweep.store import fingerprint

EXACT = ("status", "fail_var", "t_fail")


def spy_sizes(monkeypatch) -> list[int]:
    """The batch size of every segment run from here on."""
    sizes, real = [], segments._segment

    def spy(spec, length, mesh=None):
        run = real(spec, length, mesh)
        return lambda carry, p, start: sizes.append(len(carry.status.code)) or run(carry, p, start)

    monkeypatch.setattr(segments, "_segment", spy)
    return sizes


def test_segment_plan_has_one_length_where_a_divisor_allows():
    assert segments.segment_plan(400, 4) == [(0, 100), (100, 100), (200, 100), (300, 100)]
    plan = segments.segment_plan(32_000)  # the main job: 16 segments of 2000
    assert {n for _, n in plan} == {2000} and len(plan) == 16
    plan = segments.segment_plan(1009, 4)  # a prime: the remainder last
    assert sum(n for _, n in plan) == 1009 and [s for s, _ in plan] == [0, 253, 506, 759]
    assert segments.segment_plan(3, 16) == [(0, 1), (1, 1), (2, 1)]


@pytest.mark.slow
def test_segmented_rollout_equals_unsegmented_row_for_row(monkeypatch):
    """Case 1 (float32), 64 lanes: 26 outside their barrier at t = 0, 6 with a small
    input bound that fail within 0.07 s, the rest ok, in 4 segments of 0.1 s. Uncompacted,
    and compacted (64 lanes, then 32), every column equals `vmap(simulate)` bit for bit.
    With the batch shuffled, status, `fail_var` and `t_fail` are equal and the metrics to
    float32 rounding: in another slot XLA:CPU may round a sample differently by an ulp
    (measured: one `z1_tail_rms` of 64), as the unsegmented rollout does (`test_sweep.py`,
    "other slots: equal to rounding")."""
    spec = ib.Spec.from_times(ib.CASE1, 0.4, 1e-3, 0.2, dtype="float32", step="factored")
    base = ib.default_params(ib.CASE1)
    rng = np.random.default_rng(0)
    n = 64
    values = {k: np.full(n, v) for k, v in base.items()}
    values["k1"] = base["k1"] * rng.uniform(0.9, 1.1, n)
    values["x1_0"][:26] = 1.2 * base["kc1"]  # fails at t = 0
    values["uc"][26:32] = [2.0, 3.0, 4.0] * 2  # saturates: fails at about 0.02..0.06 s
    params = {k: np.asarray(v, spec.jnp_dtype) for k, v in values.items()}
    sharding, size = batch_sharding(n)
    assert size == n
    plain = jax.device_get(batched_rollout(spec)(jax.device_put(params, sharding)))
    status, t_fail = np.asarray(plain["status"]), np.asarray(plain["t_fail"])
    assert (status[:32] != mt.OK).all() and (status[32:] == mt.OK).all()
    assert (t_fail[:26] == 0).all() and ((t_fail[26:32] > 0) & (t_fail[26:32] < 0.1)).all()

    def check(cols, want, label, exact=True):
        for k in want:
            a, b = np.asarray(cols[k]), np.asarray(want[k])
            if exact or k in EXACT:
                np.testing.assert_array_equal(a, b, err_msg=f"{label}: {k}")
            else:
                np.testing.assert_allclose(a, b, rtol=1e-6, atol=0, err_msg=f"{label}: {k}")

    sizes = spy_sizes(monkeypatch)
    with monkeypatch.context() as m:
        m.setattr(segments, "BUCKETS", (1.0,))
        got = segments.segmented_rollout(spec, params, batch_sharding, segments=4)
        check(got, plain, "uncompacted")
    assert sizes == [64] * 4
    sizes.clear()
    got = segments.segmented_rollout(spec, params, batch_sharding, segments=4)
    assert sizes == [64, 32, 32, 32]
    check(got, plain, "compacted")
    perm = rng.permutation(n)
    shuffled = segments.segmented_rollout(
        spec, {k: v[perm] for k, v in params.items()}, batch_sharding, segments=4
    )
    check(shuffled, {k: np.asarray(v)[perm] for k, v in plain.items()}, "shuffled", False)


# ---------------------------------------------------------------------------------------
# Through the sweep (`sweep.drop_failed = true`); the located projection is in
# `test_located.py`.

# The result-folder tests' simulation and chunk size (a compiled batch of 32 lanes).
SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64", "audit": 0}
# Initial errors near the barrier (kc1 varied with x1_0) and small input bounds: many
# samples fail early, some later, the rest are ok.
VARY = {
    "x1_0": {"low": -0.78, "high": 0.78},
    "kc1": {"low": 0.55, "high": 1.0},
    "tau1": {"low": 0.001, "high": 0.3, "scale": "log"},
    "uc": {"low": 1.0, "high": 10.0},
}


def sweep_config(drop_failed: bool, samples=64, chunk=4, simulation=SIM):
    sweep = {"samples": samples, "chunk_size": chunk, "vary": VARY, "drop_failed": drop_failed}
    return parse_config({"name": "seg", "plant": "case1", "simulation": simulation,
                         "sweep": sweep})  # fmt: skip


@pytest.mark.slow
def test_a_sweep_with_failed_lanes_dropped_gives_the_same_rows(tmp_path, monkeypatch):
    """16 chunks of 4 samples (32 lanes): every chunk runs in segments, and the rows equal
    a plain sweep's (status, `fail_var`, `t_fail` exactly, the metrics to rounding)."""
    plain = read_rows(run_sweep(sweep_config(False), tmp_path / "a", quiet=True, report=False))
    assert 0 < (plain["status"] != "ok").sum() < len(plain)
    sizes = spy_sizes(monkeypatch)
    cfg = sweep_config(True)
    rows = read_rows(run_sweep(cfg, tmp_path / "b", quiet=True, report=False))
    chunks_run = len(plain) // 4
    assert len(sizes) >= chunks_run and set(sizes) == {32}  # segments ran, in whole blocks
    for k in plain.columns:
        got, want = rows[k].to_numpy(), plain[k].to_numpy()
        if k in (*EXACT, "sample_id") or got.dtype == object:
            np.testing.assert_array_equal(got, want, err_msg=k)
        else:
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15, err_msg=k)


def test_drop_failed_is_in_the_fingerprint_only_when_on(tmp_path):
    off, on = sweep_config(False), sweep_config(True)
    assert "drop_failed" not in to_toml(off)  # older configs keep their fingerprint
    assert "drop_failed = true" in to_toml(on)
    assert fingerprint(to_toml(on)) != fingerprint(to_toml(off))
    path = tmp_path / "c.toml"
    path.write_text(to_toml(on))
    from iblf_jax.config import load_config

    assert load_config(path) == on


@pytest.mark.parametrize(
    ("sweep", "simulation", "message"),
    [
        ({"drop_failed": "yes"}, {}, "sweep.drop_failed"),
        ({"drop_failed": True}, {"coarse_dt": 4e-3, "coarse_from": 0.2}, "graded step"),
        (
            {"drop_failed": True},
            {"integrator": "tsit5", "projection": "located"},
            "already drop every finished sample",
        ),
    ],
)
def test_bad_drop_failed_settings_are_refused(sweep, simulation, message):
    raw = {"name": "b", "plant": "case1", "simulation": {**SIM, **simulation},
           "sweep": {"samples": 4, "vary": {"k1": {"low": 0.2, "high": 1.0}}, **sweep}}  # fmt: skip
    with pytest.raises(IblfError, match=message):
        parse_config(raw)
