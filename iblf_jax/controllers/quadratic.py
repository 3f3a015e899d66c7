"""Quadratic Lyapunov functions `V_i = z_i^2 / 2`: the same command-filtered adaptive NN
backstepping with no barrier at all, the input clipped at `uc` (`docs/baselines.md`).

It shows what any barrier buys: nothing keeps `x_i` inside `kc_i` but the gains, so a run
ends only when a state crosses its constraint (or turns non-finite).
"""

from __future__ import annotations

import jax.numpy as jnp

from iblf_jax.controllers import catalog
from iblf_jax.controllers.base import Law
from iblf_jax.controllers.errors import error_backstepping

CHECKED = ("x",)  # the plant's input is clipped (never crosses); no error bounds
ERROR_BOUNDED = catalog.ERROR_BOUNDED["quadratic"]  # False
extra_param_names = catalog.no_param_names
extra_defaults = catalog.no_defaults


def control_law(x, v, alpha_d, yd, yd_dot, fhat, p, *, init: bool = False) -> Law:
    """Eqs. (B3)-(B5) with `g_i = 1`, and the extended input held at the clip (B7)."""
    law = error_backstepping(
        x, v, alpha_d, yd, yd_dot, fhat, p, lambda z, i: jnp.ones_like(z), init=init
    )
    vc = p["b_hat"] * p["uc"]
    winding = (jnp.abs(v) >= vc) & (v * law.v_dot > 0)  # anti-windup: stop at the clip
    return law._replace(v_dot=jnp.where(winding, 0.0, law.v_dot))


def plant_input(u, p):
    """`sat(u) = clip(u, -uc, uc)`, eq. (B7)."""
    return jnp.clip(u, -p["uc"], p["uc"])


def end_of_step_input(u, p):
    """After each step the command is put back on `[-uc, uc]` (B7): within a step the RK4
    stages may overshoot the clip by `O(dt |u'|)`, which would otherwise persist and
    delay the release (as the weights are put back on their balls, docs/design.md §1.9)."""
    return jnp.clip(u, -p["uc"], p["uc"])


def error_margins(t, state, p) -> jnp.ndarray:
    return jnp.zeros((0,), state.x.dtype)
