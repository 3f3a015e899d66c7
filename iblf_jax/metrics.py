"""Failure detection, status codes and the online metric reductions (docs/design.md §3, §4).

Everything here is reduced in the scan carry: a sweep never stores a trajectory.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from iblf_jax.bounds import state_bounds
from iblf_jax.closed_loop import Outputs, State
from iblf_jax.columns import metric_names
from iblf_jax.controllers import error_bounded
from iblf_jax.controllers.base import Controller
from iblf_jax.params import Params, Spec
from iblf_jax.plants.base import Plant
from iblf_jax.status import LABELS, NO_VAR, StatusCode

# The status codes as plain ints for the rollout, and their table values, from their
# owner `iblf_jax.status` (first match wins within a state, docs/design.md §3.3).
STATUSES = LABELS
OK, STATE_VIOLATION, INPUT_VIOLATION, INFEASIBLE, NONFINITE, MAX_STEPS = map(int, StatusCode)


def fail_var_names(plant: Plant, controller: str) -> tuple[str, ...]:
    """Names that `fail_var` indexes: the bounded quantities, then the weights, then (for
    a controller with bounds on its errors, `blf`) `z1..z{n+1}`."""
    n = plant.order
    bounded = [f"x{i}" for i in range(1, n + 1)] + ["u"]
    bounded += [f"alpha{i}d" for i in range(1, n + 1)]
    errors = _error_names(n) if error_bounded(controller) else ()
    return (*bounded, *(f"theta{i}" for i in plant.learned), *errors)


def _error_names(n: int) -> tuple[str, ...]:
    return tuple(f"z{i}" for i in range(1, n + 2))


def checked_mask(law: Controller, n: int) -> np.ndarray:
    """Which of `x_1..x_n, u, alpha_{1,d}..alpha_{n,d}` end a run for this controller."""
    return np.array([g in law.CHECKED for g, _, _ in state_bounds(n)])


def margins(state: State, p: Params, plant: Plant) -> jnp.ndarray:
    """`bound - |q|` for `x_1..x_n`, `u`, `alpha_{1,d}..alpha_{n,d}` (units of u for n;
    the bound of each: `bounds.state_bounds`)."""
    n = plant.order
    kc = jnp.stack([p[f"kc{i}"] for i in range(1, n + 1)])
    alpha_bounds = jnp.concatenate([kc[1:], (p["b_hat"] * p["uc"])[None]])
    alpha_margin = alpha_bounds - jnp.abs(state.alpha_d)
    alpha_margin = alpha_margin.at[n - 1].divide(p["b_hat"])  # vc - |alpha_nd| in units of u
    return jnp.concatenate(
        [kc - jnp.abs(state.x), (p["uc"] - jnp.abs(state.u))[None], alpha_margin]
    )


def relative_margins(state: State, p: Params, plant: Plant) -> jnp.ndarray:
    """`margins` over their bounds (`bounds.state_bounds`: `kc_i` for `x_i`, `uc` for `u`
    and for `alpha_{n,d}`, whose margin is in units of `u`, `kc_{i+1}` for `alpha_{i,d}`);
    1 at the centre, 0 on the bound (the objective of a worst-case search)."""
    bound = jnp.stack([p[b] for _, _, b in state_bounds(plant.order)])
    return margins(state, p, plant) / bound


def violations(
    state: State, p: Params, plant: Plant, theta_finite=None, *, t=None, law: Controller
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """`(crossed, nonfinite)`: per bounded quantity, margin <= 0; per variable, non-finite.

    `theta_finite` (one boolean per network) replaces the check of the weight vectors
    where the caller knows it without reading them (the fast rollout). `law` is the
    controller variant (`iblf_jax.controllers`): it decides which bounds count
    (`law.CHECKED`) and adds its bounds on the errors `z_i` at time `t` after the others.
    """
    crossed = margins(state, p, plant) <= 0  # NaN compares False: left to `nonfinite`
    if not np.all(checked := checked_mask(law, plant.order)):
        crossed = crossed & jnp.asarray(checked)
    if law.ERROR_BOUNDED:
        crossed = jnp.concatenate([crossed, law.error_margins(t, state, p) <= 0])
    if theta_finite is None:
        theta_finite = [jnp.all(jnp.isfinite(th)) for th in state.theta]
    nonfinite = jnp.concatenate(
        [
            ~jnp.isfinite(state.x),
            ~jnp.isfinite(state.u)[None],
            ~jnp.isfinite(state.alpha_d),
            *(~jnp.asarray(ok)[None] for ok in theta_finite),
        ]
    )
    return crossed, nonfinite


def no_violations(plant: Plant, law: Controller) -> tuple[jnp.ndarray, jnp.ndarray]:
    """All-clear `(crossed, nonfinite)` flags, shaped as `violations` returns them."""
    n = plant.order
    errors = n + 1 if law.ERROR_BOUNDED else 0
    return jnp.zeros(2 * n + 1 + errors, bool), jnp.zeros(2 * n + 1 + len(plant.learned), bool)


def classify(crossed: jnp.ndarray, nonfinite: jnp.ndarray, n: int):
    """Status code and `fail_var` index from the flags, first match wins (docs/design.md §3.3).

    `crossed` beyond its first `2n + 1` entries holds a controller's bounds on the errors
    (`blf`: `|z_i| >= kb_i`): they count as `infeasible` (the law is undefined there, as
    it is outside rho's domain for the IBLF), after the filter states, and index the
    names after the weights (`fail_var_names`).
    """
    groups = (
        (STATE_VIOLATION, 0, crossed[:n]),
        (INPUT_VIOLATION, n, crossed[n : n + 1]),
        (INFEASIBLE, n + 1, crossed[n + 1 : 2 * n + 1]),
        (INFEASIBLE, nonfinite.shape[0], crossed[2 * n + 1 :]),
        (NONFINITE, 0, nonfinite),
    )
    code, var = jnp.asarray(OK), jnp.asarray(NO_VAR)
    for group_code, offset, flags in reversed(groups):
        if flags.shape[0] == 0:
            continue
        hit = jnp.any(flags)
        code = jnp.where(hit, group_code, code)
        var = jnp.where(hit, offset + jnp.argmax(flags), var)
    return code, var


class Running(NamedTuple):
    """The scan carry of the online reductions for one sample (docs/design.md §4)."""

    margin: jnp.ndarray  # (2n+1,) min over time of `margins`
    error_margin: jnp.ndarray  # (n+1,) min over time of `law.error_margins` (blf), else (0,)
    z1_max: jnp.ndarray
    z1_tail_max: jnp.ndarray
    z1_tail_sumsq: jnp.ndarray
    tail_count: jnp.ndarray
    z1_iae: jnp.ndarray
    z1_prev: jnp.ndarray  # |z_1| at the previous step end (trapezoid rule for the IAE)
    f_err_tail_max: jnp.ndarray  # (len(learned),)
    theta_ratio_max: jnp.ndarray  # (len(learned),)
    filter_err_max: jnp.ndarray  # (n,)
    u_abs_max: jnp.ndarray
    udot_abs_max: jnp.ndarray
    u_sumsq: jnp.ndarray
    count: jnp.ndarray


def init_running(plant: Plant, dtype, law) -> Running:
    n, m = plant.order, len(plant.learned)
    zero, big = jnp.zeros((), dtype), jnp.full((), jnp.inf, dtype)
    return Running(
        margin=jnp.full(2 * n + 1, jnp.inf, dtype),
        error_margin=jnp.full(n + 1 if law.ERROR_BOUNDED else 0, jnp.inf, dtype),
        z1_max=zero, z1_tail_max=zero, z1_tail_sumsq=zero, tail_count=zero,
        z1_iae=zero, z1_prev=big,
        f_err_tail_max=jnp.zeros(m, dtype), theta_ratio_max=jnp.zeros(m, dtype),
        filter_err_max=jnp.zeros(n, dtype),
        u_abs_max=zero, udot_abs_max=zero, u_sumsq=zero, count=zero,
    )  # fmt: skip


def update(run: Running, out: Outputs, state: State, p: Params, step, alive, spec: Spec):
    """Fold the step end `t = step dt` into the reductions, if the sample is `alive`."""
    plant = spec.plant
    dt = jnp.asarray(spec.dt, run.z1_max.dtype)
    tail = step >= spec.settle_steps
    z1 = jnp.abs(out.z[0])
    learned = [i - 1 for i in plant.learned]
    err = jnp.abs(out.f - out.fhat)
    f_err = jnp.stack([err[i] for i in learned]) if learned else run.f_err_tail_max
    c_theta = [p[f"c_theta{i}"] for i in plant.learned]
    ratio = jnp.stack(
        [jnp.sqrt(n2) / c for n2, c in zip(out.theta_norm_sq, c_theta, strict=True)]
    ) if learned else run.theta_ratio_max  # fmt: skip
    first = run.count == 0
    # a graded step's coarse step end stands for `spec.weight` fine ones in the rms
    # averages (docs/design.md §3.7); a uniform step adds its terms unscaled
    weighted = (lambda v: v) if spec.weight == 1.0 else (lambda v: spec.weight * v)
    if spec.weight != 1.0:  # the IAE's interval before the piece's first step is fine
        width = jnp.where(step == spec.joined_at, dt / spec.weight, dt)
    else:
        width = dt
    if spec.law.ERROR_BOUNDED:  # at the step end's time, as `violations` checks them
        error_margin = spec.law.error_margins(step.astype(dt.dtype) * dt, state, p)
        error_margin = jnp.minimum(run.error_margin, error_margin)
    else:
        error_margin = run.error_margin
    new = Running(
        margin=jnp.minimum(run.margin, margins(state, p, plant)),
        error_margin=error_margin,
        z1_max=jnp.maximum(run.z1_max, z1),
        z1_tail_max=jnp.where(tail, jnp.maximum(run.z1_tail_max, z1), run.z1_tail_max),
        z1_tail_sumsq=run.z1_tail_sumsq + jnp.where(tail, weighted(z1 * z1), 0.0),
        tail_count=run.tail_count + jnp.where(tail, weighted(1.0), 0.0),
        z1_iae=run.z1_iae + jnp.where(first, 0.0, 0.5 * width * (run.z1_prev + z1)),
        z1_prev=z1,
        f_err_tail_max=jnp.where(tail, jnp.maximum(run.f_err_tail_max, f_err), run.f_err_tail_max),
        theta_ratio_max=jnp.maximum(run.theta_ratio_max, ratio),
        filter_err_max=jnp.maximum(run.filter_err_max, jnp.abs(out.alpha - state.alpha_d)),
        u_abs_max=jnp.maximum(run.u_abs_max, jnp.abs(state.u)),
        udot_abs_max=jnp.maximum(run.udot_abs_max, jnp.abs(out.u_dot)),
        u_sumsq=run.u_sumsq + weighted(state.u * state.u),
        count=run.count + weighted(1.0),
    )
    return Running(*(jnp.where(alive, a, b) for a, b in zip(new, run, strict=True)))


def finalize(run: Running, p: Params, spec: Spec) -> dict[str, jnp.ndarray]:
    """The metric columns from the carry. Undefined values (no valid step end, or no step
    end in the tail because the sample failed before `settle_time`) are NaN."""
    plant = spec.plant
    n = plant.order
    nan = jnp.full((), jnp.nan, run.z1_max.dtype)
    has = run.count > 0
    has_tail = run.tail_count > 0

    def defined(value, ok=has):
        return jnp.where(ok, value, nan)

    # margin_rel_min: over x_1..x_n and u (the first n + 1 margins), each over its bound
    rel_bound = jnp.stack([p[b] for g, _, b in state_bounds(n) if g in ("x", "u")])
    rel = run.margin[: n + 1] / rel_bound
    cols = {}
    for i in range(n):
        cols[f"margin_x{i + 1}"] = defined(run.margin[i])
    cols["margin_u"] = defined(run.margin[n])
    for i in range(n):
        cols[f"margin_alpha{i + 1}d"] = defined(run.margin[n + 1 + i])
    for i in range(run.error_margin.shape[0]):
        cols[f"margin_z{i + 1}"] = defined(run.error_margin[i])
    cols["margin_rel_min"] = defined(jnp.min(rel))
    cols["z1_max"] = defined(run.z1_max)
    cols["z1_tail_max"] = defined(run.z1_tail_max, has_tail)
    cols["z1_tail_rms"] = defined(
        jnp.sqrt(run.z1_tail_sumsq / jnp.maximum(run.tail_count, 1)), has_tail
    )
    cols["z1_iae"] = defined(run.z1_iae)
    for k, i in enumerate(plant.learned):
        cols[f"f_err{i}_tail_max"] = defined(run.f_err_tail_max[k], has_tail)
    for k, i in enumerate(plant.learned):
        cols[f"theta{i}_ratio_max"] = defined(run.theta_ratio_max[k])
    for i in range(n):
        cols[f"filter_err{i + 1}_max"] = defined(run.filter_err_max[i])
    cols["u_abs_max"] = defined(run.u_abs_max)
    cols["udot_abs_max"] = defined(run.udot_abs_max)
    cols["u_rms"] = defined(jnp.sqrt(run.u_sumsq / jnp.maximum(run.count, 1)))
    assert tuple(cols) == metric_names(plant, spec.controller)
    return cols


def decode(cols: dict, plant: Plant) -> dict:
    """Metric columns as numpy, with `status` and `fail_var` as strings (docs/design.md §4 rows).

    Works for one sample (scalars) and for a batch (1-d arrays) alike, and for every
    controller (the error names `z_i` of `blf` follow the IBLF's names).
    """
    # the names every controller shares are the IBLF's; a controller's error names follow
    names = [*fail_var_names(plant, "iblf"), *_error_names(plant.order), ""]  # -1 -> ""
    names = np.asarray(names, dtype=object)
    shared = metric_names(plant, "iblf")
    out = {name: np.asarray(cols[name], dtype=np.float64) for name in shared}
    out |= {k: np.asarray(v, dtype=np.float64) for k, v in cols.items() if k.startswith("margin_z")}
    out["status"] = np.asarray(STATUSES, dtype=object)[np.asarray(cols["status"], dtype=int)]
    out["t_fail"] = np.asarray(cols["t_fail"], dtype=np.float64)
    out["fail_var"] = names[np.asarray(cols["fail_var"], dtype=int)]
    return out
