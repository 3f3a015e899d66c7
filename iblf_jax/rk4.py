"""The pieces of a fixed-step RK4 step that the reference step (`integrate.rk4_step`) and
the factored one (`rk4_factored.rk4_step_factored`) share: the Butcher table, the stage sums,
the exponential filter stages of `integrator = "etd4"`, the sphere tolerance of a step's
start state and the first-bad-stage rule."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from iblf_jax.adaptation import sphere_tol
from iblf_jax.params import Spec


@dataclass(frozen=True)
class ButcherTableau:
    """An explicit Runge-Kutta method; static (not a pytree)."""

    a: tuple[tuple[float, ...], ...]  # lower-triangular rows for stages 2..s
    b: tuple[float, ...]
    c: tuple[float, ...]


RK4 = ButcherTableau(
    a=((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
    b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
    c=(0.0, 0.5, 0.5, 1.0),
)


class Step(NamedTuple):
    """One (sub)step's result: the next state and what the located projection reads."""

    y: object  # closed_loop.State: weights on their balls (frozen), `end_of_step_input` done
    out: object  # closed_loop.Outputs, at the start state
    crossed: jnp.ndarray
    nonfinite: jnp.ndarray
    norm_sq_end: tuple  # |theta_i|^2 at the end, before the rescale
    inner: tuple  # theta_i . theta_i' at the start state (stage 1)
    push_end: tuple  # theta_i . (unprojected rate) at the last stage state (`t + h`)


def axpy(y, dt, coeffs, ks):
    """`y + dt * sum_j coeffs[j] k_j` over a pytree, skipping zero coefficients."""
    terms = [(c, k) for c, k in zip(coeffs, ks, strict=False) if c != 0.0]

    def combine(y_leaf, *k_leaves):
        acc = y_leaf
        for (c, _), k_leaf in zip(terms, k_leaves, strict=True):
            acc = acc + (dt * c) * k_leaf
        return acc

    return jax.tree.map(combine, y, *(k for _, k in terms))


# ---------------------------------------------------------------- exponential filter stages
#
# `integrator = "etd4"` (docs/design.md §3.6): the command filters (16), (27),
# `alpha_{i,d}' = (alpha_i - alpha_{i,d}) / tau_i`, are `y' = L y + N` with the linear part
# `L = -1 / tau_i` integrated exactly and the forcing `N = alpha_i / tau_i` by Krogstad's
# exponential RK4 (ETDRK4-B; Hochbruck & Ostermann, Acta Numerica 2010, sec. 2.3) on the
# same four stages as classic RK4, to which it reduces as `tau_i -> inf`. Every other
# state keeps the classic tableau. A stage's filter state is
# `E_s alpha_{i,d} + sum_j G_sj alpha_i(stage j)`, with `E_s = exp(c_s z)`,
# `G_sj = -z a_sj(z)`, `z = -dt / tau_i`.

_SERIES_TERMS = 20  # |z| < 1: the phi series to 1/23! (below float64 rounding)


def phi123(z):
    """`phi_1, phi_2, phi_3` of `z <= 0`: `phi_k(z) = sum_m z^m / (m + k)!`.

    The series for `|z| < 1`, where the closed forms cancel (`phi_3(-1e-3)` in float32
    would keep no digit); the recurrence `phi_{k+1} = (phi_k - 1/k!) / z` from
    `expm1` beyond, where it loses at most a few bits.
    """
    small = jnp.abs(z) < 1.0
    zs = jnp.where(small, z, 0.0)
    zl = jnp.where(small, -1.0, z)
    series = []
    for k in (1, 2, 3):
        acc = jnp.zeros_like(z)
        for m in reversed(range(_SERIES_TERMS)):
            acc = acc * zs + 1.0 / math.factorial(m + k)
        series.append(acc)
    p1 = jnp.expm1(zl) / zl
    p2 = (p1 - 1.0) / zl
    p3 = (p2 - 0.5) / zl
    return tuple(jnp.where(small, s, c) for s, c in zip(series, (p1, p2, p3), strict=True))


class FilterStages(NamedTuple):
    """The filter coefficients of one step, per filter (arrays of shape (n,)).

    `exp[s]` multiplies the step's start state for stage state `s + 2` (the last entry:
    the step's result); `gain[s][j]` multiplies stage `j + 1`'s virtual control.
    """

    exp: tuple
    gain: tuple


def etd4_filter_stages(dt: float, tau) -> FilterStages:
    """Krogstad's ETDRK4 coefficients for `alpha_d' = (alpha - alpha_d) / tau`."""
    z = -dt / tau
    e_half, e_full = jnp.exp(0.5 * z), jnp.exp(z)
    h1, h2, _ = phi123(0.5 * z)
    f1, f2, f3 = phi123(z)
    g = lambda a: -z * a  # noqa: E731  (dt a_sj N_j with N_j = alpha_j / tau)
    gain = (
        (g(0.5 * h1),),
        (g(0.5 * h1 - h2), g(h2)),
        (g(f1 - 2.0 * f2), None, g(2.0 * f2)),
        (g(f1 - 3.0 * f2 + 4.0 * f3), g(2.0 * f2 - 4.0 * f3), g(2.0 * f2 - 4.0 * f3),
         g(4.0 * f3 - f2)),
    )  # fmt: skip
    return FilterStages(exp=(e_half, e_half, e_full, e_full), gain=gain)


def filter_stages(spec: Spec, p, h=None) -> FilterStages | None:
    """The exponential filter coefficients of a step of length `h` (default `spec.dt`),
    or `None` for plain RK4."""
    if spec.integrator == "rk4":
        return None
    tau = jnp.stack([p[f"tau{i}"] for i in range(1, spec.plant.order + 1)])
    return etd4_filter_stages(spec.dt if h is None else h, tau)


def filter_state(y_alpha_d, alpha_d_rk4, stages: FilterStages | None, s: int, alphas):
    """Stage state `s + 2` of the filters (the step's result for the last `s`).

    `alpha_d_rk4` is the classic RK4 combination, kept as it is for `integrator = "rk4"`.
    """
    if stages is None:
        return alpha_d_rk4
    acc = stages.exp[s] * y_alpha_d
    for g, a in zip(stages.gain[s], alphas, strict=True):
        if g is not None:
            acc = acc + g * a
    return acc


def start_tol(spec: Spec) -> float:
    """The sphere tolerance of the mode decided at a step's start state."""
    return 0.0 if spec.projection == "pointwise" else sphere_tol(spec.jnp_dtype)


def first_bad(flags, new_flags):
    """Keep the flags of the earliest state (stage order) at which anything went wrong.

    States after it were reached through a vector field evaluated outside the domain,
    so what they cross says nothing; within one state, docs/design.md §3.3 decides.
    """
    found = jnp.any(flags[0]) | jnp.any(flags[1])
    return tuple(jnp.where(found, old, new) for old, new in zip(flags, new_flags, strict=True))
