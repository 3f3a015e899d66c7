"""The IBLF controller (the paper's design): virtual controls, command filters, input law.

Single-sample functions of scalars and small vectors; batching is one `vmap` at the top.
Notation as in docs/design.md §1.3: `beta_i = kc_i^2 / (kc_i^2 - x_i^2)`, `v = b_hat u`.
The `"iblf"` entry of `iblf_jax.controllers` (the `controllers.base.Controller`
interface); its gain `g_i = beta_i` feeds the shared adaptive law (38), (39) in
`iblf_jax.adaptation`.
"""

from __future__ import annotations

import jax.numpy as jnp

from iblf_jax.barrier import barrier_gain, rho
from iblf_jax.controllers import catalog
from iblf_jax.controllers.base import Law, Steps

# The bounded quantities whose crossing ends a run (metrics.violations): the IBLF's law is
# defined while |x_i| < kc_i, |v| < vc and |alpha_{i,d}| < kc_{i+1} (docs/design.md §3.2).
CHECKED = ("x", "u", "alpha_d")
ERROR_BOUNDED = catalog.ERROR_BOUNDED["iblf"]  # False: no bounds on the errors z_i
extra_param_names = catalog.no_param_names  # none beyond docs/design.md §5.1
extra_defaults = catalog.no_defaults


def virtual_controls(x, alpha_d, yd, yd_dot, fhat, beta, p, *, init: bool = False) -> Steps:
    """Steps 1..n, eqs. (15), (26) as in docs/design.md §1.4, and the command filters (16), (27).

    Eq. (54) prints `alpha_{1d} rho_2`; the derivative `alpha_{1d}'` is meant (docs/design.md §2.3).
    With `init=True` each filter starts at its target, `alpha_{i,d}(0) = alpha_i(0)`, so
    `alpha_{i,d}'(0) = 0` (Lemma 3 needs `alpha_tilde_i(0) = 0`); `alpha_d` is ignored.
    """
    n = x.shape[0]
    prev_d, prev_d_dot = yd, yd_dot  # alpha_{0,d} = yd
    z, alpha, a_d, a_d_dot = [], [], [], []
    for i in range(n):
        kc = p[f"kc{i + 1}"]
        z_i = x[i] - prev_d
        a_i = (
            -fhat[i]
            - p[f"k{i + 1}"] * z_i
            - 0.5 * beta[i] * z_i
            + prev_d_dot * rho(z_i, prev_d, kc) / beta[i]
        )
        if i >= 1:
            a_i = a_i - beta[i - 1] * z[i - 1] / beta[i]
        d_i = a_i if init else alpha_d[i]
        d_dot_i = (a_i - d_i) / p[f"tau{i + 1}"]  # the command filter, eqs. (16), (27)
        z.append(z_i)
        alpha.append(a_i)
        a_d.append(d_i)
        a_d_dot.append(d_dot_i)
        prev_d, prev_d_dot = d_i, d_dot_i
    return Steps(jnp.stack(z), jnp.stack(alpha), jnp.stack(a_d), jnp.stack(a_d_dot))


def input_law(v, steps: Steps, beta, p):
    """Step n+1, the input as extended state (eqs. 32-35 with `v = b_hat u`, docs/design.md §1.5).

    Returns `(z_{n+1}, v')`. `beta` holds `beta_1..beta_{n+1}`.
    """
    n = steps.z.shape[0]
    vc = p["b_hat"] * p["uc"]
    a_nd, a_nd_dot = steps.alpha_d[n - 1], steps.alpha_d_dot[n - 1]
    z_last = v - a_nd
    v_dot = (
        -p[f"k{n + 1}"] * z_last
        + a_nd_dot * rho(z_last, a_nd, vc) / beta[n]
        - beta[n - 1] * steps.z[n - 1] / beta[n]
    )
    return z_last, v_dot


def control_law(x, v, alpha_d, yd, yd_dot, fhat, p, *, init: bool = False) -> Law:
    """Steps 1..n+1 of the IBLF design at one state (docs/design.md §1); see `virtual_controls`."""
    beta = barrier_gains(x, v, p)
    steps = virtual_controls(x, alpha_d, yd, yd_dot, fhat, beta, p, init=init)
    z_last, v_dot = input_law(v, steps, beta, p)
    return Law(steps, beta[:-1], z_last, v_dot)


def plant_input(u, p):
    """The input the plant receives: the state `u` itself (the barrier keeps it inside)."""
    return u


def end_of_step_input(u, p):
    """The input state after a step: unchanged (only the quadratic design clips it)."""
    return u


def error_margins(t, state, p) -> jnp.ndarray:
    """Margins of bounds on the errors `z_i`: the IBLF has none (an empty array)."""
    return jnp.zeros((0,), state.x.dtype)


def barrier_gains(x, v, p):
    """`beta_1..beta_n` on the states and `beta_{n+1}` on `v` with bound `vc`."""
    n = x.shape[0]
    kc = jnp.stack([p[f"kc{i}"] for i in range(1, n + 1)])
    return jnp.concatenate([barrier_gain(x, kc), barrier_gain(v, p["b_hat"] * p["uc"])[None]])
