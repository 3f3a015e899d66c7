"""Log-type barrier Lyapunov functions on the errors (Tee, Ge and Tay 2009; Tee and Ge
2011), with the IBLF design's networks, adaptive laws, command filters and extended input.

`V_i = (kb_i^2 / 2) log(kb_i^2 / (kb_i^2 - z_i^2))` for i = 1..n+1 (`z_{n+1} = v -
alpha_{n,d}` with bound `b_hat kb_{n+1}`), so `g_i = kb_i^2 / (kb_i^2 - z_i^2)`: the
log barrier of Tee et al. scaled by `kb_i^2`, which makes `g_i = 1` at `z_i = 0` like the
IBLF's `beta_i` at `x_i = 0` and lets all controllers share one set of gains
(`docs/baselines.md`). The law is defined while `|z_i| < kb_i`: a run that reaches a bound
fails as `infeasible` with `fail_var = z{i}`.
"""

from __future__ import annotations

import jax.numpy as jnp

from iblf_jax.barrier import barrier_gain
from iblf_jax.controllers import catalog
from iblf_jax.controllers.base import Law
from iblf_jax.controllers.errors import error_backstepping
from iblf_jax.signals import reference

CHECKED = ("x", "u")  # plus the error bounds below; alpha_{i,d} is unbounded here
ERROR_BOUNDED = catalog.ERROR_BOUNDED["blf"]  # True
extra_param_names = catalog.blf_param_names  # kb1..kb{n+1}
extra_defaults = catalog.blf_defaults  # rule (B6) of docs/baselines.md


def error_bounds(p, n: int) -> jnp.ndarray:
    """`kb_1..kb_n` and the bound on `z_{n+1}` in units of v, `b_hat kb_{n+1}`."""
    kb = [p[f"kb{i}"] for i in range(1, n + 1)]
    return jnp.stack([*kb, p["b_hat"] * p[f"kb{n + 1}"]])


def control_law(x, v, alpha_d, yd, yd_dot, fhat, p, *, init: bool = False) -> Law:
    """Eqs. (B3)-(B5) with the BLF gain `g_i = kb_i^2 / (kb_i^2 - z_i^2)`, eq. (B2)."""
    kb = error_bounds(p, x.shape[0])
    return error_backstepping(
        x, v, alpha_d, yd, yd_dot, fhat, p, lambda z, i: barrier_gain(z, kb[i]), init=init
    )


def plant_input(u, p):
    return u


def end_of_step_input(u, p):
    return u


def error_margins(t, state, p) -> jnp.ndarray:
    """`kb_i - |z_i|` for i = 1..n+1 at `(t, state)`; the last in units of u."""
    n = state.x.shape[0]
    yd, _ = reference(t, p)
    tracked = jnp.concatenate([jnp.asarray(yd, state.x.dtype)[None], state.alpha_d])
    z = jnp.concatenate([state.x, (p["b_hat"] * state.u)[None]]) - tracked
    scale = jnp.concatenate([jnp.ones(n, state.x.dtype), (1.0 / p["b_hat"])[None]])
    return (error_bounds(p, n) - jnp.abs(z)) * scale
