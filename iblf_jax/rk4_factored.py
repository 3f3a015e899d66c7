"""The sweep's RK4 step, with the weight vectors carried in factored form (docs/design.md §3.5).

Every stage of the adaptive law moves `theta_i` along `Phi_i` and `theta_i` only
(`theta' = c Phi - s theta`, `adaptation.WeightRate`), so each RK4 stage state is
`theta_s = A_s theta + sum_l B_sl Phi_l` with scalar coefficients, and `Phi_l` is an
outer product of small per-input factors. What the controller needs of a stage state,
`fhat = theta_s . Phi_s` and `|theta_s|^2`, then follows from one contraction
`theta . Phi_s` per stage and the Gram products `Phi_l . Phi_m` (products of per-input
dot products), and the weights are written once per step. The plain step
(`integrate.rk4_step`) materialises every stage vector: the same arithmetic up to
rounding, about eight times the memory traffic. `tests/test_fast.py` holds the two
paths together.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from iblf_jax import metrics as mt
from iblf_jax.adaptation import rescale_factor
from iblf_jax.closed_loop import State, closed_loop, network_factors
from iblf_jax.located import dispatch
from iblf_jax.params import Params, Spec
from iblf_jax.rbf import outer
from iblf_jax.rk4 import RK4, Step, axpy, filter_stages, filter_state, first_bad, start_tol


def contract(theta: jnp.ndarray, factor_list: tuple[jnp.ndarray, ...]) -> jnp.ndarray:
    """`theta . outer(factors)` without forming the outer product (eq. 7)."""
    acc = theta.reshape(tuple(f.shape[0] for f in factor_list))
    for f in reversed(factor_list):  # contract the last input first
        acc = jnp.tensordot(acc, f, axes=1)
    return acc


def gram(fa: tuple[jnp.ndarray, ...], fb: tuple[jnp.ndarray, ...]) -> jnp.ndarray:
    """`outer(fa) . outer(fb)` as the product of the per-input dot products."""
    return math.prod(jnp.dot(a, b) for a, b in zip(fa, fb, strict=True))


def expand(theta, coeff_theta, coeffs, stage_factors) -> jnp.ndarray:
    """`A theta + sum_l B_l outer(factors_l)`: the one full write of a step."""
    first = jnp.stack([b * fl[0] for b, fl in zip(coeffs, stage_factors, strict=True)])
    if len(stage_factors[0]) == 1:
        return coeff_theta * theta + jnp.sum(first, axis=0)
    rest = jnp.stack([outer(fl[1:]) for fl in stage_factors])
    return coeff_theta * theta + jnp.tensordot(first, rest, axes=(0, 0)).reshape(-1)


class _Net:
    """Bookkeeping of one network through the stages of one step (trace-time only)."""

    def __init__(self, theta, c_theta):
        self.theta, self.c_theta = theta, c_theta
        self.norm_sq0 = jnp.sum(theta * theta)
        self.factors = []  # per stage: the per-input factors at the stage state
        self.theta_phi = []  # per stage: theta . Phi_s (theta of the step's start)
        self.A = []  # per stage: the coefficient on theta of theta_s
        self.B = []  # per stage: the coefficients on Phi_l, l < s, of theta_s
        self.rates = []  # per stage: WeightRate

    def combine(self, row, dt):
        """Coefficients of `theta + dt sum_j row_j k_j`, `k_j = c_j Phi_j - s_j theta_j`."""
        m = len(self.rates)
        A = 1.0
        B = [0.0] * m
        for j, a in enumerate(row):
            if a == 0.0:
                continue
            w = self.rates[j]
            A = A - (dt * a) * w.s * self.A[j]
            for l_ in range(j):
                B[l_] = B[l_] - (dt * a) * w.s * self.B[j][l_]
            B[j] = B[j] + (dt * a) * w.c
        return A, B

    def gram(self, s, t):
        return gram(self.factors[s], self.factors[t])

    def stage(self, A, B, factor_list):
        """Record a stage state; returns its `(fhat, |theta_s|^2)`."""
        s = len(self.factors)
        self.factors.append(factor_list)
        self.theta_phi.append(contract(self.theta, factor_list))
        self.A.append(A)
        self.B.append(B)
        fhat = A * self.theta_phi[s] + sum(b * self.gram(l_, s) for l_, b in enumerate(B))
        return fhat, self.norm_sq(A, B)

    def norm_sq(self, A, B):
        """`|A theta + sum_l B_l Phi_l|^2` from the known products."""
        total = A * A * self.norm_sq0
        for l_, b in enumerate(B):
            total = total + 2.0 * A * b * self.theta_phi[l_] + b * b * self.gram(l_, l_)
            for m_ in range(l_):
                total = total + 2.0 * b * B[m_] * self.gram(l_, m_)
        return total


def rk4_step_factored(t, y: State, p: Params, spec: Spec, tableau=None):
    """`integrate.rk4_step` with the weights in factored form; same returns and checks
    (and the same exponential filter stages for `spec.integrator = "etd4"`, the same
    located projection for `spec.projection = "located"`)."""
    return dispatch(factored_substep, t, y, p, spec, tableau=tableau)


def factored_substep(
    t, y: State, p: Params, spec: Spec, h=None, sliding=None, release=None, tableau=None
):
    """`integrate.reference_substep` with the weights in factored form."""
    tableau = tableau or RK4
    plant, law = spec.plant, spec.law
    dt = spec.dt if h is None else h
    frozen = spec.projection != "pointwise"
    nets = [_Net(th, p[f"c_theta{i}"]) for th, i in zip(y.theta, plant.learned, strict=True)]

    def evaluate(t_s, x, u, a_d, coeffs, sliding, tol, release=None):
        factor_sets = network_factors(x, plant)
        fhat, norm_sq = [], []
        for net, (A, B), fl in zip(nets, coeffs, factor_sets, strict=True):
            f, n2 = net.stage(A, B, fl)
            fhat.append(f)
            norm_sq.append(n2)
        rates, out = closed_loop(
            t_s, x, u, a_d, fhat, norm_sq, p, plant, sliding, tol, law, release
        )
        for net, w in zip(nets, rates.weights, strict=True):
            net.rates.append(w)
        return rates, out, norm_sq

    filters = filter_stages(spec, p, dt)
    start = [(1.0, [])] * len(nets)
    r1, out, _ = evaluate(t, y.x, y.u, y.alpha_d, start, sliding, start_tol(spec), release)
    mode = out.sliding if frozen else None
    rates, alphas = [r1], [out.alpha]
    flags = mt.no_violations(plant, law)  # the start state passed as the last step's result
    for s, (row, c) in enumerate(zip(tableau.a, tableau.c[1:], strict=True)):
        x = axpy(y.x, dt, row, [r.x for r in rates])
        u = axpy(y.u, dt, row, [r.u for r in rates])
        a_d = axpy(y.alpha_d, dt, row, [r.alpha_d for r in rates])
        a_d = filter_state(y.alpha_d, a_d, filters, s, alphas)
        coeffs = [net.combine(row, dt) for net in nets]
        r, out_s, norm_sq = evaluate(t + c * dt, x, u, a_d, coeffs, mode, 0.0)
        stage = State(x, u, a_d, y.theta)
        finite = [jnp.isfinite(n) for n in norm_sq]
        flags = first_bad(flags, mt.violations(stage, p, plant, finite, t=t + c * dt, law=law))
        rates.append(r)
        alphas.append(out_s.alpha)
    x = axpy(y.x, dt, tableau.b, [r.x for r in rates])
    u = axpy(y.u, dt, tableau.b, [r.u for r in rates])
    a_d = axpy(y.alpha_d, dt, tableau.b, [r.alpha_d for r in rates])
    a_d = filter_state(y.alpha_d, a_d, filters, len(tableau.a), alphas)
    theta, finite, norm_sq_end = [], [], []
    for net in nets:
        A, B = net.combine(tableau.b, dt)
        norm_sq = net.norm_sq(A, B)
        norm_sq_end.append(norm_sq)
        if frozen:  # rescale onto the ball, folded into the coefficients
            scale = rescale_factor(norm_sq, net.c_theta)
            A, B, norm_sq = A * scale, [b * scale for b in B], norm_sq * scale * scale
        theta.append(expand(net.theta, A, B, net.factors))
        finite.append(jnp.isfinite(norm_sq))
    y_next = State(x, law.end_of_step_input(u, p), a_d, tuple(theta))
    crossed, nonfinite = first_bad(
        flags, mt.violations(y_next, p, plant, finite, t=t + dt, law=law)
    )
    # theta . theta' at the start: c fhat - s |theta|^2 (adaptation.WeightRate)
    inner = tuple(
        w.c * out.fhat[i - 1] - w.s * n0
        for w, i, n0 in zip(r1.weights, plant.learned, out.theta_norm_sq, strict=True)
    )
    return Step(y_next, out, crossed, nonfinite, tuple(norm_sq_end), inner, out_s.push)
