"""`[simulation] integrator = "tsit5"` (iblf_jax/adaptive.py, docs/design.md §3.9) against
ground truth.

- The pair itself: Tsitouras' order conditions (orders 5 and 4) and the interpolant's
  end values, summed in Python floats.
- The closed loop against the continuous switching loop of `test_projection.py` (its
  numpy Case 1 integrated by scipy's DOP853 at rtol 1e-12 with each catch and release
  of a network as an event): every metric of a row against the same metric computed
  by `test_projection.metrics_of` from the reference's states on the same output grid,
  on a run whose network is caught, released and caught again, a stiff run whose
  networks never reach their balls (`tau2 = 0.005`) and samples of `test_located.py`'s
  batch; the error falls with the tolerance.
- Failures against the located fixed-step RK4 rollout (`test_located.py`'s rows, an
  independent path): the same status, `t_fail` within the audit's tie window.
- A batch against its reversal (bit for bit) and against batches of one sample's copies
  (a lane's row does not depend on when its neighbours finish); float32 against
  float64; `max_steps` as a status; the setting in the config and its fingerprint.

Two batched compiles of 16 lanes (float64, whose runs at rtol 1e-8 and 1e-6 and with a
step cap share one program through `params.program_key`; float32) and a recorded single
run, 1.2 s each, plus test_located's located RK4 rollout (shared with that file, which
runs in the same worker: tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import numpy as np
import pytest
from test_located import _batch, _rows
from test_located import _spec as located_spec
from test_projection import metrics_of, switching_reference

import iblf_jax as ib
from iblf_jax import adaptive
from iblf_jax import metrics as mt
from iblf_jax.batching import batch_sharding, batched_rollout, run_padded
from iblf_jax.config import load_config, parse_config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.lane_pool import pool_rollout, pool_size, shrunk
from iblf_jax.params import program_key, with_traced
from iblf_jax.status import OK_LABEL
from iblf_jax.steps import tsit5
from iblf_jax.sweep.store import fingerprint

T_FINAL, DT, SETTLE = 1.2, 1e-3, 0.5
FAILING = (4, 47, 61)  # of `test_located._batch()`: infeasible at 0.03-0.07 s
CAUGHT = (8, 12, 20, 28)  # caught (theta1 on its ball), 28 also released early
SWITCHING, STIFF = 0, 1  # the lanes of the two constructed runs


def _spec(rtol=1e-8, dtype="float64", settle=SETTLE, **kw):
    return ib.Spec.from_times(ib.CASE1, T_FINAL, DT, settle, projection="located",
                              integrator="tsit5", rtol=rtol, atol=rtol, dtype=dtype,
                              **kw)  # fmt: skip


@functools.cache
def lanes() -> dict[str, np.ndarray]:
    """16 lanes: the switching run of test_projection (`c_theta1 = 0.2`: caught at
    0.046 s, released at 1.04 s, caught again past 1.2 s), a stiff run without switches,
    and 14 samples of test_located's batch (3 of them failing early)."""
    batch = _batch()
    rest = [*FAILING, *CAUGHT]
    rest += [i for i in range(64) if i not in rest][: 14 - len(rest)]
    values = {k: v[rest] for k, v in batch.items()}
    nominal = ib.default_params(ib.CASE1)
    first = [dict(nominal, c_theta1=0.2), dict(nominal, c_theta1=1e3, c_theta2=1e3,
                                                 tau1=0.01, tau2=0.005)]  # fmt: skip
    return {k: np.concatenate([[f[k] for f in first], v]) for k, v in values.items()}


@functools.lru_cache(maxsize=8)
def _batched(key):
    """One program per `program_key`: the tolerances and the step cap are arguments."""
    each = lambda p, traced: adaptive.evaluations(p, with_traced(key, traced))  # noqa: E731
    return jax.jit(jax.vmap(each, in_axes=(0, None)))


def run(spec, values=None) -> dict[str, np.ndarray]:
    values = lanes() if values is None else values
    dtype = spec.jnp_dtype
    key, traced = program_key(spec)
    values = {k: np.asarray(v, dtype) for k, v in values.items()}
    cols = jax.device_get(_batched(key)(values, traced))
    out = mt.decode({k: np.asarray(v) for k, v in cols.items()}, spec.plant)
    return {**out, "attempts": np.asarray(cols["attempts"])}


