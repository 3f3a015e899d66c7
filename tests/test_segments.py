"""Failed lanes dropped between segments of the horizon (`sweep/segments.py`,
`[sweep] drop_failed`): the segmented rollout against the one scan, row for row, for the
frozen and the located projection, through the sweep, and the setting."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import iblf_jax as ib
from iblf_jax import metrics as mt
from iblf_jax.batching import batch_sharding, batched_rollout, run_padded
from iblf_jax.config import parse_config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.sweep import segments
from iblf_jax.sweep.chunks import sample_table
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
# The located projection, through the sweep (`sweep.drop_failed = true`).

SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64",
       "projection": "located", "audit": 0}  # fmt: skip
# Small balls (the networks reach and leave them), fast filters, initial errors near the
# barrier (kc1 varied with x1_0) and small input bounds: many samples fail early, some
# later, the rest are ok.
VARY = {
    "c_theta1": {"low": 0.05, "high": 0.6},
    "p1": {"low": 5.0, "high": 40.0},
    "tau2": {"low": 0.005, "high": 0.05},
    "x1_0": {"low": -0.78, "high": 0.78},
    "kc1": {"low": 0.55, "high": 1.0},
    "uc": {"low": 1.0, "high": 10.0},
}


def located_config(drop_failed: bool, name="seg"):
    sweep = {"samples": 64, "chunk_size": 64, "vary": VARY, "drop_failed": drop_failed}
    return parse_config({"name": name, "plant": "case1", "simulation": SIM, "sweep": sweep})


def test_a_located_sweep_with_failed_lanes_dropped_gives_the_one_scans_rows(tmp_path, monkeypatch):
    """64 samples in one chunk (2 devices of 32 lanes), 35 of which fail (17 at t = 0,
    the others by 0.13 s), so the batch is compacted to 32 lanes on the way: the sweep's
    rows against `batching.run_padded`'s one scan of the same samples. Status,
    `fail_var` and `t_fail` equal; the metrics to float64 rounding (here they are equal
    bit for bit, but a sample in another slot of a smaller batch may round differently by
    an ulp: measured on another located batch, one sample's `f_err1_tail_max`); and
    uncompacted, the segments are the one scan bit for bit."""
    cfg = located_config(True)
    spec = cfg.spec()
    table = sample_table(cfg)
    params = {k: table[k].to_numpy() for k in spec.param_names}
    one_scan = run_padded(spec, params, 64)
    ok = one_scan["status"] == mt.OK
    assert 8 <= ok.sum() <= 32  # some survive, few enough to fit 32 lanes
    t_fail = one_scan["t_fail"][~ok]
    assert np.any(t_fail == 0) and np.any(t_fail > 0.05)  # at t = 0 and later

    sizes = spy_sizes(monkeypatch)
    rows = read_rows(run_sweep(cfg, tmp_path / "s", quiet=True, report=False))
    assert sizes[0] == 64 and sizes[-1] == 32 and set(sizes) == {32, 64}  # compacted
    decoded = mt.decode(one_scan, spec.plant)
    for k in decoded:
        got, want = rows[k].to_numpy(), np.asarray(decoded[k])
        if k in EXACT or k == "status":
            np.testing.assert_array_equal(got, want, err_msg=k)
        else:
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15, err_msg=k)

    with monkeypatch.context() as m:
        m.setattr(segments, "BUCKETS", (1.0,))
        whole = run_padded(spec, params, 64, drop_failed=True)
    for k in one_scan:
        np.testing.assert_array_equal(whole[k], one_scan[k], err_msg=f"uncompacted: {k}")


def test_drop_failed_is_in_the_fingerprint_only_when_on(tmp_path):
    off, on = located_config(False), located_config(True)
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
    ],
)
def test_bad_drop_failed_settings_are_refused(sweep, simulation, message):
    raw = {"name": "b", "plant": "case1", "simulation": {**SIM, **simulation},
           "sweep": {"samples": 4, "vary": {"k1": {"low": 0.2, "high": 1.0}}, **sweep}}  # fmt: skip
    with pytest.raises(IblfError, match=message):
        parse_config(raw)
