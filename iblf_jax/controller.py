"""The IBLF controller: virtual controls, command filters, input law, adaptive laws.

Single-sample functions of scalars and small vectors; batching is one `vmap` at the top.
Notation as in docs/design.md §1.3: `beta_i = kc_i^2 / (kc_i^2 - x_i^2)`, `v = b_hat u`.

This module is also the `"iblf"` entry of `iblf_jax.controllers`: every controller
variant exposes the same interface (`control_law`, `plant_input`, `error_margins`,
`CHECKED`, `ERROR_BOUNDED`, `extra_param_names`, `extra_defaults`; see
`iblf_jax/controllers/__init__.py`), and the closed loop picks one from `Spec.controller`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from iblf_jax.barrier import barrier_gain, rho

# Frozen projection: a network counts as on its sphere from this fraction of c_theta.
SPHERE_TOL = 1e-9


def sphere_tol(dtype) -> float:
    """The `1e-9` of docs/design.md §1.9, widened to `64 eps` where larger (float32: 7.6e-6).

    In float32 `1 - 1e-9 == 1`: a weight vector rescaled onto its ball lands a few ulp
    inside, the next step counts as interior and leaves the ball again, and the mode
    chatters (z1 then departs from float64 by ~3e-4 instead of ~1e-6).
    """
    return max(SPHERE_TOL, 64 * float(jnp.finfo(dtype).eps))


class Steps(NamedTuple):
    """Backstepping quantities of steps 1..n (arrays of shape (n,))."""

    z: jnp.ndarray  # z_i = x_i - alpha_{i-1,d}
    alpha: jnp.ndarray  # virtual controls alpha_i, eqs. (15), (26)
    alpha_d: jnp.ndarray  # filter states alpha_{i,d}
    alpha_d_dot: jnp.ndarray  # filter rates, eqs. (16), (27)


class Law(NamedTuple):
    """What a controller variant computes at one state (the shared interface).

    `gain[i]` is `g_i` with `dV_i/dz_i = g_i z_i` for step i's Lyapunov function: the
    adaptive law (38) is `theta_i' = Proj(p_i Phi_i g_i z_i)` (IBLF: `g_i = beta_i`).
    """

    steps: Steps
    gain: jnp.ndarray  # (n,)
    z_last: jnp.ndarray  # z_{n+1} = v - alpha_{n,d}, units of v
    v_dot: jnp.ndarray


# The bounded quantities whose crossing ends a run (metrics.violations): the IBLF's law is
# defined while |x_i| < kc_i, |v| < vc and |alpha_{i,d}| < kc_{i+1} (docs/design.md §3.2).
CHECKED = ("x", "u", "alpha_d")
ERROR_BOUNDED = False  # no bounds on the errors z_i of their own


def extra_param_names(n: int) -> tuple[str, ...]:
    """Flat parameters beyond docs/design.md §5.1 that this controller needs: none."""
    return ()


def extra_defaults(values: dict[str, float], n: int) -> dict[str, float]:
    return {}


def reference(t, p):
    """`yd = yd_amp sin(yd_freq t)` and its analytic derivative."""
    w = p["yd_freq"]
    return p["yd_amp"] * jnp.sin(w * t), p["yd_amp"] * w * jnp.cos(w * t)


def disturbance(t, p):
    """`d(t) = d_amp sin(d_freq t + d_phase)` on the last equation (matched channel)."""
    return p["d_amp"] * jnp.sin(p["d_freq"] * t + p["d_phase"])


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
        d_dot_i = (a_i - d_i) / p[f"tau{i + 1}"]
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


class WeightRate(NamedTuple):
    """`theta_i' = c Phi_i - s theta_i`: the adaptive law (38) with the projection (39).

    The unprojected rate is `c Phi_i` with `c = p_i beta_i z_i`; on the sphere, (39)
    removes its outward normal part, `theta_i (theta_i . c Phi_i) / |theta_i|^2`, so
    `s = c fhat_i / |theta_i|^2` there and 0 inside. Both rollouts integrate this form:
    the reference one with explicit vectors, the fast one with its coefficients.
    """

    c: jnp.ndarray
    s: jnp.ndarray
    sliding: jnp.ndarray  # the mode used


def weight_rate(fhat_i, norm_sq, beta_i, z_i, p_i, c_theta, tol: float, sliding=None):
    """The coefficients of eqs. (38), (39) from `fhat_i = theta_i . Phi_i` and `|theta_i|^2`.

    `sliding=None` decides the mode here: on the sphere when `|theta| >= c (1 - tol)` and
    the rate points outward, `theta . c Phi = c fhat > 0` (pointwise (39) with `tol = 0`,
    the start of a frozen step with `tol = sphere_tol`); otherwise the mode given is held.
    """
    c = p_i * beta_i * z_i
    inner = c * fhat_i
    if sliding is None:
        sliding = (norm_sq >= (c_theta * (1.0 - tol)) ** 2) & (inner > 0)
    safe = jnp.where(norm_sq > 0, norm_sq, 1.0)
    return WeightRate(c, jnp.where(sliding, inner / safe, 0.0), sliding)


def rescale_factor(norm_sq, c_theta):
    """After a step, `theta <- theta * factor` puts it back on the ball (docs/design.md §1.9)."""
    norm = jnp.sqrt(norm_sq)
    return jnp.where(norm > c_theta, c_theta / jnp.where(norm > 0, norm, 1.0), 1.0)


def rescale_to_ball(theta, c_theta):
    """After a step, put `theta` back on the ball `|theta| <= c_theta` (docs/design.md §1.9)."""
    return theta * rescale_factor(jnp.sum(theta * theta, axis=-1), c_theta)
