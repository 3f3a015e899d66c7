"""`projection = "located"` (iblf_jax/located.py): the event instants, the batched step
against single runs, and against the frozen step where nothing switches.

Its accuracy against the continuous switching loop is in `test_projection.py`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

import iblf_jax as ib
from iblf_jax import closed_loop, integrate, located, segments
from iblf_jax import metrics as mt
from iblf_jax.batching import batched_rollout, run_padded
from iblf_jax.status import OK_LABEL

T_FINAL = 1.0


def _batch(n=64, seed=3):
    """Case 1 samples whose networks reach and leave their balls early (small
    `c_theta`), with some that fail (large `x1_0`) and fast filters."""
    rng = np.random.default_rng(seed)
    values = {k: np.full(n, v) for k, v in ib.default_params(ib.CASE1).items()}
    values["c_theta1"] = rng.uniform(0.05, 0.6, n)
    values["c_theta2"] = rng.uniform(0.3, 3.0, n)
    values["p1"] = rng.uniform(5.0, 40.0, n)
    values["tau2"] = rng.uniform(0.005, 0.05, n)
    values["x1_0"] = rng.uniform(-0.65, 0.65, n)
    return values


def _spec(projection="located", dtype="float64"):
    return ib.Spec.from_times(ib.CASE1, T_FINAL, 1e-3, 0.5, projection=projection, dtype=dtype)


def _rows(spec, values, fast=True):
    spec = dataclasses.replace(spec, step="factored" if fast else "reference")
    cols = jax.device_get(batched_rollout(spec)(values))
    return mt.decode({k: np.asarray(v) for k, v in cols.items()}, spec.plant)


# ---------------------------------------------------------------------------------------
# The instant a network reaches its ball.


@settings(max_examples=200, deadline=None)
@given(
    n0=st.floats(0.0, 0.99),
    slope=st.floats(-2.0, 4.0),
    curve=st.floats(-3.0, 3.0),
)
def test_crossing_fraction_is_the_first_root_in_the_step(n0, slope, curve):
    """Against scipy's brentq on the first sign change of the same quadratic
    `q(s) = n0 + a s + b s^2 - 1` (`c_sq = 1`, `h = 1`, `inner = a / 2`) on a fine grid
    of `[0, 1]`, whenever `q(1) > 0` (a crossing)."""
    n1 = n0 + slope + curve
    if n1 <= 1.0 + 1e-6:
        return  # no crossing inside the step
    got = float(located.crossing_fraction(n0, 0.5 * slope, n1, 1.0, 1.0))
    q = lambda s: n0 + slope * s + curve * s * s - 1.0  # noqa: E731
    grid = np.linspace(0.0, 1.0, 10_001)
    first = int(np.flatnonzero(q(grid) >= 0)[0])
    want = brentq(q, grid[first - 1], grid[first], xtol=1e-14)
    assert got == pytest.approx(want, abs=1e-9)


def test_leaving_fraction_is_the_zero_of_the_line():
    assert float(located.leaving_fraction(3.0, -1.0)) == 0.75
    assert float(located.leaving_fraction(1.0, 0.0)) == 1.0


@pytest.mark.slow
def test_the_split_steps_second_half_starts_at_the_split_time():
    """`located.split_step` against its two halves taken by hand with the reference
    substep: `[t, t + s h]` with the start's modes held, the caught network put onto its
    sphere, then `[t + s h, t + h]` from the split time with the modes decided there.
    The reference signal and the disturbance depend on time (a step of 0.01 s, fast
    signals), so a second half started at `t` is far off (checked below)."""
    spec = ib.Spec.from_times(ib.CASE1, 1.0, 0.01, 0.0, projection="located")
    values = ib.default_params(ib.CASE1) | {"d_amp": 0.5, "d_freq": 4.0, "yd_freq": 3.0}
    p = ib.as_params(values, spec)
    sub = integrate.reference_substep
    rng = np.random.default_rng(1)
    y = closed_loop.initial_state(p, spec.plant, spec.law)
    theta = tuple(jnp.asarray(0.1 * rng.standard_normal(th.shape), spec.jnp_dtype)
                  for th in y.theta)  # fmt: skip
    y = y._replace(theta=theta)
    t, s, h = jnp.asarray(0.0, spec.jnp_dtype), jnp.asarray(0.4, spec.jnp_dtype), spec.dt
    modes = (jnp.asarray(False), jnp.asarray(True))
    ev = located.Event(any=jnp.asarray(True), s=s, enter=(jnp.asarray(True), jnp.asarray(False)),
                       release=(jnp.asarray(False), jnp.asarray(True)))  # fmt: skip
    got, _, _ = located.split_step(sub, t, y, p, spec, modes, ev)  # op by op: no compile

    def by_hand(second_start):
        first = sub(t, y, p, spec, h=s * h, sliding=modes)
        th1 = located.onto_sphere(first.y.theta[0], p["c_theta1"])
        mid = first.y._replace(theta=(th1, first.y.theta[1]))
        return sub(second_start, mid, p, spec, h=(1 - s) * h, release=ev.release).y

    want, wrong = by_hand(t + s * h), by_hand(t)
    tol = 1e-12
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)
    spread = max(float(jnp.max(jnp.abs(b - c))) for b, c in
                 zip(jax.tree.leaves(want), jax.tree.leaves(wrong), strict=True))  # fmt: skip
    assert spread > 100 * tol  # the start time matters far beyond the tolerance


# ---------------------------------------------------------------------------------------
# The batched step: only the samples with an event take the split step.


@pytest.mark.slow
def test_the_batch_has_events_of_both_kinds():
    """The batch below exercises what it is for: networks caught and released."""
    spec = _spec()
    rows = _rows(spec, _batch())
    ok = rows["status"] == OK_LABEL
    assert 5 <= ok.sum() < len(ok)  # some fail
    assert np.sum(rows["theta1_ratio_max"][ok] >= 1 - 1e-9) >= 5  # caught


@pytest.mark.slow
def test_batched_rows_equal_single_runs_of_the_reference_step():
    """`integrate.simulate_batch` with the factored step (the split step gathered 16
    samples at a time) against every sample run on its own with the plain reference step
    through `located.located_step` (the split step computed for every step; `vmap` of
    `simulate`, no gathering): the same instants, so status equal and every metric to the
    factored step's rounding."""
    spec = _spec()
    values = _batch()
    batched = _rows(spec, values)
    reference = dataclasses.replace(spec, step="reference")
    alone = jax.jit(jax.vmap(lambda p: ib.simulate(p, reference)))(values)
    alone = mt.decode({k: np.asarray(v) for k, v in alone.items()}, spec.plant)
    caught = np.flatnonzero(batched["theta1_ratio_max"] >= 1 - 1e-9)
    failed = np.flatnonzero(batched["status"] != OK_LABEL)
    assert len(caught) >= 4 and len(failed) >= 1
    np.testing.assert_array_equal(batched["status"], alone["status"])
    for name in mt.metric_names(spec.plant, "iblf"):
        np.testing.assert_allclose(batched[name], alone[name], rtol=1e-8, atol=1e-11,
                                   err_msg=name)  # fmt: skip


