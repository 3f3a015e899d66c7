"""The adaptive law (38) with its projection (39), shared by every controller variant.

`theta_i' = Proj(p_i Phi_i g_i z_i)` with the gain `g_i` of the variant's step i
(`controllers.base.Law.gain`; the IBLF's `beta_i`), kept on the ball `|theta_i| <= c_theta_i`
(docs/design.md §1.6, §1.9).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

# Frozen projection: a network counts as on its sphere from this fraction of c_theta.
SPHERE_TOL = 1e-9


def sphere_tol(dtype) -> float:
    """The `1e-9` of docs/design.md §1.9, widened to `64 eps` where larger (float32: 7.6e-6).

    In float32 `1 - 1e-9 == 1`: a weight vector rescaled onto its ball lands a few ulp
    inside, the next step counts as interior and leaves the ball again, and the mode
    chatters (z1 then departs from float64 by ~3e-4 instead of ~1e-6).
    """
    return max(SPHERE_TOL, 64 * float(jnp.finfo(dtype).eps))


class WeightRate(NamedTuple):
    """`theta_i' = c Phi_i - s theta_i`: the adaptive law (38) with the projection (39).

    The unprojected rate is `c Phi_i` with `c = p_i g_i z_i`; on the sphere, (39)
    removes its outward normal part, `theta_i (theta_i . c Phi_i) / |theta_i|^2`, so
    `s = c fhat_i / |theta_i|^2` there and 0 inside. Both rollouts integrate this form:
    the reference one with explicit vectors, the fast one with its coefficients.
    """

    c: jnp.ndarray
    s: jnp.ndarray
    sliding: jnp.ndarray  # the mode used
    push: jnp.ndarray  # theta_i . c Phi_i: the unprojected rate's outward part, times |theta_i|


def weight_rate(fhat_i, norm_sq, g_i, z_i, p_i, c_theta, tol: float, sliding=None, release=None):
    """The coefficients of eqs. (38), (39) from `fhat_i = theta_i . Phi_i` and `|theta_i|^2`.

    `g_i` is step i's gain (`Law.gain`; the IBLF's `beta_i`). `sliding=None` decides the
    mode here: on the sphere when `|theta| >= c (1 - tol)` and the rate points outward,
    `theta . c Phi = c fhat > 0` (pointwise (39) with `tol = 0`, the start of a frozen
    step with `tol = sphere_tol`); otherwise the mode given is held. `release` (a
    boolean) forces the interior mode where it is true: the located projection's
    network that leaves its sphere at this state (`iblf_jax.located`).
    """
    c = p_i * g_i * z_i  # (38)
    inner = c * fhat_i
    if sliding is None:
        sliding = (norm_sq >= (c_theta * (1.0 - tol)) ** 2) & (inner > 0)  # (39)
    if release is not None:
        sliding = sliding & ~release
    safe = jnp.where(norm_sq > 0, norm_sq, 1.0)
    return WeightRate(c, jnp.where(sliding, inner / safe, 0.0), sliding, inner)


def rescale_factor(norm_sq, c_theta):
    """After a step, `theta <- theta * factor` puts it back on the ball (docs/design.md §1.9)."""
    norm = jnp.sqrt(norm_sq)
    return jnp.where(norm > c_theta, c_theta / jnp.where(norm > 0, norm, 1.0), 1.0)


def rescale_to_ball(theta, c_theta):
    """After a step, put `theta` back on the ball `|theta| <= c_theta` (docs/design.md §1.9)."""
    return theta * rescale_factor(jnp.sum(theta * theta, axis=-1), c_theta)
