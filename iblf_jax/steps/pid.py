"""The step-size controller of the error-controlled rollout: a PI controller on the
scaled error estimate (Hairer, Norsett & Wanner, *Solving ODEs I*, section II.4, and
Hairer & Wanner, *Solving ODEs II*, section IV.2; the constants of their DOPRI5 code).

The error of a step is `max_i |e_i| / (atol + rtol max(|y0_i|, |y1_i|))` over every
component of the state (the weights included): the largest, not the root mean square,
so that the few states that carry the margins are not averaged with the many weights.
A step is accepted when it is at most 1; the next step is `h * factor` with
`factor = SAFETY err^-ALPHA err_prev^BETA` clipped to `[FACTOR_MIN, FACTOR_MAX]`, no
growth right after a rejection, and on a rejection `SAFETY err^-ALPHA` (at least
`FACTOR_MIN`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SAFETY = 0.9
BETA = 0.04  # the integral (memory) exponent, Hairer-Wanner's recommendation for PI
ALPHA = 1.0 / 5.0 - 0.75 * BETA  # 1 / (q + 1), q = 4 the order of the error estimate
FACTOR_MIN, FACTOR_MAX = 0.2, 10.0
ERR_FLOOR = 1e-4  # the memory of a near-exact step, as in DOPRI5


def scaled_error(y0, y1, error, rtol: float, atol: float):
    """The step's error relative to the tolerances (inf where not finite)."""

    def leaf(a, b, e):
        scale = atol + rtol * jnp.maximum(jnp.abs(a), jnp.abs(b))
        return jnp.max(jnp.abs(e) / scale) if e.size else jnp.zeros((), e.dtype)

    err = jnp.max(jnp.stack(jax.tree.leaves(jax.tree.map(leaf, y0, y1, error))))
    return jnp.where(jnp.isfinite(err), err, jnp.inf)


def next_step(h, err, err_prev, rejected_before):
    """`(accept, h_next, err_prev_next)` for a step of size `h` with error `err`."""
    accept = err <= 1.0
    e = jnp.maximum(err, ERR_FLOOR)
    grow = SAFETY * e**-ALPHA * err_prev**BETA
    grow = jnp.clip(grow, FACTOR_MIN, jnp.where(rejected_before, 1.0, FACTOR_MAX))
    shrink = jnp.maximum(SAFETY * jnp.where(jnp.isfinite(err), e, 1e10) ** -ALPHA, FACTOR_MIN)
    factor = jnp.where(accept, grow, jnp.minimum(shrink, 0.9))
    return accept, h * factor, jnp.where(accept, e, err_prev)
