"""Plant plus controller as one vector field `f(t, state, params) -> dstate` (SPEC 1)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from iblf_jax import controller as ctl
from iblf_jax.params import Params
from iblf_jax.plants.base import Plant
from iblf_jax.rbf import features


class State(NamedTuple):
    """The integrated state `(x_1..x_n, u, alpha_{1,d}..alpha_{n,d}, theta_i...)`.

    `theta` holds one weight vector per learned step (`Plant.learned`).
    """

    x: jnp.ndarray
    u: jnp.ndarray
    alpha_d: jnp.ndarray
    theta: tuple[jnp.ndarray, ...]


class Outputs(NamedTuple):
    """What the controller computed at one state: for metrics, recording and stage 2-4."""

    yd: jnp.ndarray
    z: jnp.ndarray  # z_1..z_{n+1}; z_{n+1} = v - alpha_{n,d} is in units of v
    alpha: jnp.ndarray
    f: jnp.ndarray  # the true f_i
    fhat: jnp.ndarray  # the estimates (the true f_i where it is known)
    u_dot: jnp.ndarray
    sliding: tuple[jnp.ndarray, ...]  # the projection mode used, per network


def _estimates(x, theta, plant: Plant, f_true):
    """`Phi_i` per learned step and `fhat_i = theta_i . Phi_i`, eq. (7)."""
    phis, fhat, k = [], [], 0
    for i, net in enumerate(plant.networks):
        if net is None:
            fhat.append(f_true[i])
            continue
        phi = features(net, x[: i + 1])
        phis.append(phi)
        fhat.append(jnp.dot(theta[k], phi))
        k += 1
    return tuple(phis), jnp.stack(fhat)


def vector_field(t, state: State, p: Params, plant: Plant, sliding=None, tol=0.0):
    """The closed-loop right-hand side and the controller's outputs at `(t, state)`.

    `sliding` is the projection mode per network: `None` decides it here from this state
    (pointwise (39) with `tol = 0`, or the start of a frozen step with
    `tol = controller.sphere_tol(dtype)`);
    a tuple of booleans holds a mode decided earlier (SPEC 1, frozen projection).
    """
    x, u = state.x, state.u
    v = p["b_hat"] * u
    yd, yd_dot = ctl.reference(t, p)
    f_true = plant.drift(x, p)
    beta = ctl.barrier_gains(x, v, p)
    phis, fhat = _estimates(x, state.theta, plant, f_true)
    steps = ctl.virtual_controls(x, state.alpha_d, yd, yd_dot, fhat, beta, p)
    z_last, v_dot = ctl.input_law(v, steps, beta, p)

    theta_dot, modes = [], []
    for k, i in enumerate(plant.learned):
        rate = ctl.raw_rate(phis[k], beta[i - 1], steps.z[i - 1], p[f"p{i}"])
        mode = (
            ctl.on_sphere(state.theta[k], rate, p[f"c_theta{i}"], tol)
            if sliding is None
            else sliding[k]
        )
        theta_dot.append(ctl.project(state.theta[k], rate, mode))  # eqs. (38), (39)
        modes.append(mode)

    b = plant.input_gain(p)
    x_next = jnp.concatenate([x[1:], (b * u + ctl.disturbance(t, p))[None]])
    dstate = State(
        x=f_true + x_next,  # eqs. (1), (2) with x_n' = f_n + b u + d(t)
        u=v_dot / p["b_hat"],  # u' = v' / b_hat (SPEC 1, input gain)
        alpha_d=steps.alpha_d_dot,
        theta=tuple(theta_dot),
    )
    z = jnp.concatenate([steps.z, z_last[None]])
    out = Outputs(yd, z, steps.alpha, f_true, fhat, dstate.u, tuple(modes))
    return dstate, out


def initial_state(p: Params, plant: Plant) -> State:
    """`x(0)`, `u(0)` from the parameters, `theta_i(0) = 0`, filters at their targets."""
    n = plant.order
    dtype = p["uc"].dtype
    x = jnp.stack([p[f"x{i}_0"] for i in range(1, n + 1)]).astype(dtype)
    u = jnp.asarray(p["u_0"], dtype)
    theta = tuple(jnp.zeros(net.size, dtype) for net in plant.networks if net is not None)
    yd, yd_dot = ctl.reference(jnp.zeros((), dtype), p)
    f_true = plant.drift(x, p)
    beta = ctl.barrier_gains(x, p["b_hat"] * u, p)
    _, fhat = _estimates(x, theta, plant, f_true)
    steps = ctl.virtual_controls(x, None, yd, yd_dot, fhat, beta, p, init=True)
    return State(x, u, steps.alpha_d, theta)
