"""The integral-barrier pieces: barrier gain and the closed form of rho (eqs. 13, 24)."""

from __future__ import annotations

import jax.numpy as jnp

# Below this |r| the closed form atanh(r)/r is replaced by its Taylor series. The
# truncation error is about r^8/9: under 1e-17 at the threshold, so the series is exact
# to rounding in float64 and float32 alike, and the closed form above it has no 0/0.
_SERIES_BELOW = 1e-2


def barrier_gain(x: jnp.ndarray, bound: jnp.ndarray) -> jnp.ndarray:
    """`beta = k^2 / (k^2 - x^2)`, the factor the IBLF puts on each error (SPEC 1)."""
    bound_sq = bound * bound
    return bound_sq / (bound_sq - x * x)


def _atanh_over_r(r: jnp.ndarray) -> jnp.ndarray:
    """`atanh(r) / r`, with the series `1 + r^2/3 + r^4/5 + r^6/7` near r = 0."""
    small = jnp.abs(r) < _SERIES_BELOW
    r_safe = jnp.where(small, jnp.ones_like(r), r)  # keeps the unused branch finite
    r2 = r * r
    series = 1.0 + r2 * (1.0 / 3.0 + r2 * (1.0 / 5.0 + r2 * (1.0 / 7.0)))
    return jnp.where(small, series, jnp.arctanh(r_safe) / r_safe)


def rho(z: jnp.ndarray, a: jnp.ndarray, bound: jnp.ndarray) -> jnp.ndarray:
    """`rho(z, a; k) = int_0^1 k^2 / (k^2 - (s z + a)^2) ds`, eqs. (13), (24).

    Closed form `(k^2 / s) atanh(r) / r` with `s = k^2 - a (a + z)`, `r = z k / s`
    (SPEC 1). Defined for `|a| < k` and `|a + z| < k`, where `|r| < 1`; the naive
    difference of two atanh cancels near `z = 0` and is not used. `rho(0, a; k)` is
    `k^2 / (k^2 - a^2)`, eq. (14).
    """
    bound_sq = bound * bound
    s = bound_sq - a * (a + z)
    r = z * bound / s
    return (bound_sq / s) * _atanh_over_r(r)
