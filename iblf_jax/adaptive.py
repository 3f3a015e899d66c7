"""The error-controlled rollout: `[simulation] integrator = "tsit5"` (docs/design.md §3.9).

Each sample takes the steps its own accuracy needs: Tsitouras' 5(4) pair
(`steps.tsit5`) with the PI step-size controller of `steps.pid`, inside one
`lax.while_loop` per sample (a batch is `vmap` of it: the loop runs until its slowest
lane is done, the lanes that are done frozen). Per attempted step:

- **Error control.** Rejected steps are retried shorter; a sample that has taken
  `spec.max_steps` attempts without reaching `t_final` ends with status `max_steps`.
- **The domain.** A step one of whose stage states (or the interpolant at an output
  instant inside it) leaves the domain is retried at a quarter of its length until it
  is shorter than `fail_resolution(spec)`; then the sample fails at its end, with the
  flags of its first bad stage state (docs/design.md §3.3).
- **Switches as events.** In an accepted step a network that reaches its sphere
  (`|theta|^2 = c_theta^2` on the interpolant, found by bisection) or leaves it (its
  outward push `theta . y` through zero, linear between the stage states that bracket
  it) cuts the step at the first such instant: the state there is the interpolant's,
  a caught network is put onto its sphere, a released one is held interior at the next
  start (as `located.split_step` holds it), and the next step starts there. A catch
  at the very start of a step (a network on its sphere decided interior whose weights
  leave at once) retries the step shorter, as a step that leaves the domain does, so
  that no long step runs a caught network with the interior law.
- **Metrics on the output grid.** The instants `k dt`, `k = 0 .. t_final / dt`, of the
  fixed-step rollout's rows are taken on the accepted steps' interpolants and folded
  into the same online reductions (`metrics.update`): a row does not depend on where
  the steps fell. A step spans at most `GRID_PER_STEP` of them.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from iblf_jax import metrics as mt
from iblf_jax.adaptation import rescale_to_ball
from iblf_jax.carry import Carry, Record, Status, initial_carry
from iblf_jax.closed_loop import Outputs, State, network_factors, vector_field
from iblf_jax.located import onto_sphere
from iblf_jax.params import Params, Spec
from iblf_jax.rbf import outer
from iblf_jax.rk4 import start_tol
from iblf_jax.signals import reference
from iblf_jax.steps import pid, tsit5

GRID_PER_STEP = 16  # output instants a step may span: the step is at most ~16 dt
BISECTIONS = 14  # halvings of the bracket of a catch, then one secant (regula falsi)
MIN_CUT = 1e-6  # an event closer to the step's start than this fraction is not cut
# (the frozen step's rescale takes it): every accepted step advances the time


def fail_resolution(spec: Spec) -> float:
    """The length below which a step that leaves the domain ends the run: `dt / 1000`,
    far inside the audit's tie window of two output steps."""
    return spec.dt * 1e-3


def max_step(spec: Spec) -> float:
    """The longest step: `GRID_PER_STEP - 1/2` output steps."""
    return (GRID_PER_STEP - 0.5) * spec.dt


class Loop(NamedTuple):
    """The while-loop carry of one sample."""

    t: jnp.ndarray
    h: jnp.ndarray  # the next step to try
    carry: Carry  # state, status, running metrics (integrate.Carry)
    k_next: jnp.ndarray  # the next output instant to fold
    err_prev: jnp.ndarray  # the controller's memory
    rejected: jnp.ndarray  # the last attempt was rejected
    attempts: jnp.ndarray
    accepted: jnp.ndarray
    release: tuple = ()  # per network: held interior at the next start (just released)
    rec: tuple = ()  # simulate_recorded: (the states at the recorded instants, written)


def grid_outputs(t, y: State, rate: State, p: Params, spec: Spec) -> Outputs:
    """What `metrics.update` reads of the outputs at an output instant on the
    interpolant: `z_1`, `f` and `fhat` at the interpolated state, the filters' virtual
    controls from their rates (`alpha_i = alpha_{i,d} + tau_i alpha_{i,d}'`, eqs. 16,
    27) and `u'` from the interpolant's derivative."""
    plant = spec.plant
    n = plant.order
    yd, _ = reference(t, p)
    f_true = plant.drift(y.x, p)
    phis = [outer(f) for f in network_factors(y.x, plant)]
    learned = {i: jnp.dot(th, ph) for i, th, ph in zip(plant.learned, y.theta, phis, strict=True)}
    fhat = jnp.stack([learned.get(i, f_true[i - 1]) for i in range(1, n + 1)])
    tau = jnp.stack([p[f"tau{i}"] for i in range(1, n + 1)])
    z1 = (y.x[0] - yd)[None]
    norm_sq = tuple(jnp.dot(th, th) for th in y.theta)
    return Outputs(yd, z1, y.alpha_d + tau * rate.alpha_d, f_true, fhat, rate.u, (), norm_sq, ())


