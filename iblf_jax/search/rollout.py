"""Batched evaluation of search points: one vmapped, jitted rollout per spec and batch size.

`Evaluator.values` maps unit-cube points to objective values with the sweep's rollout
(`batching.run_padded`: the fast step, the config's dtype, padded and sharded as a sweep
chunk). `Evaluator.value_and_grad`
differentiates the objective through the whole RK4 rollout in float64 (`jax.grad`
through `lax.scan`, each step under `jax.checkpoint` so memory grows with the carry, not
with the step's intermediates). With `smooth = beta > 0` the constraint margin is
replaced by a soft minimum over time and over the bounded quantities,
`-log(sum_t sum_j exp(-beta m_j(t))) / beta` (below the hard minimum by at most
`log(N) / beta`), whose gradient mixes every near-minimal time instead of the single
argmin; `smooth = 0` differentiates the hard minimum (its gradient is that of the margin
at the time it is attained, defined almost everywhere). The value returned is always the
hard objective of the same rollout.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from iblf_jax import integrate
from iblf_jax import metrics as mt
from iblf_jax.batching import run_padded
from iblf_jax.bounds import error_bounds
from iblf_jax.errors import IblfError
from iblf_jax.params import Spec, program_key, with_settle
from iblf_jax.search import objective as ob
from iblf_jax.search.box import Box


def rollout(p, spec: Spec, smooth: float = 0.0, checkpoint: bool = True):
    """`integrate.simulate` with `jax.checkpoint` on every step and, if `smooth > 0`, the
    soft minimum of the relative margins over time in `cols["soft_margin"]`. A uniform
    step only (the config refuses a gradient search with a graded step)."""
    if spec.coarse_dt is not None:
        raise IblfError("the differentiated rollout has no graded step (simulation.coarse_dt)")
    carry = integrate.initial_carry(p, spec)
    step_fn = integrate.step_function(spec)
    dtype = spec.jnp_dtype
    beta = jnp.asarray(smooth if smooth > 0 else 1.0, dtype)
    lse0 = jnp.asarray(-jnp.inf, dtype)

    def fold(car, lse, step):  # the state at a step end, while the sample is alive
        if smooth <= 0:
            return lse
        t = step.astype(dtype) * jnp.asarray(spec.dt, dtype)
        terms = jax.scipy.special.logsumexp(-beta * checked_relative_margins(t, car.y, p, spec))
        return jnp.where(car.status.code == mt.OK, jnp.logaddexp(lse, terms), lse)

    def body(c, k):
        car, lse = c
        return (integrate.advance(car, k, p, spec, step_fn), fold(car, lse, k)), None

    if checkpoint:
        body = jax.checkpoint(body)
    (carry, lse), _ = jax.lax.scan(body, (carry, lse0), jnp.arange(spec.n_steps))
    lse = fold(carry, lse, jnp.asarray(spec.n_steps))  # and t_final, as the metrics do
    cols = integrate.finish(carry, p, spec)
    if smooth > 0:
        cols["soft_margin"] = -lse / beta
    return cols


class Evaluator:
    """Objective values (and gradients) of unit-cube points for one config's box."""

    def __init__(self, spec: Spec, base: dict, box: Box, obj: ob.Objective, batch: int,
                 smooth: float = 0.0, names=None):  # fmt: skip
        self.spec, self.box, self.obj, self.batch, self.smooth = spec, box, obj, batch, smooth
        self.names = tuple(names) if names is not None else spec.param_names
        self.base = {n: float(base[n]) for n in self.names}
        self.simulations = 0  # rollouts run (a differentiated one counts once)

    def _params(self, unit, xp, dtype):
        values = self.box.to_values(unit, xp)
        m = unit.shape[0]
        p = {n: xp.full((m,), v, dtype=dtype) for n, v in self.base.items()}
        for j, name in enumerate(self.box.names):
            p[name] = values[:, j].astype(dtype)
        return p

    def params_of(self, unit: np.ndarray) -> list[dict[str, float]]:
        """Every parameter of each point, as Python floats (what a re-run needs)."""
        p = self._params(np.atleast_2d(unit), np, np.float64)
        return [{n: float(p[n][i]) for n in self.names} for i in range(len(p[self.names[0]]))]

    def values(self, unit: np.ndarray) -> tuple[np.ndarray, dict]:
        """`(objective (m,), decoded metric columns)` of `m` points, run as the sweep runs
        a chunk (`batching.run_padded`: padded to the batch and to whole SIMD blocks per
        device, so a point's value does not depend on its slot or on `m`)."""
        unit = np.atleast_2d(np.asarray(unit, dtype=np.float64))
        m = unit.shape[0]
        p = self._params(unit, np, np.dtype(self.spec.dtype))
        cols = run_padded(self.spec, p, max(m, self.batch))
        self.simulations += m
        # the objective in float64 numpy, on the same columns and parameters as the rollout
        given = {k: np.asarray(v, dtype=np.float64) for k, v in p.items()}
        wide = {k: v if k == "status" else np.asarray(v, dtype=np.float64) for k, v in cols.items()}
        value = ob.evaluate(self.obj, {**wide, **given})
        return np.asarray(value, dtype=np.float64), mt.decode(cols, self.spec.plant)

    def value_and_grad(self, unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hard objective and its gradient in unit coordinates (float64), per point."""
        unit = np.atleast_2d(np.asarray(unit, dtype=np.float64))
        key, settle = program_key(replace(self.spec, dtype="float64", step="reference"))
        fn = _gradient(key, self.obj, self.box, tuple(self.base.items()), self.smooth)
        value, grad = jax.device_get(fn(jnp.asarray(unit), settle))
        self.simulations += unit.shape[0]
        return np.asarray(value, dtype=np.float64), np.asarray(grad, dtype=np.float64)


@functools.lru_cache(maxsize=32)
def _gradient(key: Spec, obj: ob.Objective, box: Box, base: tuple, smooth: float):
    """The jitted `vmap` of `value_and_grad` of the objective in unit coordinates, for
    `params.program_key`'s `key` (the settle step an argument)."""
    names = [n for n, _ in base]
    base = dict(base)

    def loss(u, spec):
        values = box.to_values(u, jnp)
        p = {n: jnp.asarray(base[n], jnp.float64) for n in names}
        for j, name in enumerate(box.names):
            p[name] = values[j]
        cols = {**rollout(p, spec, smooth), **p}
        hard = ob.evaluate(obj, cols)
        if smooth > 0 and obj.kind != "metric":
            return ob.evaluate(obj, {**cols, **_soft_margins(cols, obj)}), hard
        return hard, hard

    def run(u, settle):
        spec = with_settle(key, settle)
        vg = jax.value_and_grad(lambda v: loss(v, spec), has_aux=True)
        (_, hard), g = jax.vmap(vg)(u)
        return hard, g

    return jax.jit(run)


def checked_relative_margins(t, state, p, spec: Spec):
    """The relative margins of the quantities the spec's controller bounds, at `(t,
    state)`, in the order of `objective.bounded` (their minimum over time is what
    `objective.constraint_margin` reads from the metric columns)."""
    plant, law = spec.plant, spec.law
    n = plant.order
    rel = mt.relative_margins(state, p, plant)[np.flatnonzero(mt.checked_mask(law, n))]
    if law.ERROR_BOUNDED:
        kb = jnp.stack([p[b] for _, b in error_bounds(n)])
        rel = jnp.concatenate([rel, law.error_margins(t, state, p) / kb])
    return rel


def _soft_margins(cols, obj: ob.Objective) -> dict:
    """Margin columns that make `objective.constraint_margin` return the soft margin:
    every relative margin the controller bounds set to it (their minimum is then the
    soft value)."""
    soft = cols["soft_margin"]
    return {m: soft * cols[b] for m, b in ob.bounded(obj.controller, obj.order)}
