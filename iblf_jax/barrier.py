"""The integral-barrier pieces: barrier gain and a closed form of rho (eqs. 13, 24)."""

from __future__ import annotations

import jax.numpy as jnp

# Below this w the closed form log1p(w)/w is replaced by its Taylor series. The
# truncation error is about w^5/6: under 2e-16 at the threshold, so the series is exact
# to rounding in float64 and float32 alike, and the closed form above it has no 0/0.
_SERIES_BELOW = 1e-3


def barrier_gain(x: jnp.ndarray, bound: jnp.ndarray) -> jnp.ndarray:
    """`beta = k^2 / (k^2 - x^2)`, the factor the IBLF puts on each error (docs/design.md §1.3)."""
    return 1.0 / ((1.0 - x / bound) * (1.0 + x / bound))


def _log1p_over_w(w: jnp.ndarray) -> jnp.ndarray:
    """`log1p(w) / w` for `w >= 0`, with the series `1 - w/2 + w^2/3 - w^3/4 + w^4/5`."""
    small = w < _SERIES_BELOW
    w_safe = jnp.where(small, jnp.ones_like(w), w)  # keeps the unused branch finite
    series = 1.0 + w * (-0.5 + w * (1.0 / 3.0 + w * (-0.25 + w * 0.2)))
    return jnp.where(small, series, jnp.log1p(w_safe) / w_safe)


def rho(z: jnp.ndarray, a: jnp.ndarray, bound: jnp.ndarray) -> jnp.ndarray:
    """`rho(z, a; k) = int_0^1 k^2 / (k^2 - (s z + a)^2) ds`, eqs. (13), (24).

    Defined for `|a| < k` and `|a + z| < k`. The integral is
    `(k / 2z) log[(k + a + z)(k - a) / ((k - a - z)(k + a))]`; written as
    `(k^2 / G) log1p(w) / w` with `w = 2 |z| k / G` and `G` the product of the two gaps
    on the side `z` moves towards (`G = (k - a - z)(k + a)` for `z > 0`,
    `(k + a + z)(k - a)` for `z < 0`), nothing cancels anywhere in the domain.

    Departure (docs/design.md §1.7, §7) from the equivalent `(k^2/s) atanh(r)/r`: there
    `1 - |r|` is itself a product of the two gaps and rounds to 0 when `a` and `a + z`
    approach opposite edges (rho then comes out inf though it is finite); this form keeps
    full accuracy there and costs one `log1p` instead of `atanh`'s two. Like that form
    it never uses the cancelling difference of two `atanh`. `rho(0, a; k) =
    k^2 / (k^2 - a^2)`, eq. (14).
    """
    x = a + z
    gap = jnp.where(z >= 0, (bound - x) * (bound + a), (bound + x) * (bound - a))
    w = 2.0 * jnp.abs(z) * bound / gap
    return (bound * bound / gap) * _log1p_over_w(w)
