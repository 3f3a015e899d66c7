"""Plant plus controller as one vector field `f(t, state, params) -> dstate` (docs/design.md §1)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from iblf_jax.adaptation import WeightRate, weight_rate
from iblf_jax.controllers.base import Controller
from iblf_jax.params import Params
from iblf_jax.plants.base import Plant
from iblf_jax.rbf import factors, outer
from iblf_jax.signals import disturbance, reference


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
    theta_norm_sq: tuple[jnp.ndarray, ...]  # |theta_i|^2, per network
    push: tuple[jnp.ndarray, ...]  # theta_i . (unprojected rate), per network: > 0 outward


class Controls(NamedTuple):
    """The closed loop's rates at one state, with the weight rates as coefficients."""

    x: jnp.ndarray
    u: jnp.ndarray
    alpha_d: jnp.ndarray
    weights: tuple[WeightRate, ...]  # theta_i' = c Phi_i - s theta_i


def network_factors(x, plant: Plant) -> tuple[tuple[jnp.ndarray, ...], ...]:
    """The per-input raised-cosine factors of every learned network at `x` (eq. 6)."""
    return tuple(factors(net, x[: net.n_inputs]) for net in plant.networks if net is not None)


def closed_loop(
    t,
    x,
    u,
    alpha_d,
    fhat_learned,
    norm_sq,
    p: Params,
    plant: Plant,
    sliding,
    tol,
    law: Controller,
    release=None,
):
    """Plant and controller at one state, given each network's `fhat_i` and `|theta_i|^2`.

    Everything but the weight vectors themselves: both the reference vector field and
    the fast rollout call this. `law` is the controller variant (`Spec.law`, one of
    `iblf_jax.controllers`), chosen once from the static spec.
    """
    v = p["b_hat"] * u
    yd, yd_dot = reference(t, p)
    f_true = plant.drift(x, p)
    learned = dict(zip(plant.learned, fhat_learned, strict=True))
    fhat = jnp.stack([learned.get(i, f_true[i - 1]) for i in range(1, plant.order + 1)])
    cl = law.control_law(x, v, alpha_d, yd, yd_dot, fhat, p)
    steps = cl.steps
    weights = tuple(
        weight_rate(
            fhat[i - 1],
            norm_sq[k],
            cl.gain[i - 1],
            steps.z[i - 1],
            p[f"p{i}"],
            p[f"c_theta{i}"],
            tol,
            None if sliding is None else sliding[k],
            None if release is None else release[k],
        )
        for k, i in enumerate(plant.learned)
    )
    b = plant.input_gain(p)
    u_plant = law.plant_input(u, p)
    x_next = jnp.concatenate([x[1:], (b * u_plant + disturbance(t, p))[None]])
    rates = Controls(
        x=f_true + x_next,  # eqs. (1), (2) with x_n' = f_n + b u + d(t)
        u=cl.v_dot / p["b_hat"],  # u' = v' / b_hat (docs/design.md §1.2)
        alpha_d=steps.alpha_d_dot,
        weights=weights,
    )
    z = jnp.concatenate([steps.z, cl.z_last[None]])
    modes = tuple(w.sliding for w in weights)
    push = tuple(w.push for w in weights)
    out = Outputs(yd, z, steps.alpha, f_true, fhat, rates.u, modes, tuple(norm_sq), push)
    return rates, out


def vector_field(
    t,
    state: State,
    p: Params,
    plant: Plant,
    sliding=None,
    tol=0.0,
    *,
    law: Controller,
    release=None,
):
    """The closed-loop right-hand side and the controller's outputs at `(t, state)`.

    `sliding` is the projection mode per network: `None` decides it here from this state
    (pointwise (39) with `tol = 0`, or the start of a frozen step with
    `tol = adaptation.sphere_tol(dtype)`); a tuple of booleans holds a mode decided
    earlier (docs/design.md §1.9, frozen projection).
    """
    phis = [outer(f) for f in network_factors(state.x, plant)]
    fhat = [jnp.dot(th, phi) for th, phi in zip(state.theta, phis, strict=True)]  # eq. (7)
    norm_sq = [jnp.dot(th, th) for th in state.theta]
    rates, out = closed_loop(
        t, state.x, state.u, state.alpha_d, fhat, norm_sq, p, plant, sliding, tol, law, release
    )
    theta_dot = tuple(
        w.c * phi - w.s * th  # eqs. (38), (39)
        for w, phi, th in zip(rates.weights, phis, state.theta, strict=True)
    )
    return State(rates.x, rates.u, rates.alpha_d, theta_dot), out


def initial_state(p: Params, plant: Plant, law: Controller) -> State:
    """`x(0)`, `u(0)` from the parameters, `theta_i(0) = 0`, filters at their targets."""
    n = plant.order
    dtype = p["uc"].dtype
    x = jnp.stack([p[f"x{i}_0"] for i in range(1, n + 1)]).astype(dtype)
    u = jnp.asarray(p["u_0"], dtype)
    theta = tuple(jnp.zeros(net.size, dtype) for net in plant.networks if net is not None)
    yd, yd_dot = reference(jnp.zeros((), dtype), p)
    f_true = plant.drift(x, p)
    fhat = f_true * jnp.asarray([net is None for net in plant.networks], dtype)  # theta = 0
    cl = law.control_law(x, p["b_hat"] * u, None, yd, yd_dot, fhat, p, init=True)
    return State(x, u, cl.steps.alpha_d, theta)
