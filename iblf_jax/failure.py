"""The failure event of `iblf search` and `iblf probability`: box, objective, evaluator.

One owner for what "falsified" means (docs/guide/search.md, docs/guide/probability.md):
a sample is falsified when it crossed a constraint (its status is not `ok`) or its
objective is at or below the threshold. The search minimises the objective and counts a
trial as having reached the threshold when it falsified; the probability estimators
estimate how likely a falsification is. Three pieces:

- **The box** (`Box`): the `[sweep.vary]` ranges as the unit cube, log ranges in log space.
- **The objective** (`Objective`, `evaluate`): one number per sample, to be minimised
  (ARCH-COMP robustness), below.
- **The batched evaluator** (`Evaluator`, `rollout`), below the objective.

## The objective

Every objective is a pure function of a sample's metric columns and parameters (one row
of a sweep, or a batch of columns straight out of the rollout), so the search, the
summary of a sweep and the tests compute it the same way. It works on numpy arrays and
on traced JAX arrays alike (the gradient method differentiates it).

Forms, and why:

- `robustness` of "every constraint holds": while the sample stays `ok`, the smallest
  relative margin over the quantities the sample's controller bounds (`bounded`):
  for the IBLF `min(margin_x_i / kc_i, margin_u / uc, margin_alpha_i,d / kc_{i+1},
  margin_alpha_n,d / uc)` (`margin_alpha_n,d` is in units of `u`, so its bound is `uc`);
  for `blf` the state and input margins and its error margins `margin_z_i / kb_i`
  (`margin_z_{n+1}` in units of u); for `quadratic` the state margins only (its input is
  clipped, its filters and errors unbounded). `metrics.margin_rel_min` covers only `x`
  and `u`; the IBLF's filtered virtual controls are added because they are what leaves
  its bound first in Case 1 (condition (43)), and with them the value goes continuously
  to 0 as a parameter approaches the feasibility boundary from the `ok` side. It is in
  `(0, 1]` while `ok`, for every controller: a quantity the controller does not check
  never counts. A failed sample has no depth of crossing (the rollout freezes it at its
  last valid state), so its value is `-(1 - t_fail / t_final)`, in `[-1, 0]`: any
  failure is `<= 0` (falsified at threshold 0), and an earlier failure is worse. At the
  boundary the value jumps from `0+` to `-(1 - t* / t_final)`, `t*` the time of the
  marginal crossing; no frozen rollout can close that gap, and it does not matter to a
  search: the `ok` side, where a gradient is needed, is continuous down to 0.
- `tracking` of "the constraints hold and `|z1| < z1_bound` for `t >= settle_time`",
  with one order: **every constraint failure < every tracking violation < every sample
  that meets the specification**. While `ok`, the value is `min(robustness, r)` with
  `r = (z1_bound - z1_tail_max) / z1_bound` when `r >= 0` (the tracking clause relative
  to its bound, like the margins), and `r / (1 - r)` when `r < 0`, which maps any
  violation into `(-1, 0)` (monotone, slope 1 at 0); a failed sample is
  `-(1 + (1 - t_fail / t_final))`, in `[-2, -1]`. So a feasible sample is never ranked
  below a failure, and both are falsifications at threshold 0.
- `metric`: any numeric column, negated when maximised. A sample that fails while
  `require_ok` (or whose value is undefined, NaN) gets `FAIL_VALUE + (1 - t_fail /
  t_final)`: worse than every defined value that is below `FAIL_VALUE`, and still ordered
  by how early it failed, so an optimiser is pushed back towards the `ok` region.

`require_ok` also applies to `robustness` and `tracking`: a failed sample then gets the
`FAIL_VALUE` form instead of the negative one, so the minimum is the worst *feasible*
sample (the smallest margin that does not fail: it sits at the feasibility boundary).

**The failure event.** An `Objective` given a finite `target` (`objective_of` sets it
from `search.threshold`) puts every sample that crossed a constraint at or below it:
its value is `min(value, target)` when its status is not `ok` (unchanged for
`robustness` and `tracking` at a threshold of 0 or above, whose failures are already
`<= 0`; a `metric` sample with an undefined value, or one that ended `infeasible` with a
good metric, is thereby falsified). With `require_ok` the event is "the worst feasible
sample", whose failures are never falsified: `iblf probability` refuses it.

## The batched evaluator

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
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from iblf_jax import integrate
from iblf_jax import metrics as mt
from iblf_jax.batching import run_padded
from iblf_jax.bounds import checked, error_bounds
from iblf_jax.designs.vary import VarySpec
from iblf_jax.errors import IblfError
from iblf_jax.params import Spec, program_key, with_traced
from iblf_jax.schema.search import Search, check_box
from iblf_jax.status import OK_LABEL, StatusCode

# ---------------------------------------------------------------- the box


@dataclass(frozen=True)
class Box:
    """Names and `(low, high, log)` per searched parameter; unit coordinates in `[0, 1]`."""

    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    log: tuple[bool, ...]

    @classmethod
    def from_vary(cls, vary: Mapping[str, VarySpec]) -> Box:
        check_box(vary)
        return cls(
            names=tuple(vary),
            low=tuple(s.low for s in vary.values()),
            high=tuple(s.high for s in vary.values()),
            log=tuple(s.scale == "log" for s in vary.values()),
        )

    @property
    def dim(self) -> int:
        return len(self.names)

    def _ends(self, xp):
        lo = [math.log(a) if g else a for a, g in zip(self.low, self.log, strict=True)]
        hi = [math.log(b) if g else b for b, g in zip(self.high, self.log, strict=True)]
        return xp.asarray(lo), xp.asarray(hi)

    def to_values(self, unit, xp=np):
        """Unit coordinates `(..., dim)` -> parameter values `(..., dim)` (traceable)."""
        lo, hi = self._ends(xp)
        unit = xp.clip(unit, 0.0, 1.0)
        y = lo + unit * (hi - lo)
        log = xp.asarray(self.log)
        low, high = xp.asarray(self.low), xp.asarray(self.high)
        values = xp.clip(xp.where(log, xp.exp(y), y), low, high)
        # the faces exactly (exp(log(low)) may round past low, inside the range)
        return xp.where(unit <= 0.0, low, xp.where(unit >= 1.0, high, values))

    def to_unit(self, values, xp=np):
        lo, hi = self._ends(xp)
        log = xp.asarray(self.log)
        y = xp.where(log, xp.log(xp.where(log, values, 1.0)), values)
        return (y - lo) / (hi - lo)


# ---------------------------------------------------------------- the objective


OBJECTIVES = ("robustness", "tracking", "metric")
DIRECTIONS = ("min", "max")
FAIL_VALUE = 1e3  # a failed sample under require_ok, above any relative margin or metric


@dataclass(frozen=True)
class Objective:
    """What a search minimises; static (hashable), so a jitted rollout can close over it."""

    kind: str = "robustness"
    t_final: float = 40.0
    order: int = 2  # the plant's order n
    z1_bound: float | None = None  # tracking
    metric: str | None = None  # metric
    direction: str = "min"  # metric
    require_ok: bool = False
    controller: str = "iblf"  # whose bounded quantities count (`bounded`)
    target: float | None = None  # the threshold in objective units: the failure event

    @property
    def event(self) -> bool:
        """Whether a crossed constraint is put at or below `target` (module doc)."""
        return self.target is not None and math.isfinite(self.target) and not self.require_ok

    @property
    def sign(self) -> float:
        """+1 when the natural value is minimised, -1 when it is maximised."""
        return -1.0 if self.kind == "metric" and self.direction == "max" else 1.0

    def natural(self, objective):
        """The objective back in the units of the quantity (un-negated for `max`)."""
        return self.sign * objective


def _xp(x):
    return np if isinstance(x, np.ndarray | np.generic | float | int) else _jnp()


def _jnp():
    return jnp


def is_ok(cols: Mapping) -> object:
    """`status == ok` for integer codes (rollout output) and for strings (decoded rows)."""
    status = cols["status"]
    if (isinstance(status, np.ndarray) and status.dtype == object) or isinstance(status, str):
        return np.asarray(status) == OK_LABEL
    return status == int(StatusCode.OK)


def bounded(controller: str, order: int) -> tuple[tuple[str, str], ...]:
    """`(margin column, bound column)` of every quantity `controller` bounds, for plant
    order `order` (the module doc; each margin's bound is `iblf_jax.bounds`')."""
    from iblf_jax.controllers import get_controller

    law = get_controller(controller)
    return checked(law.CHECKED, law.ERROR_BOUNDED, order)


def constraint_margin(cols: Mapping, order: int, controller: str):
    """The smallest relative margin over the quantities `controller` bounds (module doc)."""
    xp = _xp(cols["margin_x1"])
    rel = [cols[m] / cols[b] for m, b in bounded(controller, order)]
    return xp.min(xp.stack(rel), axis=0)


def _late(t_fail, t_final: float, xp):
    late = 1.0 - t_fail / t_final  # 1 at t = 0, 0 at t_final
    return xp.where(xp.isfinite(late), late, 1.0)


def _failed_value(t_fail, t_final: float, require_ok: bool, xp):
    late = _late(t_fail, t_final, xp)
    return FAIL_VALUE + late if require_ok else -late


def tracking_clause(z1_tail_max, z1_bound: float, xp):
    """`(z1_bound - z1_tail_max) / z1_bound` when met, squeezed into `(-1, 0)` when not
    (`r / (1 - r)`); an undefined tail (NaN) counts as the worst violation, -1."""
    r = (z1_bound - z1_tail_max) / z1_bound
    r = xp.where(xp.isfinite(r), r, -xp.inf)
    squeezed = -1.0 + 1.0 / (1.0 - xp.minimum(r, 0.0))  # = r / (1 - r); -1 at r = -inf
    return xp.where(r >= 0, r, squeezed)


def evaluate(obj: Objective, cols: Mapping):
    """The objective of every sample in `cols` (metric columns plus every parameter); with
    `obj.event`, every sample that crossed a constraint at or below `obj.target`."""
    xp = _xp(cols["t_fail"])
    ok = is_ok(cols)
    value = _objective(obj, cols, ok, xp)
    return xp.where(ok, value, xp.minimum(value, obj.target)) if obj.event else value


def falsified(obj: Objective, cols: Mapping):
    """The failure event of `iblf search` and `iblf probability`: a crossed constraint, or
    the objective at or below the threshold (`obj.target`)."""
    if obj.target is None:
        raise IblfError("falsified: the objective has no threshold (target)")
    return (evaluate(obj, cols) <= obj.target) | ~is_ok(cols)


def _objective(obj: Objective, cols: Mapping, ok, xp):
    failed = _failed_value(cols["t_fail"], obj.t_final, obj.require_ok, xp)
    if obj.kind == "metric":
        value = obj.sign * cols[obj.metric]
        bad = ~xp.isfinite(value) | (~ok if obj.require_ok else False)
        fallback = _failed_value(cols["t_fail"], obj.t_final, True, xp)
        return xp.where(bad, fallback, value)
    value = constraint_margin(cols, obj.order, obj.controller)
    value = xp.where(xp.isfinite(value), value, -1.0)
    if obj.kind == "tracking":
        value = xp.minimum(value, tracking_clause(cols["z1_tail_max"], obj.z1_bound, xp))
        if not obj.require_ok:  # failures below every feasible sample: [-2, -1]
            failed = -1.0 - _late(cols["t_fail"], obj.t_final, xp)
    return xp.where(ok, value, failed)


def objective_of(cfg) -> Objective:
    """The objective of a config's `[search]` table (`Search()` without one), with the
    failure event at its threshold (`Search.target`)."""
    s = cfg.search or Search()
    spec = cfg.spec()
    return Objective(kind=s.objective, t_final=spec.t_final, order=cfg.plant_model.order,
                     z1_bound=s.z1_bound, metric=s.metric, direction=s.direction,
                     require_ok=s.require_ok, controller=spec.controller,
                     target=float(s.target))  # fmt: skip


# ---------------------------------------------------------------- the batched evaluator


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

    def __init__(self, spec: Spec, base: dict, box: Box, obj: Objective, batch: int,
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
        value = evaluate(self.obj, {**wide, **given})
        return np.asarray(value, dtype=np.float64), mt.decode(cols, self.spec.plant)

    def value_and_grad(self, unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hard objective and its gradient in unit coordinates (float64), per point."""
        unit = np.atleast_2d(np.asarray(unit, dtype=np.float64))
        key, traced = program_key(
            replace(self.spec, dtype="float64", step="reference"), horizon=False
        )  # reverse mode: a loop of known length
        fn = _gradient(key, self.obj, self.box, tuple(self.base.items()), self.smooth)
        value, grad = jax.device_get(fn(jnp.asarray(unit), traced))
        self.simulations += unit.shape[0]
        return np.asarray(value, dtype=np.float64), np.asarray(grad, dtype=np.float64)


@functools.lru_cache(maxsize=32)
def _gradient(key: Spec, obj: Objective, box: Box, base: tuple, smooth: float):
    """The jitted `vmap` of `value_and_grad` of the objective in unit coordinates, for
    `params.program_key`'s `key` (the settle step an argument; the horizon fixed)."""
    names = [n for n, _ in base]
    base = dict(base)

    def loss(u, spec):
        values = box.to_values(u, jnp)
        p = {n: jnp.asarray(base[n], jnp.float64) for n in names}
        for j, name in enumerate(box.names):
            p[name] = values[j]
        cols = {**rollout(p, spec, smooth), **p}
        hard = evaluate(obj, cols)
        if smooth > 0 and obj.kind != "metric":
            return evaluate(obj, {**cols, **_soft_margins(cols, obj)}), hard
        return hard, hard

    def run(u, traced):
        spec = with_traced(key, traced)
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


def _soft_margins(cols, obj: Objective) -> dict:
    """Margin columns that make `objective.constraint_margin` return the soft margin:
    every relative margin the controller bounds set to it (their minimum is then the
    soft value)."""
    soft = cols["soft_margin"]
    return {m: soft * cols[b] for m, b in bounded(obj.controller, obj.order)}
