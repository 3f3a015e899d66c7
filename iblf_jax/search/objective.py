"""Search objectives: one number per sample, to be minimised (ARCH-COMP robustness).

Every objective is a pure function of a sample's metric columns and parameters (one row
of a sweep, or a batch of columns straight out of the rollout), so the search, the
summary of a sweep and the tests compute it the same way. It works on numpy arrays and
on traced JAX arrays alike (the gradient method differentiates it).

Forms, and why:

- `robustness` of "every constraint holds": while the sample stays `ok`, the smallest
  relative margin over every bounded quantity, `min(margin_x_i / kc_i, margin_u / uc,
  margin_alpha_i,d / kc_{i+1}, margin_alpha_n,d / uc)` (`margin_alpha_n,d` is in units of
  `u`, so its bound is `uc`). `metrics.margin_rel_min` covers only `x` and `u`; the
  filtered virtual controls are added because they are what leaves its bound first in
  Case 1 (condition (43)), and with them the value goes continuously to 0 as a parameter
  approaches the feasibility boundary from the `ok` side. It is in `(0, 1]` while `ok`.
  A failed sample has no depth of crossing (the rollout freezes it at its last valid
  state), so its value is `-(1 - t_fail / t_final)`, in `[-1, 0]`: any failure is `<= 0`
  (falsified at threshold 0), and an earlier failure is worse. At the boundary the value
  jumps from `0+` to `-(1 - t* / t_final)`, `t*` the time of the marginal crossing; no
  frozen rollout can close that gap, and it does not matter to a search: the `ok` side,
  where a gradient is needed, is continuous down to 0.
- `tracking` of "the constraints hold and `|z1| < z1_bound` for `t >= settle_time`":
  `min(robustness, (z1_bound - z1_tail_max) / z1_bound)` while `ok` (the paper's own
  specification, the tracking clause relative to its bound like the margins), and the
  failed value above otherwise.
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
        return np.asarray(status) == "ok"
    return status == 0


def constraint_margin(cols: Mapping, order: int):
    """The smallest relative margin over `x_i`, `u` and `alpha_{i,d}` (see the module doc)."""
    n = order
    xp = _xp(cols["margin_u"])
    bounds = [cols[f"kc{i}"] for i in range(1, n + 1)]
    rel = [cols[f"margin_x{i}"] / bounds[i - 1] for i in range(1, n + 1)]
    rel.append(cols["margin_u"] / cols["uc"])
    rel += [cols[f"margin_alpha{i}d"] / bounds[i] for i in range(1, n)]
    rel.append(cols[f"margin_alpha{n}d"] / cols["uc"])  # in units of u (metrics.margins)
    return xp.min(xp.stack(rel), axis=0)


def _failed_value(t_fail, t_final: float, require_ok: bool, xp):
    late = 1.0 - t_fail / t_final  # 1 at t = 0, 0 at t_final
    late = xp.where(xp.isfinite(late), late, 1.0)
    return FAIL_VALUE + late if require_ok else -late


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
    value = constraint_margin(cols, obj.order)
    if obj.kind == "tracking":
        tail = (obj.z1_bound - cols["z1_tail_max"]) / obj.z1_bound
        value = xp.minimum(value, xp.where(xp.isfinite(tail), tail, -1.0))
    value = xp.where(xp.isfinite(value), value, -1.0)
    return xp.where(ok, value, failed)
