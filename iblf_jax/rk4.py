"""The pieces of a fixed-step RK4 step that the reference step (`integrate.rk4_step`) and
the factored one (`fast.rk4_step_factored`) share: the Butcher table, the stage sums,
the sphere tolerance of a step's start state and the first-bad-stage rule."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from iblf_jax import controller as ctl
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


def axpy(y, dt, coeffs, ks):
    """`y + dt * sum_j coeffs[j] k_j` over a pytree, skipping zero coefficients."""
    terms = [(c, k) for c, k in zip(coeffs, ks, strict=False) if c != 0.0]

    def combine(y_leaf, *k_leaves):
        acc = y_leaf
        for (c, _), k_leaf in zip(terms, k_leaves, strict=True):
            acc = acc + (dt * c) * k_leaf
        return acc

    return jax.tree.map(combine, y, *(k for _, k in terms))


def start_tol(spec: Spec) -> float:
    """The sphere tolerance of the mode decided at a step's start state."""
    return ctl.sphere_tol(spec.jnp_dtype) if spec.projection == "frozen" else 0.0


def first_bad(flags, new_flags):
    """Keep the flags of the earliest state (stage order) at which anything went wrong.

    States after it were reached through a vector field evaluated outside the domain,
    so what they cross says nothing; within one state, docs/design.md §3.3 decides.
    """
    found = jnp.any(flags[0]) | jnp.any(flags[1])
    return tuple(jnp.where(found, old, new) for old, new in zip(flags, new_flags, strict=True))