@functools.cache
def rows(rtol: float = 1e-8, dtype: str = "float64", max_steps: int | None = None):
    kw = {} if max_steps is None else {"max_steps": max_steps}
    return run(_spec(rtol, dtype, **kw))


def lane_params(i: int) -> dict[str, float]:
    return {k: float(v[i]) for k, v in lanes().items()}


@functools.cache
def truth(i: int) -> dict[str, float]:
    """The metrics of lane `i` from the switching reference on the output grid."""
    P = lane_params(i)
    t_eval = np.round(np.arange(round(T_FINAL / DT) + 1) * DT, 12)
    ys, switches = switching_reference(P, t_eval)
    return metrics_of(ys, P, DT, SETTLE) | {"switches": len(switches)}


# ---------------------------------------------------------------------------------------
# The pair.


def test_tableau_order_conditions_and_interpolant():
    """Orders 5 (solution) and 4 (embedded) by the conditions on `b`, `c`, `A` (trees up
    to order 4 in full, the bushy and tall trees of order 5); the interpolant is 0 at
    the start, `b` at the end, its derivative the first stage's rate at the start."""
    c = np.array(tsit5.C)
    a = np.zeros((7, 7))
    for s, row in enumerate(tsit5.A):
        a[s + 1, : len(row)] = row
    np.testing.assert_allclose(a.sum(axis=1), c, atol=1e-14)  # row sums
    for b, order in ((np.array(tsit5.B), 5), (np.array(tsit5.B_HAT), 4)):
        conds = [(b.sum(), 1.0), (b @ c, 1 / 2), (b @ c**2, 1 / 3), (b @ a @ c, 1 / 6),
                 (b @ c**3, 1 / 4), (b @ (c * (a @ c)), 1 / 8), (b @ a @ c**2, 1 / 12),
                 (b @ a @ a @ c, 1 / 24)]  # fmt: skip
        if order == 5:
            conds += [(b @ c**4, 1 / 5), (b @ a @ a @ a @ c, 1 / 120)]
        for got, want in conds:
            assert abs(got - want) < 1e-13, (order, got, want)
    assert abs(np.array(tsit5.B_HAT) @ c**4 - 1 / 5) > 1e-4  # the embedded pair is only 4th
    P = np.polynomial.polynomial
    np.testing.assert_allclose(P.polyval(1.0, tsit5.DENSE.T), tsit5.B, atol=1e-13)
    assert np.all(P.polyval(0.0, tsit5.DENSE.T) == 0)
    np.testing.assert_allclose(P.polyval(0.0, tsit5.DENSE_RATE.T), np.eye(7)[0], atol=1e-14)
    np.testing.assert_allclose(P.polyval(1.0, tsit5.DENSE_RATE.T), np.eye(7)[6], atol=1e-13)


# ---------------------------------------------------------------------------------------
# Against the continuous switching loop (scipy DOP853 with the switches as events).

COMPARED = ("margin_x1", "margin_x2", "margin_u", "margin_alpha1d", "margin_alpha2d",
            "margin_rel_min", "z1_max", "z1_tail_max", "z1_tail_rms", "z1_iae",
            "theta1_ratio_max", "theta2_ratio_max", "f_err1_tail_max", "f_err2_tail_max",
            "u_abs_max", "u_rms", "filter_err1_max", "filter_err2_max")  # fmt: skip


AUDITED = (*(k for k in COMPARED if k.startswith("margin_")), "z1_tail_max")


def worst_error(r, i: int, names=COMPARED) -> tuple[float, str]:
    ref = truth(i)
    errs = {k: abs(float(r[k][i]) - ref[k]) / max(1.0, abs(ref[k])) for k in names}
    worst = max(errs, key=errs.get)
    return errs[worst], worst


