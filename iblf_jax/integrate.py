"""Fixed-step explicit Runge-Kutta and the `lax.scan` rollout with failure detection."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from iblf_jax import metrics as mt
from iblf_jax import rk4
from iblf_jax.adaptation import rescale_to_ball
from iblf_jax.carry import Carry, Record, Status, initial_carry
from iblf_jax.closed_loop import State, vector_field
from iblf_jax.errors import IblfError
from iblf_jax.located import dispatch, located_batch_step
from iblf_jax.params import Params, Spec, program_key, with_traced
from iblf_jax.rk4 import RK4, ButcherTableau, Step, axpy, first_bad, start_tol
from iblf_jax.rk4_factored import factored_substep, rk4_step_factored


def rk4_step(t, y: State, p: Params, spec: Spec, tableau: ButcherTableau = RK4):
    """One step; returns `(y_next, outputs at the start state, crossed, nonfinite)`.

    The domain is checked on every stage state and on the result (docs/design.md §3.2); the flags
    returned are those of the first of these states that left it. In `frozen` mode the
    projection of each network is decided at the start state and held through the
    stages, and the weights are rescaled onto their balls afterwards (docs/design.md §1.9);
    `located` also finds the instant a network reaches its ball inside the step and
    splits the step there (`located.located_step`). With `spec.integrator = "etd4"` the
    command filters take the exponential stages of `rk4.etd4_filter_stages`
    (docs/design.md §3.6); the tableau is then classic RK4's.
    """
    return dispatch(reference_substep, t, y, p, spec, tableau=tableau)


def reference_substep(
    t,
    y: State,
    p: Params,
    spec: Spec,
    h=None,
    sliding=None,
    release=None,
    tableau: ButcherTableau = RK4,
) -> Step:
    """RK4 over `[t, t + h]` (`h = spec.dt` unless given) with the weight vectors explicit.

    `sliding=None` decides each network's mode at the start state (frozen; pointwise at
    every stage), a tuple holds the modes given; `release` (a tuple of booleans) forces
    the interior mode of a network where true (`adaptation.weight_rate`).
    """
    plant, law = spec.plant, spec.law
    dt = spec.dt if h is None else h
    frozen = spec.projection != "pointwise"
    filters = rk4.filter_stages(spec, p, dt)
    k1, out = vector_field(
        t, y, p, plant, sliding=sliding, tol=start_tol(spec), law=law, release=release
    )
    mode = out.sliding if frozen else None
    ks, alphas = [k1], [out.alpha]
    flags = mt.no_violations(plant, law)  # the start state passed as the last step's result
    for s, (row, c) in enumerate(zip(tableau.a, tableau.c[1:], strict=True)):
        y_stage = axpy(y, dt, row, ks)
        a_d = rk4.filter_state(y.alpha_d, y_stage.alpha_d, filters, s, alphas)
        y_stage = y_stage._replace(alpha_d=a_d)
        flags = first_bad(flags, mt.violations(y_stage, p, plant, t=t + c * dt, law=law))
        k, out_s = vector_field(t + c * dt, y_stage, p, plant, sliding=mode, tol=0.0, law=law)
        ks.append(k)
        alphas.append(out_s.alpha)
    y_next = axpy(y, dt, tableau.b, ks)
    a_d = rk4.filter_state(y.alpha_d, y_next.alpha_d, filters, len(tableau.a), alphas)
    y_next = y_next._replace(alpha_d=a_d)
    norm_sq_end = tuple(jnp.sum(th * th) for th in y_next.theta)
    if frozen:
        c_theta = [p[f"c_theta{i}"] for i in plant.learned]
        theta = tuple(map(rescale_to_ball, y_next.theta, c_theta))
        y_next = y_next._replace(theta=theta)
    y_next = y_next._replace(u=law.end_of_step_input(y_next.u, p))
    crossed, nonfinite = first_bad(flags, mt.violations(y_next, p, plant, t=t + dt, law=law))
    inner = tuple(jnp.dot(th, k) for th, k in zip(y.theta, k1.theta, strict=True))
    return Step(y_next, out, crossed, nonfinite, norm_sq_end, inner, out_s.push)


# The rollout's pieces: `simulate` is `finish(scan(advance, initial_carry(p, spec)))`.
# They are public so that other rollouts built on the same step (the differentiated one
# of `search/rollout.py`, with `jax.checkpoint` and a soft minimum) stay the same code.


def advance(carry: Carry, step, p: Params, spec: Spec, step_fn=rk4_step) -> Carry:
    """One step of the scan: integrate, fold metrics, freeze a sample that fails."""
    dtype = spec.jnp_dtype
    t = step.astype(dtype) * jnp.asarray(spec.dt, dtype)
    alive = carry.status.code == mt.OK
    y_next, out, crossed, nonfinite = step_fn(t, carry.y, p, spec)
    running = mt.update(carry.running, out, carry.y, p, step, alive, spec)
    code, var = mt.classify(crossed, nonfinite, spec.plant.order)
    fails = alive & (code != mt.OK)
    status = Status(
        code=jnp.where(fails, code, carry.status.code),
        var=jnp.where(fails, var, carry.status.var),
        # (step + 1) dt, one rounding: the same in every path, however XLA fuses it
        t_fail=jnp.where(
            fails, (step + 1).astype(dtype) * jnp.asarray(spec.dt, dtype), carry.status.t_fail
        ),
    )
    accept = alive & ~fails
    y = jax.tree.map(lambda new, old: jnp.where(accept, new, old), y_next, carry.y)
    return Carry(y, status, running)


def finish(carry: Carry, p: Params, spec: Spec):
    """Fold the final step end `t_final` and turn the carry into metric columns."""
    dtype = spec.jnp_dtype
    t_end = jnp.asarray(spec.t_final, dtype)
    _, out = vector_field(t_end, carry.y, p, spec.plant, tol=start_tol(spec), law=spec.law)
    alive = carry.status.code == mt.OK
    running = mt.update(carry.running, out, carry.y, p, jnp.asarray(spec.n_steps), alive, spec)
    cols = mt.finalize(running, p, spec)
    cols["status"] = carry.status.code
    cols["t_fail"] = carry.status.t_fail
    cols["fail_var"] = carry.status.var
    return cols


def step_function(spec: Spec):
    """The RK4 step of `spec.step`: `rk4_step` or `rk4_factored.rk4_step_factored`."""
    return rk4_step_factored if spec.step == "factored" else rk4_step


def run_steps(carry: Carry, p: Params, spec: Spec, start, length: int):
    """`advance` over steps `start .. start + length - 1` (`start` may be traced): a
    segment of `simulate`'s scan, the same arithmetic step by step."""
    step_fn = step_function(spec)
    if not isinstance(length, int):  # a traced horizon (`params.program_key`)
        body = lambda k, c: advance(c, k, p, spec, step_fn)  # noqa: E731
        return jax.lax.fori_loop(start, start + length, body, carry)
    steps = start + jnp.arange(length)
    body = lambda c, k: (advance(c, k, p, spec, step_fn), None)  # noqa: E731
    carry, _ = jax.lax.scan(body, carry, steps)
    return carry