@pytest.mark.slow
def test_a_row_does_not_depend_on_its_neighbours():
    """The batch reversed: every sample meets other samples in its split passes."""
    spec = _spec()
    values = _batch()
    rows = _rows(spec, values)
    flipped = _rows(spec, {k: v[::-1].copy() for k, v in values.items()})
    for name in ("status", *mt.metric_names(spec.plant, "iblf")):
        np.testing.assert_array_equal(rows[name], flipped[name][::-1], err_msg=name)


@pytest.mark.slow
def test_located_equals_frozen_where_no_network_reaches_its_ball():
    """With balls too large to reach there is no event: the trial step is the frozen
    step, and the rows are the frozen rollout's to rounding (the scan over the batch
    compiles apart from `vmap` of the scan; one ulp measured)."""
    values = _batch()
    values["c_theta1"] = np.full(len(values["c_theta1"]), 1e3)
    values["c_theta2"] = np.full(len(values["c_theta2"]), 1e3)
    frozen, loc = _rows(_spec("frozen"), values), _rows(_spec("located"), values)
    np.testing.assert_array_equal(loc["status"], frozen["status"])
    for name in mt.metric_names(ib.CASE1, "iblf"):
        np.testing.assert_allclose(loc[name], frozen[name], rtol=1e-13, atol=1e-15, err_msg=name)


@pytest.mark.slow
def test_float32_follows_float64():
    """float32: margins within 1e-4 of float64 on the samples ok in both."""
    values = _batch()
    f64 = _rows(_spec(), values)
    f32 = _rows(_spec(dtype="float32"), {k: v.astype(np.float32) for k, v in values.items()})
    ok = (f64["status"] == OK_LABEL) & (f32["status"] == OK_LABEL)
    assert ok.sum() >= 5
    assert np.mean(f64["status"] == f32["status"]) >= 0.9
    for name in ("margin_x1", "margin_x2", "margin_u"):
        np.testing.assert_allclose(f32[name][ok], f64[name][ok], atol=1e-4, err_msg=name)


# ---------------------------------------------------------------------------------------
# Failed lanes dropped between segments (`sweep.drop_failed`, segments.py).


@pytest.mark.slow
def test_failed_lanes_dropped_give_the_one_scans_rows(monkeypatch):
    """The batch above with 34 samples outside their barrier at t = 0 and 4 with small
    input bounds (two of them fail later): the segmented rollout (two devices, per device
    under `shard_map`, as a sweep runs it) runs the 30 left in 32 lanes, 16 per device,
    from the first segment on, and gives the rows of the one scan of all 64 (on one
    device, as the tests above run it). Status, `fail_var` and `t_fail` equal; the
    metrics to float64 rounding (a sample in another slot or batch may round differently
    by an ulp, design §3.8)."""
    spec = dataclasses.replace(_spec(), step="factored")
    values = _batch()
    values["x1_0"][:34] = 1.2 * values["kc1"][:34]  # fails at t = 0
    values["uc"][34:38] = [2.0, 3.0, 2.0, 3.0]  # saturates early
    one_scan = _rows(spec, values)
    ok = one_scan["status"] == OK_LABEL
    assert np.all(one_scan["t_fail"][:34] == 0) and np.any(one_scan["t_fail"][34:38] > 0)
    assert 8 <= ok.sum() <= 30
    sizes, real = [], segments._segment

    def spy(s, length, mesh=None):
        run = real(s, length, mesh)
        return lambda carry, p, start: sizes.append(len(carry.status.code)) or run(carry, p, start)

    monkeypatch.setattr(segments, "_segment", spy)
    got = mt.decode(run_padded(spec, values, 64, drop_failed=True), spec.plant)
    assert sizes and set(sizes) == {32}
    for k in one_scan:
        if k in ("status", "fail_var", "t_fail"):
            np.testing.assert_array_equal(got[k], one_scan[k], err_msg=k)
        else:
            np.testing.assert_allclose(got[k], one_scan[k], rtol=1e-12, atol=1e-15, err_msg=k)