def _catch_fraction(theta0, ks_theta, h, c_sq):
    """Where `|theta|^2` reaches `c_sq` on the interpolant, given that it is beyond at
    the step's end: bisection, then a secant step inside the last bracket."""
    g = lambda s: (lambda th: jnp.dot(th, th) - c_sq)(tsit5.dense_theta(theta0, ks_theta, h, s))  # noqa: E731

    def halve(_, b):
        lo, hi = b
        mid = 0.5 * (lo + hi)
        out = g(mid) > 0
        return jnp.where(out, lo, mid), jnp.where(out, mid, hi)

    one = jnp.ones((), theta0.dtype)
    lo, hi = jax.lax.fori_loop(0, BISECTIONS, halve, (0.0 * one, one))
    g_lo, g_hi = g(lo), g(hi)
    s = lo + (hi - lo) * (-g_lo) / jnp.where(g_hi > g_lo, g_hi - g_lo, 1.0)
    return jnp.clip(s, lo, hi)


def _release_fraction(push):
    """Where the push `theta . y` of a sliding network falls through zero, linear
    between the first stage state (in time order) at which it is <= 0 and the one before
    (the stage states are taken as the solution at `t + c h`)."""
    order = [0, 1, 2, 3, 4, 6]  # stage 6 shares c = 1 with the result (stage 7)
    c = jnp.asarray([tsit5.C[j] for j in order], push.dtype)
    q = push[jnp.asarray(order)]
    j = jnp.argmax(q <= 0)  # >= 1: the start's push is > 0 in sliding mode
    j = jnp.maximum(j, 1)
    q0, q1 = q[j - 1], q[j]
    frac = q0 / jnp.where(q0 > q1, q0 - q1, 1.0)
    return c[j - 1] + (c[j] - c[j - 1]) * jnp.clip(frac, 0.0, 1.0)


def events(att: tsit5.Attempt, y: State, p: Params, spec: Spec, h):
    """`(s, enter, release)`: the fraction of the step at the first switch (1: none),
    and per network whether it is caught or released there."""
    learned = spec.plant.learned
    fractions, enter, leave = [], [], []
    for k, i in enumerate(learned):
        c_sq = p[f"c_theta{i}"] ** 2
        mode = att.out.sliding[k]
        th1 = att.y1.theta[k]
        enter_k = ~mode & (jnp.dot(th1, th1) > c_sq)
        leave_k = mode & (att.push[6, k] <= 0)
        ks_theta = att.ks.theta[k]
        f_in = _catch_fraction(y.theta[k], ks_theta, h, c_sq)
        f_out = _release_fraction(att.push[:, k])
        fractions.append(jnp.where(enter_k, f_in, jnp.where(leave_k, f_out, 1.0)))
        enter.append(enter_k)
        leave.append(leave_k)
    s = functools.reduce(jnp.minimum, fractions)
    first = [f == s for f in fractions]
    return (
        s,
        tuple(e & f for e, f in zip(enter, first, strict=True)),
        tuple(e & f for e, f in zip(leave, first, strict=True)),
    )


def initial_loop(p: Params, spec: Spec) -> Loop:
    """The loop's start (`run_loop`'s first carry): `integrate.initial_carry` with the
    instant `t = 0` folded."""
    dtype = spec.jnp_dtype
    carry = initial_carry(p, spec)
    zero = jnp.zeros((), dtype)
    _, out = vector_field(zero, carry.y, p, spec.plant, tol=start_tol(spec), law=spec.law)
    alive = carry.status.code == mt.OK
    running = mt.update(carry.running, out, carry.y, p, jnp.asarray(0), alive, spec)
    return Loop(
        t=zero, h=jnp.asarray(min(spec.dt, max_step(spec)), dtype),
        carry=carry._replace(running=running),
        release=(jnp.zeros((), bool),) * len(spec.plant.learned),
        k_next=jnp.asarray(1), err_prev=jnp.asarray(pid.ERR_FLOOR, dtype),
        rejected=jnp.zeros((), bool), attempts=jnp.asarray(0), accepted=jnp.asarray(0),
    )  # fmt: skip


def in_progress(lp: Loop, spec: Spec):
    """Whether a sample's loop has attempts left to take (`run_loop` would go on)."""
    t_end = jnp.asarray(spec.t_final, lp.t.dtype)
    return (lp.carry.status.code == mt.OK) & (lp.t < t_end) & (lp.attempts < spec.max_steps)