def simulate(p: Params, spec: Spec) -> dict[str, jnp.ndarray]:
    """One closed-loop run, reduced to the metrics of docs/design.md §4 (a dict of scalars).

    Pure and traceable: `jax.vmap(lambda q: simulate(q, spec))` is the batched rollout.
    `spec.step = "reference"` steps with the plain `rk4_step`; `"factored"` with
    `rk4_factored.rk4_step_factored`, the same step with the weights in factored form (what a
    sweep runs). `spec.integrator = "tsit5"` is the error-controlled rollout of
    `iblf_jax.adaptive`.
    """
    if spec.integrator == "tsit5":
        from iblf_jax import adaptive

        return adaptive.simulate(p, spec)
    carry = initial_carry(p, spec)
    for piece, start, length in spec.phases():  # one scan per step size (§3.7)
        carry = run_steps(carry, p, piece, start, length)
    return finish(carry, p, spec.phases()[-1][0])


def simulate_batch(ps: Params, spec: Spec) -> dict[str, jnp.ndarray]:
    """`simulate` over a batch (every leaf of `ps` with a leading batch axis).

    `jax.vmap(simulate)`; for `projection = "located"` the scan runs over the batch, so
    that the split step is computed only for the samples with an event in a step
    (`located.located_batch_step`), not for all of them. A sample's row is the same
    either way, up to rounding.
    """
    if spec.projection != "located" or spec.integrator == "tsit5":
        return jax.vmap(lambda p: simulate(p, spec))(ps)
    carry = batch_initial(ps, spec)
    for piece, start, length in spec.phases():  # one scan per step size (§3.7)
        carry = batch_steps(carry, ps, piece, start, length)
    return batch_finish(carry, ps, spec.phases()[-1][0])


# The batched rollout's pieces, `simulate_batch` as `batch_finish(batch_steps(...))`:
# `segments.py` runs the horizon in several `batch_steps`, the failed lanes dropped
# between them.


def batch_initial(ps: Params, spec: Spec) -> Carry:
    """`initial_carry` of every sample of a batch."""
    return jax.vmap(lambda p: initial_carry(p, spec))(ps)


