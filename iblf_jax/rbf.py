"""Raised-cosine RBF networks on tensor-product grids (eqs. 5-7): their features.

The grid itself, `RBFNetwork`, is `iblf_jax.rbf_grid` (no JAX: a plant is read without it).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from iblf_jax.rbf_grid import RBFNetwork


def raised_cosine(x: jnp.ndarray, centres, radius: float) -> jnp.ndarray:
    """`xi(x; c, sigma)`, eq. (6): `0.5 (1 + cos(pi (x - c) / sigma))` inside the radius.

    One cosine and one sine of `pi x / sigma` serve every centre, by the angle-difference
    identity `cos(a - b) = cos a cos b + sin a sin b` with `b = pi c / sigma` constant:
    exact up to rounding (absolute error a few ulp), and 2 transcendentals per input
    instead of one per centre (tests/test_rbf.py checks it against a per-neuron loop of
    the textbook form).
    """
    c = np.asarray(centres, dtype=np.float64)
    angle = np.pi / radius
    cos_c = jnp.asarray(np.cos(angle * c), dtype=x.dtype)
    sin_c = jnp.asarray(np.sin(angle * c), dtype=x.dtype)
    a = angle * x
    cos_u = jnp.cos(a) * cos_c + jnp.sin(a) * sin_c
    inside = jnp.abs(x - jnp.asarray(c, dtype=x.dtype)) <= radius
    # At the support edge the identity can round a hair past -1: clip to [0, 1].
    return jnp.where(inside, jnp.clip(0.5 + 0.5 * cos_u, 0.0, 1.0), 0.0)


def factors(net: RBFNetwork, x: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
    """The per-input factors `xi(x_j; c_sj, sigma_j)` of a network, one array per input."""
    return tuple(
        raised_cosine(x[j], cs, radius)
        for j, (cs, radius) in enumerate(zip(net.centres, net.radii, strict=True))
    )


def outer(factor_list: tuple[jnp.ndarray, ...]) -> jnp.ndarray:
    """The flattened outer product of per-input factors, first input slowest."""
    phi = factor_list[0]
    for f in factor_list[1:]:
        phi = (phi[:, None] * f[None, :]).reshape(-1)
    return phi


def features(net: RBFNetwork, x: jnp.ndarray) -> jnp.ndarray:
    """`Phi(x_1..x_i)`, eq. (5): per-input factors, then their outer product, flattened.

    With the factors computed once per input, a 5 x 11 grid costs 16 factors, not 55.
    """
    return outer(factors(net, x))