@pytest.mark.slow
@pytest.mark.parametrize("lane", [SWITCHING, STIFF, 2 + len(FAILING) + 3])
def test_rows_match_the_switching_reference(lane):
    """Every metric (relative to max(1, |value|)) within 2e-6 at rtol = atol = 1e-8, on
    the switching run (its network caught and released), the stiff run and a caught and
    released sample of test_located's batch (sample 28). Measured: see the printout."""
    r = rows()
    assert r["status"][lane] == OK_LABEL
    err, name = worst_error(r, lane)
    print(f"lane {lane}: worst {name} {err:.2e}, switches {truth(lane)['switches']}, "
          f"attempts {r['attempts'][lane]}")  # fmt: skip
    if lane != STIFF:
        assert truth(lane)["switches"] >= 2  # caught and released
    else:
        assert truth(lane)["switches"] == 0
    assert err < 2e-6


@pytest.mark.slow
def test_error_follows_the_tolerance():
    """From rtol = atol = 1e-6 to 1e-8 the worst error of the audited metrics (margins,
    `z1_tail_max`) of the switching run and of the stiff run falls by more than 10
    (a step error about proportional to the tolerance). (The number of steps is not
    monotone in the tolerance on the samples whose weights ride their balls: measured
    more attempts at 1e-6 than at 1e-8 on 5 of the 16 lanes, docs/design.md §3.9.)"""
    loose, tight = rows(1e-6), rows()
    for lane in (SWITCHING, STIFF):
        e_loose, _ = worst_error(loose, lane, AUDITED)
        e_tight, _ = worst_error(tight, lane, AUDITED)
        print(f"lane {lane}: worst audited error {e_loose:.2e} (1e-6), {e_tight:.2e} (1e-8)")
        assert e_loose < 1e-5
        assert e_loose / e_tight > 10
    assert tight["attempts"][SWITCHING] > loose["attempts"][SWITCHING]


# ---------------------------------------------------------------------------------------
# Failures, against the fixed-step located RK4 rollout.


@pytest.mark.slow
def test_failures_match_the_located_rk4_rollout():
    """The three early failures of test_located's batch: the same status and failing
    variable as the located RK4 step at dt = 1e-3 over 1 s (test_located's own rows), and
    `t_fail` within the audit's tie window of two steps, no later than RK4's (which
    reports the end of its failing step)."""
    r = rows()
    rk4 = _rows(located_spec(), _batch())
    for lane, i in enumerate(FAILING, start=2):
        assert r["status"][lane] == rk4["status"][i] != OK_LABEL
        assert r["fail_var"][lane] == rk4["fail_var"][i]
        assert rk4["t_fail"][i] - 2 * DT <= r["t_fail"][lane] <= rk4["t_fail"][i] + 1e-12


# ---------------------------------------------------------------------------------------
# The batch.


@pytest.mark.slow
def test_a_row_does_not_depend_on_its_neighbours():
    """The batch reversed, bit for bit; and a lane alone (its parameters copied into all
    16 lanes, every lane finishing together) against the same lane in the mixed batch,
    where its neighbours finish or fail at other times."""
    r = rows()
    flipped = run(_spec(), {k: v[::-1].copy() for k, v in lanes().items()})
    for name in ("status", "t_fail", *mt.metric_names(ib.CASE1, "iblf")):
        np.testing.assert_array_equal(r[name], flipped[name][::-1], err_msg=name)
    for lane in (SWITCHING, 2):  # an ok lane and a failing one
        alone = run(_spec(), {k: np.full(16, v[lane]) for k, v in lanes().items()})
        for name in ("status", "t_fail", *mt.metric_names(ib.CASE1, "iblf")):
            np.testing.assert_array_equal(alone[name], r[name][lane], err_msg=name)


@pytest.mark.slow
def test_float32_follows_float64():
    """float32 at rtol = atol = 1e-5: margins within 1e-4 of float64 (relative to their
    bounds) where both are ok, and the same statuses."""
    f64, f32 = rows(1e-6), rows(1e-5, "float32")
    np.testing.assert_array_equal(f32["status"], f64["status"])
    ok = f64["status"] == OK_LABEL
    for name in ("margin_x1", "margin_x2", "margin_u", "z1_tail_max"):
        np.testing.assert_allclose(f32[name][ok], f64[name][ok], atol=1e-4, err_msg=name)


