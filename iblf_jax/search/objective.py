"""Search objectives: one number per sample, to be minimised (ARCH-COMP robustness).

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
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from iblf_jax.bounds import checked
from iblf_jax.status import OK_LABEL, StatusCode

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
    import jax.numpy as jnp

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
    """The objective of every sample in `cols` (metric columns plus every parameter)."""
    xp = _xp(cols["t_fail"])
    ok = is_ok(cols)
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
