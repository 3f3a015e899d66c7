"""Backstepping on Lyapunov functions of the errors alone, `V_i = W_i(z_i)`.

The BLF and quadratic baselines share this: step i's Lyapunov function depends on `z_i`
only (not on `alpha_{i-1,d}`, unlike the IBLF), so its derivative is
`g_i z_i (f_i + x_{i+1} - alpha_{i-1,d}')` with `g_i z_i = dW_i/dz_i`, and the law
cancels `alpha_{i-1,d}'` directly where the IBLF needs `rho_i / beta_i`
(`docs/baselines.md`, eqs. (B3)-(B5)).
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp

from iblf_jax.controllers.base import Law, Steps

# g(z_i, i) -> the gain g_i of step i (0-based i; i = n is the input step)
Gain = Callable[[jnp.ndarray, int], jnp.ndarray]


def error_backstepping(x, v, alpha_d, yd, yd_dot, fhat, p, gain: Gain, *, init=False) -> Law:
    """Steps 1..n+1 with `dV_i/dz_i = g_i z_i`, eqs. (B3)-(B5) of `docs/baselines.md`.

    With `init=True` each filter starts at its target (Lemma 3, docs/design.md §1.10); `alpha_d` is
    then ignored.
    """
    n = x.shape[0]
    prev_d, prev_d_dot = yd, yd_dot  # alpha_{0,d} = yd
    z, g, alpha, a_d, a_d_dot = [], [], [], [], []
    for i in range(n):
        z_i = x[i] - prev_d
        g_i = gain(z_i, i)
        a_i = -fhat[i] - p[f"k{i + 1}"] * z_i - 0.5 * g_i * z_i + prev_d_dot  # (B3)
        if i >= 1:
            a_i = a_i - g[i - 1] * z[i - 1] / g_i
        d_i = a_i if init else alpha_d[i]
        d_dot_i = (a_i - d_i) / p[f"tau{i + 1}"]  # the command filter, eqs. (16), (27)
        z.append(z_i)
        g.append(g_i)
        alpha.append(a_i)
        a_d.append(d_i)
        a_d_dot.append(d_dot_i)
        prev_d, prev_d_dot = d_i, d_dot_i
    z_last = v - prev_d
    g_last = gain(z_last, n)
    v_dot = -p[f"k{n + 1}"] * z_last + prev_d_dot - g[n - 1] * z[n - 1] / g_last  # (B4)
    steps = Steps(jnp.stack(z), jnp.stack(alpha), jnp.stack(a_d), jnp.stack(a_d_dot))
    return Law(steps, jnp.stack(g), z_last, v_dot)