@pytest.mark.slow
def test_max_steps_is_a_status():
    """With `max_steps` below what some lanes need, those lanes (and only those) end with
    status `max_steps` and `t_fail` the time reached (< t_final); the others' rows are
    those of the unlimited run bit for bit."""
    full = rows(1e-6)
    cap = int(np.median(full["attempts"][full["status"] == OK_LABEL]))
    capped = rows(1e-6, max_steps=cap)
    over = (full["status"] == OK_LABEL) & (full["attempts"] > cap)
    assert 1 <= over.sum() < 16
    assert np.all(capped["status"][over] == "max_steps")
    assert np.all((capped["t_fail"][over] > 0) & (capped["t_fail"][over] < T_FINAL))
    for name in ("status", "t_fail", *mt.metric_names(ib.CASE1, "iblf")):
        np.testing.assert_array_equal(capped[name][~over], full[name][~over], err_msg=name)


def _pool_cases() -> dict[str, np.ndarray]:
    """48 samples: the 16 lanes, then 32 more of test_located's batch (from 47 to about
    700 attempts each at rtol 1e-6: they finish in different segments of the pool)."""
    batch, first = _batch(), lanes()
    rest = [i for i in range(64) if i not in (*FAILING, *CAUGHT)][14 : 14 + 32]
    return {k: np.concatenate([v, batch[k][rest]]) for k, v in first.items()}


@pytest.mark.slow
@pytest.mark.parametrize("max_steps", [None, 150])
def test_a_pool_of_lanes_refilled_as_samples_finish_gives_the_one_loops_rows(max_steps):
    """`lane_pool`: 48 samples on one device (lane blocks of 16) through
    `batching.run_padded` (what a sweep's chunk runs: a pool of 16 lanes, refilled
    between segments of 32 attempts as samples finish) and on a pool of 32 that shrinks
    to 16 once nothing waits, against `batched_rollout`'s one vmapped loop over all 48 on
    the same device: every column bit for bit; with `max_steps = 150` some samples stop
    short (status `max_steps`) inside a segment."""
    spec = _spec(rtol=1e-6, **({} if max_steps is None else {"max_steps": max_steps}))
    cases = {k: np.asarray(v, spec.jnp_dtype) for k, v in _pool_cases().items()}
    device = jax.devices()[:1]
    sharding, size = batch_sharding(48, device)
    assert size == 48 and batch_sharding(1, device)[1] == 16
    one = jax.device_get(batched_rollout(spec)(jax.device_put(cases, sharding)))
    shard = lambda m: batch_sharding(m, device)  # noqa: E731
    pools = {"run_padded": run_padded(spec, cases, 48, device),
             "pool of 32": pool_rollout(spec, cases, shard, pool=32)}  # fmt: skip
    if max_steps is not None:
        stopped = np.asarray(one["status"]) == mt.MAX_STEPS
        assert 3 <= stopped.sum() < 40
    for label, cols in pools.items():
        assert set(cols) == set(one), label
        for name, want in one.items():
            np.testing.assert_array_equal(np.asarray(cols[name]), np.asarray(want),
                                          err_msg=f"{label}: {name}")  # fmt: skip


def test_pool_sizes():
    """A quarter of the batch in whole blocks (at least one block, at most the batch);
    shrunk by halves rounded up to whole blocks while the half holds the running lanes."""
    assert [pool_size(n, 32) for n in (32, 64, 128, 1024, 1056)] == [32, 32, 32, 256, 288]
    assert pool_size(48, 16) == 16
    assert shrunk(256, 100, 32) == 128 and shrunk(256, 40, 32) == 64
    assert shrunk(256, 3, 32) == 32 and shrunk(96, 10, 32) == 32  # 96, 64, 32
    assert shrunk(288, 150, 32) == 160 and shrunk(288, 161, 32) == 288
    assert shrunk(128, 128, 32) == 128


# ---------------------------------------------------------------------------------------
# The record of a single run.


@pytest.mark.slow
def test_recorded_run_on_the_output_grid():
    """`simulate_recorded` of the switching run: the states every 0.1 s on the
    interpolant within 1e-6 of the switching reference, and the row equal (to rounding)
    to the batched row of the same lane."""
    spec = _spec()
    P = lane_params(SWITCHING)
    metrics, rec = ib.compiled_simulate(spec, record_every=100)(ib.as_params(P, spec))
    rec = jax.tree.map(np.asarray, rec)
    assert np.allclose(rec.t, np.arange(13) * 0.1) and np.all(rec.alive)
    want, _ = switching_reference(P, np.round(rec.t, 12))
    got = np.concatenate([rec.state.x, rec.state.u[:, None], rec.state.alpha_d,
                          *rec.state.theta], axis=1)  # fmt: skip
    assert np.abs(got - want).max() < 1e-6
    r = rows()
    for name in mt.metric_names(ib.CASE1, "iblf"):
        np.testing.assert_allclose(float(metrics[name]), r[name][SWITCHING], rtol=1e-10,
                                   atol=1e-13, err_msg=name)  # fmt: skip