def _body(lp: Loop, p: Params, spec: Spec, every: int | None = None) -> Loop:
    plant, law = spec.plant, spec.law
    dtype = lp.t.dtype
    t_final = jnp.asarray(spec.t_final, dtype)
    dt = jnp.asarray(spec.dt, dtype)
    active = in_progress(lp, spec)
    t, y = lp.t, lp.carry.y
    h = jnp.minimum(lp.h, t_final - t)
    last = lp.h >= t_final - t
    att = tsit5.attempt(t, y, p, spec, h, lp.release or None)
    err = pid.scaled_error(y, att.y1, att.error, spec.rtol, spec.atol)

    # the switches inside the step, and where the step ends
    if plant.learned:
        s, enter, released = events(att, y, p, spec, h)
        cut = (s < 1.0) & (s > MIN_CUT)
        early_catch = (s <= MIN_CUT) & functools.reduce(jnp.logical_or, enter)
    else:
        s, enter, released, cut = jnp.ones((), dtype), (), (), jnp.zeros((), bool)
        early_catch = jnp.zeros((), bool)
    s_end = jnp.where(cut, s, 1.0)
    y_end = jax.tree.map(lambda a, b: jnp.where(cut, a, b), tsit5.dense(y, att.ks, h, s), att.y1)
    c_theta = [p[f"c_theta{i}"] for i in plant.learned]
    theta = tuple(
        rescale_to_ball(jnp.where(cut & e, onto_sphere(th, c), th), c)
        for th, e, c in zip(y_end.theta, enter, c_theta, strict=True)
    )
    y_end = y_end._replace(theta=theta, u=law.end_of_step_input(y_end.u, p))
    t_end = jnp.where(cut, t + s * h, jnp.where(last, t_final, t + h))

    # the output instants inside the step, on the interpolant
    ks = lp.k_next + jnp.arange(GRID_PER_STEP)
    t_k = ks.astype(dtype) * dt
    inside = (ks <= spec.n_steps) & ((t_k <= t_end) | (last & ~cut))
    frac = jnp.clip((t_k - t) / h, 0.0, s_end)
    y_k = jax.vmap(lambda f: tsit5.dense(y, att.ks, h, f))(frac)
    rate_k = jax.vmap(lambda f: tsit5.dense_rate(att.ks, f))(frac)
    flags_k = jax.vmap(lambda yy, tt: mt.violations(yy, p, plant, t=tt, law=law))(y_k, t_k)
    bad_k = (jnp.any(flags_k[0], axis=1) | jnp.any(flags_k[1], axis=1)) & inside
    bad_stage = jnp.any(att.crossed) | jnp.any(att.nonfinite)
    bad = bad_stage | jnp.any(bad_k)
    short = h <= fail_resolution(spec)
    fails = active & bad & short
    retry_short = (bad & ~fails) | (early_catch & ~short)
    accept = active & ~bad & (err <= 1.0) & ~retry_short

    # fold the accepted step's output instants, in order (and record them if asked)
    def fold(acc, g):
        run, rec = acc
        yk = jax.tree.map(lambda a: a[g], y_k)
        out = grid_outputs(t_k[g], yk, jax.tree.map(lambda a: a[g], rate_k), p, spec)
        take = accept & inside[g]
        if rec:
            rec = _write(rec, yk, ks[g], take, spec, every)
        return (mt.update(run, out, yk, p, ks[g], take, spec), rec), None

    (running, rec), _ = jax.lax.scan(fold, (lp.carry.running, lp.rec), jnp.arange(GRID_PER_STEP))

    # a failure: the flags of the first bad stage state, else of the first bad instant
    first_k = jnp.argmax(bad_k)
    crossed = jnp.where(bad_stage, att.crossed, flags_k[0][first_k])
    nonfinite = jnp.where(bad_stage, att.nonfinite, flags_k[1][first_k])
    code, var = mt.classify(crossed, nonfinite, plant.order)
    st = lp.carry.status
    status = Status(
        code=jnp.where(fails, code, st.code),
        var=jnp.where(fails, var, st.var),
        t_fail=jnp.where(fails, t + h, st.t_fail),
    )
    _, h_next, err_prev = pid.next_step(h, err, lp.err_prev, lp.rejected)
    h_next = jnp.where(retry_short, 0.25 * h, jnp.minimum(h_next, max_step(spec)))
    # after the last step `h` was cut to `t_final - t`; keep the controller's proposal
    h_next = jnp.where(accept & last & ~cut, lp.h, h_next)
    pick = lambda a, b: jax.tree.map(lambda u, v: jnp.where(accept, u, v), a, b)  # noqa: E731
    new = Loop(
        t=jnp.where(accept, t_end, t),
        h=jnp.where(active, h_next, lp.h),
        carry=Carry(pick(y_end, y), status, running),
        k_next=jnp.where(accept, lp.k_next + jnp.sum(inside), lp.k_next),
        err_prev=jnp.where(active & ~bad, err_prev, lp.err_prev),
        rejected=jnp.where(active, ~accept, lp.rejected),
        attempts=lp.attempts + active.astype(lp.attempts.dtype),
        accepted=lp.accepted + accept.astype(lp.accepted.dtype),
        rec=rec,
        release=tuple(
            jnp.where(accept, r & cut, old) for r, old in zip(released, lp.release, strict=True)
        ),
    )
    return new


