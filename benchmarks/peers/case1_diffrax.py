"""Peer: the Case 1 closed loop through ``diffrax.diffeqsolve``, vmapped over samples.

A pure-``jnp`` single-sample vector field (written from ``docs/design.md``, independent of
``iblf_jax`` and of the NumPy peer), classic RK4 built on ``diffrax.AbstractERK``,
``ConstantStepSize``, and only the final state saved.  The projection is the literal
pointwise (39), by ``jnp.where``: diffrax's solver has no hook for the
per-step frozen mode (docs/design.md §1.9) and post-step rescale.

State order (69 numbers)::

    x1, x2, u, alpha1d, alpha2d, theta1[9], theta2[55]

Float32 or float64 follows the parameter arrays (enabling x64 is the caller's job).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

N_STATE = 69
PLANT_B = 1.0  # Case 1: b = 1, not a sweepable name (docs/design.md §5.1)
RHO_SERIES_BELOW = 1e-3

_NN1_CENTRES = tuple(-0.8 + 0.2 * s for s in range(9))  # docs/design.md §2.3 (paper's 2(s-1): typo)
_NN1_RADIUS = 0.4
_NN2_X1_CENTRES = (-0.8, -0.4, 0.0, 0.4, 0.8)
_NN2_X1_RADIUS = 0.6
_NN2_X2_CENTRES = tuple(-2.5 + 0.5 * s for s in range(11))
_NN2_X2_RADIUS = 0.7

_RK4_TABLEAU = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0]),
    b_error=np.zeros(4),  # no embedded method: only ever used with ConstantStepSize
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


class ClassicRK4(diffrax.AbstractERK):
    """Classic 4th-order Runge-Kutta, no error estimate (use with ``ConstantStepSize``)."""

    tableau: ClassVar[diffrax.ButcherTableau] = _RK4_TABLEAU
    interpolation_cls: ClassVar[Callable[..., diffrax.ThirdOrderHermitePolynomialInterpolation]] = (
        diffrax.ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def order(self, terms):
        del terms
        return 4


def _raised_cosine(x, centres: tuple[float, ...], radius: float):
    d = x - jnp.asarray(centres, dtype=x.dtype)
    return jnp.where(jnp.abs(d) <= radius, 0.5 * (1.0 + jnp.cos((jnp.pi / radius) * d)), 0.0)


def _rho(z, a, k):
    """(k^2/s) atanh(r)/r with s = k^2 - a (a+z), r = z k / s (eqs. 13, 24)."""
    k2 = k * k
    s = k2 - a * (a + z)
    r = z * k / s
    small = jnp.abs(r) < RHO_SERIES_BELOW
    r_safe = jnp.where(small, 0.5, r)
    r2 = r * r
    series = 1.0 + r2 * (1.0 / 3.0 + r2 * (1.0 / 5.0 + r2 * (1.0 / 7.0)))
    return (k2 / s) * jnp.where(small, series, jnp.arctanh(r_safe) / r_safe)


def _project(theta, rate, c):
    """Literal (39): tangential where |theta| >= c and theta . rate > 0, else the rate."""
    nrm2 = jnp.dot(theta, theta)
    tr = jnp.dot(theta, rate)
    sliding = (nrm2 >= c * c) & (tr > 0.0)
    coef = jnp.where(sliding, tr / jnp.where(sliding, nrm2, 1.0), 0.0)
    return rate - coef * theta


def _closed_loop(t, y, p: dict):
    """Derivative of the state, and alpha_1, alpha_2 (for the initial state)."""
    x1, x2, u, a1d, a2d = y[0], y[1], y[2], y[3], y[4]
    th1, th2 = y[5:14], y[14:69]
    yd = p["yd_amp"] * jnp.sin(p["yd_freq"] * t)
    yd_dot = p["yd_amp"] * p["yd_freq"] * jnp.cos(p["yd_freq"] * t)

    kc1, kc2 = p["kc1"], p["kc2"]
    vc = p["b_hat"] * p["uc"]
    v = p["b_hat"] * u

    # eq. (15)
    phi1 = _raised_cosine(x1, _NN1_CENTRES, _NN1_RADIUS)
    z1 = x1 - yd
    beta1 = kc1 * kc1 / (kc1 * kc1 - x1 * x1)
    alpha1 = (
        -jnp.dot(th1, phi1) - p["k1"] * z1 - 0.5 * beta1 * z1 + yd_dot * _rho(z1, yd, kc1) / beta1
    )
    a1d_dot = (alpha1 - a1d) / p["tau1"]  # eq. (16)

    # eq. (26); x1-index major: phi2[a*11 + b] = xi1[a] xi2[b]
    phi2 = jnp.outer(
        _raised_cosine(x1, _NN2_X1_CENTRES, _NN2_X1_RADIUS),
        _raised_cosine(x2, _NN2_X2_CENTRES, _NN2_X2_RADIUS),
    ).reshape(-1)
    z2 = x2 - a1d
    beta2 = kc2 * kc2 / (kc2 * kc2 - x2 * x2)
    alpha2 = (
        -jnp.dot(th2, phi2)
        - p["k2"] * z2
        - 0.5 * beta2 * z2
        + a1d_dot * _rho(z2, a1d, kc2) / beta2
        - beta1 * z1 / beta2
    )
    a2d_dot = (alpha2 - a2d) / p["tau2"]  # eq. (27)

    # eqs. (32)-(35) on v = b_hat u
    z3 = v - a2d
    beta3 = vc * vc / (vc * vc - v * v)
    v_dot = -p["k3"] * z3 + a2d_dot * _rho(z3, a2d, vc) / beta3 - beta2 * z2 / beta3

    # eqs. (38)-(39)
    th1_dot = _project(th1, p["p1"] * beta1 * z1 * phi1, p["c_theta1"])
    th2_dot = _project(th2, p["p2"] * beta2 * z2 * phi2, p["c_theta2"])

    d = p["d_amp"] * jnp.sin(p["d_freq"] * t + p["d_phase"])
    x1_dot = p["a1"] * x1 * x1 + x2
    x2_dot = p["a2"] * x1 * x2 + p["a3"] * x1 + PLANT_B * u + d
    head = jnp.stack([x1_dot, x2_dot, v_dot / p["b_hat"], a1d_dot, a2d_dot])
    return jnp.concatenate([head, th1_dot, th2_dot]), alpha1, alpha2


def vector_field(t, y, p: dict):
    """Single-sample closed loop ``f(t, y, params)``, ``y`` of shape ``(69,)``."""
    return _closed_loop(t, y, p)[0]


def initial_state(p: dict):
    """theta = 0, alpha_1d(0) = alpha_1(0), then alpha_2d(0) = alpha_2(0) (docs/design.md §1.10)."""
    dtype = jnp.result_type(p["x1_0"])
    t0 = jnp.zeros((), dtype)
    y = jnp.zeros(N_STATE, dtype).at[0].set(p["x1_0"]).at[1].set(p["x2_0"]).at[2].set(p["u_0"])
    y = y.at[3].set(_closed_loop(t0, y, p)[1])  # alpha_1 does not involve alpha_1d
    return y.at[4].set(_closed_loop(t0, y, p)[2])  # alpha_1d'(0) = 0 now


def make_diffrax_rollout(dt: float, n_steps: int):
    """A jitted ``rollout(params) -> {"y_final": (batch, 69), "ok": ..., "num_steps": ...}``.

    ``params``: dict of ``(batch,)`` arrays, every flat Case 1 name.  Each sample is one
    ``diffeqsolve`` from 0 to ``n_steps * dt`` with ``ClassicRK4``, ``ConstantStepSize``,
    ``dt0 = dt``, ``SaveAt(t1=True)``, ``max_steps = n_steps``; ``jax.vmap`` over samples.
    ``ok`` (batch,) is diffrax's ``result == RESULTS.successful`` (``throw=False``, so a
    sample past ``max_steps`` is flagged, not raised); ``num_steps`` is diffrax's count.
    """
    solver = ClassicRK4()
    term = diffrax.ODETerm(vector_field)
    controller = diffrax.ConstantStepSize()
    saveat = diffrax.SaveAt(t1=True)

    def one(p):
        dtype = jnp.result_type(p["x1_0"])
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0=jnp.zeros((), dtype),
            t1=jnp.asarray(n_steps * dt, dtype),
            dt0=jnp.asarray(dt, dtype),
            y0=initial_state(p),
            args=p,
            saveat=saveat,
            stepsize_controller=controller,
            max_steps=n_steps,
            throw=False,
        )
        return sol.ys[-1], sol.result == diffrax.RESULTS.successful, sol.stats["num_steps"]

    @jax.jit
    def rollout(params: dict) -> dict:
        y_final, ok, num_steps = jax.vmap(one)(params)
        return {"y_final": y_final, "ok": ok, "num_steps": num_steps}

    return rollout