def batch_steps(carry: Carry, ps: Params, spec: Spec, start, length: int) -> Carry:
    """Steps `start .. start + length - 1` of a uniform `spec` over a batch: `run_steps`
    per sample, or for `projection = "located"` one scan over the batch whose split step
    runs only for the samples with an event (`located.located_batch_step`)."""
    if spec.projection != "located":
        return jax.vmap(lambda c, p: run_steps(c, p, spec, start, length))(carry, ps)
    substep = factored_substep if spec.step == "factored" else reference_substep
    dtype = spec.jnp_dtype

    def body(carry, k):
        t = k.astype(dtype) * jnp.asarray(spec.dt, dtype)
        alive = carry.status.code == mt.OK
        result = located_batch_step(substep, t, carry.y, ps, alive, spec)
        given = lambda c, p, r: advance(c, k, p, spec, lambda *_: r)  # noqa: E731
        return jax.vmap(given)(carry, ps, result), None

    if not isinstance(length, int):  # a traced horizon (`params.program_key`)
        return jax.lax.fori_loop(start, start + length, lambda k, c: body(c, k)[0], carry)
    carry, _ = jax.lax.scan(body, carry, start + jnp.arange(length))
    return carry


def batch_finish(carry: Carry, ps: Params, spec: Spec) -> dict[str, jnp.ndarray]:
    """`finish` of every sample of a batch (`spec`: the last piece of a graded step)."""
    return jax.vmap(lambda c, p: finish(c, p, spec))(carry, ps)


def _record(carry: Carry, t, p: Params, spec: Spec) -> Record:
    _, out = vector_field(t, carry.y, p, spec.plant, tol=start_tol(spec), law=spec.law)
    return Record(t, carry.y, out, carry.status.code == mt.OK)


def simulate_recorded(p: Params, spec: Spec, every: int):
    """`simulate`, plus the trajectory at every `every`-th step end and at `t_final`."""
    if every < 1:
        raise IblfError(f"record every must be >= 1 step, got {every}")
    if spec.integrator == "tsit5":
        from iblf_jax import adaptive

        return adaptive.simulate_recorded(p, spec, every)
    dtype = spec.jnp_dtype
    carry, pieces = initial_carry(p, spec), []
    for piece, start, length in spec.phases():  # a graded step records per piece (§3.7)
        per = max(1, round(every * spec.dt / piece.dt))
        carry, recs = _recorded_steps(carry, p, piece, start, length, per)
        pieces.append(recs)
    last = spec.phases()[-1][0]
    end = _record(carry, jnp.asarray(spec.t_final, dtype), p, last)
    end = jax.tree.map(lambda x: x[None], end)
    recs = jax.tree.map(lambda *a: jnp.concatenate(a), *pieces, end)
    return finish(carry, p, last), recs


def _recorded_steps(carry: Carry, p: Params, spec: Spec, start: int, length: int, every: int):
    """Steps `start .. start + length - 1` of a uniform `spec`, the state recorded at the
    start of every `every`-th (and of the last, shorter block)."""
    dtype = spec.jnp_dtype
    blocks, rest = divmod(length, every)

    def block(carry, b):
        first = start + b * every
        rec = _record(carry, first.astype(dtype) * spec.dt, p, spec)
        return run_steps(carry, p, spec, first, every), rec

    carry, recs = jax.lax.scan(block, carry, jnp.arange(blocks))
    if rest:  # the start of the remaining steps, then the steps
        first = start + blocks * every
        tail = _record(carry, jnp.asarray(first, dtype) * spec.dt, p, spec)
        recs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), recs, tail)
        carry = run_steps(carry, p, spec, first, rest)
    return carry, recs


@functools.lru_cache(maxsize=64)
def compiled_simulate(spec: Spec, record_every: int | None = None):
    """The jitted single run for a spec (parameters are traced, and the settings of
    `params.TRACED`: specs that differ only in `settle_time` or, without a record, in
    `t_final` share the program, `program_key`)."""
    key, traced = program_key(spec, horizon=record_every is None)
    run = _compiled(key, record_every)
    return lambda p: run(p, traced)


@functools.lru_cache(maxsize=64)
def _compiled(key: Spec, record_every: int | None):
    """The program of `compiled_simulate`, named as the function it runs (`jit_simulate`,
    `jit_simulate_recorded` in JAX's compile log and the compilation cache's file names)."""
    if record_every is None:
        run = lambda p, traced: simulate(p, with_traced(key, traced))  # noqa: E731
        run.__name__ = "simulate"
        return jax.jit(run)
    return recorded_program(key, record_every)


def recorded_program(key: Spec, record_every: int, name: str = "simulate_recorded"):
    """The jitted recorded run of a `program_key` key, its program named `jit_NAME`."""
    run = lambda p, traced: simulate_recorded(p, with_traced(key, traced), record_every)  # noqa: E731
    run.__name__ = name
    return jax.jit(run)
