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
from iblf_jax.controllers.base import Law
from iblf_jax.controllers.errors import error_backstepping
from iblf_jax.signals import reference

CHECKED = ("x", "u")  # plus the error bounds below; alpha_{i,d} is unbounded here
ERROR_BOUNDED = True


def extra_param_names(n: int) -> tuple[str, ...]:
    """`kb1..kb{n+1}`: bounds on `z_1..z_n` and, in units of u, on `z_{n+1} / b_hat`."""
    return tuple(f"kb{i}" for i in range(1, n + 2))


def extra_defaults(values: dict[str, float], n: int) -> dict[str, float]:
    """The transformed-constraint rule (B6) of `docs/baselines.md` from the nominal values.

    `kb_1 = kc_1 - |yd_amp|` (then `|z_1| < kb_1` gives `|x_1| < kc_1` for every `t`);
    `kb_i = kc_i / 2` for `2 <= i <= n` and `kb_{n+1} = uc / 2`: half of each bound for the
    error, half for the filtered virtual control it tracks (`|x_i| < kc_i` holds while
    `|alpha_{i-1,d}| < kc_i - kb_i`).
    """
    out = {"kb1": values["kc1"] - abs(values["yd_amp"])}
    for i in range(2, n + 1):
        out[f"kb{i}"] = 0.5 * values[f"kc{i}"]
    out[f"kb{n + 1}"] = 0.5 * values["uc"]
    return {k: round(v, 12) for k, v in out.items()}  # 0.3, not 0.30000000000000004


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