def _record_slots(spec: Spec, every: int) -> int:
    """The recorded instants of `integrate.simulate_recorded`: every `every`-th output
    instant below `t_final`, and `t_final`."""
    return -(-spec.n_steps // every) + 1


def _slot(k, spec: Spec, every: int):
    slots = _record_slots(spec, every)
    return jnp.where(k % every == 0, k // every, jnp.where(k == spec.n_steps, slots - 1, slots))


def _write(rec, y, k, take, spec: Spec, every: int):
    states, written = rec
    slot = jnp.where(take, _slot(k, spec, every), _record_slots(spec, every))  # out: dropped
    states = jax.tree.map(lambda buf, v: buf.at[slot].set(v, mode="drop"), states, y)
    return states, written.at[slot].set(True, mode="drop")


def run_loop(lp: Loop, p: Params, spec: Spec, every: int | None = None, until=None) -> Loop:
    """The while loop to `t_final`, a failure or `spec.max_steps` attempts (recording
    every `every`-th output instant into `lp.rec` where given); with `until` (traced),
    it also stops after that many attempts in all: a segment of the loop, which
    `lane_pool.pool_rollout` continues from the returned carry with the same
    arithmetic, attempt by attempt."""
    body = lambda c: _body(c, p, spec, every)  # noqa: E731
    if until is None:
        return jax.lax.while_loop(lambda c: in_progress(c, spec), body, lp)
    return jax.lax.while_loop(lambda c: in_progress(c, spec) & (c.attempts < until), body, lp)


def finish(lp: Loop, p: Params, spec: Spec) -> dict[str, jnp.ndarray]:
    """The metric columns, with `max_steps` for a sample stopped short of `t_final`."""
    t_final = jnp.asarray(spec.t_final, lp.t.dtype)
    st = lp.carry.status
    short = (st.code == mt.OK) & (lp.t < t_final)
    cols = mt.finalize(lp.carry.running, p, spec)
    cols["status"] = jnp.where(short, mt.MAX_STEPS, st.code)
    cols["t_fail"] = jnp.where(short, lp.t, st.t_fail)
    cols["fail_var"] = st.var
    return cols


def simulate(p: Params, spec: Spec) -> dict[str, jnp.ndarray]:
    """One error-controlled run, reduced to the metric columns of docs/design.md §4."""
    return finish(run_loop(initial_loop(p, spec), p, spec), p, spec)


def simulate_recorded(p: Params, spec: Spec, every: int):
    """`simulate`, plus the trajectory at the output instants `k dt` of every `every`-th
    `k` and at `t_final`, on the interpolant (`integrate.simulate_recorded`'s `Record`;
    after a failure the frozen state, `alive` false)."""
    lp = initial_loop(p, spec)
    slots = _record_slots(spec, every)
    states = jax.tree.map(lambda a: jnp.broadcast_to(a, (slots, *a.shape)), lp.carry.y)
    written = jnp.zeros(slots, bool).at[0].set(lp.carry.status.code == mt.OK)
    lp = run_loop(lp._replace(rec=(states, written)), p, spec, every)
    states, written = lp.rec
    states = jax.tree.map(
        lambda buf, last: jnp.where(written.reshape((-1,) + (1,) * last.ndim), buf, last),
        states,
        lp.carry.y,
    )
    dtype = spec.jnp_dtype
    idx = jnp.minimum(jnp.arange(slots) * every, spec.n_steps)
    t = idx.astype(dtype) * jnp.asarray(spec.dt, dtype)
    t = t.at[-1].set(jnp.asarray(spec.t_final, dtype))
    out = jax.vmap(lambda tt, yy: vector_field(tt, yy, p, spec.plant, tol=start_tol(spec),
                                               law=spec.law)[1])(t, states)  # fmt: skip
    return finish(lp, p, spec), Record(t, states, out, written)


def evaluations(p: Params, spec: Spec) -> dict[str, jnp.ndarray]:
    """`simulate`'s columns plus `attempts` and `accepted` (the right-hand-side
    evaluations of a run are 7 per attempt): for the benchmarks and the tests."""
    lp = run_loop(initial_loop(p, spec), p, spec)
    return {**finish(lp, p, spec), "attempts": lp.attempts, "accepted": lp.accepted}