# ---------------------------------------------------------------------------------------
# The setting.


def test_tolerances_are_arguments_of_one_program():
    """`params.program_key`: tsit5 specs that differ only in `rtol`, `atol`, `max_steps`,
    `settle_time` or `t_final` have one key, and the values come back while tracing; a fixed step's
    key ignores the three (it reads none of them); anything else still makes a new key."""
    a = _spec(rtol=1e-8)
    b = dataclasses.replace(_spec(rtol=1e-6, max_steps=77, settle=0.2), n_steps=900)
    assert b.n_steps != a.n_steps
    (key_a, _), (key_b, traced_b) = program_key(a), program_key(b)
    assert key_a == key_b and hash(key_a) == hash(key_b)
    want = {"settle_steps": 200, "n_steps": 900, "rtol": 1e-6, "atol": 1e-6, "max_steps": 77}
    assert traced_b == want
    back = with_traced(key_b, traced_b)
    assert (back.rtol, back.atol, back.max_steps, back.settle_steps) == (1e-6, 1e-6, 77, 200)
    assert program_key(_spec(dtype="float32"))[0] != key_a
    fixed = [dataclasses.replace(a, integrator="rk4", rtol=r) for r in (1e-3, 1e-9)]
    assert program_key(fixed[0]) == program_key(fixed[1])
    assert program_key(fixed[0])[1] == {"settle_steps": a.settle_steps, "n_steps": 1200}
    assert program_key(fixed[0], horizon=False)[1] == {"settle_steps": a.settle_steps}


def test_setting_and_fingerprint(tmp_path):
    """`rtol`, `atol`, `max_steps`: defaults filled for tsit5 only, written to the
    resolved config (and so in its fingerprint) for tsit5 only, refused for a fixed step
    and for a projection other than located, each in one line."""
    raw = {"name": "t", "plant": "case1",
           "simulation": {"t_final": 1.0, "settle_time": 0.5, "projection": "located"}}  # fmt: skip
    sim = raw["simulation"]
    rk4 = parse_config(raw)
    new = parse_config({**raw, "simulation": {**sim, "integrator": "tsit5"}})
    tight = parse_config({**raw, "simulation": {**sim, "integrator": "tsit5", "rtol": 1e-8}})
    assert "rtol" not in to_toml(rk4) and "max_steps" not in to_toml(rk4)
    assert "rtol = 1e-06" in to_toml(new) and "max_steps = " in to_toml(new)
    assert len({fingerprint(to_toml(c)) for c in (rk4, new, tight)}) == 3
    spec = tight.spec()
    assert (spec.integrator, spec.rtol, spec.atol) == ("tsit5", 1e-8, 1e-6)
    path = tmp_path / "c.toml"
    path.write_text(to_toml(tight))
    assert load_config(path) == tight
    with pytest.raises(ValueError, match=r"^simulation.rtol = 1e-08: applies to integrator "
                                         r"= \"tsit5\" only, not 'rk4'$"):  # fmt: skip
        parse_config({**raw, "simulation": {**sim, "rtol": 1e-8}})
    with pytest.raises(ValueError, match=r"^simulation.projection = 'frozen': integrator"):
        parse_config({**raw, "simulation": {**sim, "integrator": "tsit5",
                                            "projection": "frozen"}})  # fmt: skip
    with pytest.raises(ValueError, match="max_steps"):
        parse_config({**raw, "simulation": {**sim, "integrator": "tsit5", "max_steps": 0}})
    with pytest.raises(IblfError, match="located"):
        ib.Spec(ib.CASE1, integrator="tsit5")
    assert dataclasses.replace(spec, rtol=1e-9) != spec  # a new compile, a new folder
    assert math.isfinite(spec.t_final)
