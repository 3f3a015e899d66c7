"""The projection of the adaptive law (eq. 39) in both modes, against an independent
numpy closed loop with the same fixed-step RK4, and the adaptive-law coefficients
(`adaptation.weight_rate`) on and near the sphere.

Ground truth: `NumpyLoop` below, Case 1 written from the equations alone (numpy, no
iblf_jax code): rho by Gauss-Legendre quadrature of its integral definition, networks
neuron by neuron, the projection as an explicit vector formula, and the two schemes of
integrating it:

- `frozen`: at the start of each step, per network, *sliding* when
  `|theta| >= c_theta (1 - tol)` and `theta . y > 0` (`y = p Phi beta z`, the
  unprojected rate; `tol = max(1e-9, 64 eps)`), else *interior*; the mode is held through
  the four stages (sliding: `y - theta (theta . y) / |theta|^2`, interior: `y`), and
  after the step `theta` is rescaled onto the ball when `|theta| > c_theta`;
- `pointwise`: the literal (39), `|theta| >= c_theta` and `theta . y > 0` decided at every
  stage state, no rescale.

Both are deterministic maps of the state, so the JAX rollout must follow the numpy one
to rounding (amplified by the loop), not to a discretisation error. The run is Case 1
with `c_theta1 = 0.2` (default 0.3): NN1 reaches its sphere at ~0.05 s, slides, is
released at ~1.05 s (the rate turns inward) and is caught again at ~1.5 s.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import iblf_jax as ib
from iblf_jax import adaptation
from iblf_jax import metrics as mt
from iblf_jax.batching import batched_rollout

# ---------------------------------------------------------------------------------------
# Independent numpy closed loop of Case 1 with the projection.

_GL_X, _GL_W = np.polynomial.legendre.leggauss(64)
_GL_S, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W


def rho_quad(z: float, a: float, k: float) -> float:
    """`int_0^1 k^2 / (k^2 - (s z + a)^2) ds` by 64-point Gauss-Legendre (eqs. 13, 24);
    exact to rounding here (the integrand's poles stay far from [0, 1] on these runs)."""
    w = _GL_S * z + a
    return float(np.dot(_GL_W, k * k / (k * k - w * w)))


def _grid(lists) -> np.ndarray:
    return np.array(list(itertools.product(*lists)), float)


# Case 1 networks: NN1 9 centres -0.8 + 0.2 (s - 1), radius 0.4; NN2 the 5 x 11 grid.
NN1 = (_grid([[-0.8 + 0.2 * s for s in range(9)]]), np.array([0.4]))
NN2 = (
    _grid([[-0.8, -0.4, 0.0, 0.4, 0.8], [-2.5 + 0.5 * j for j in range(11)]]),
    np.array([0.6, 0.7]),
)


def features(net, x) -> np.ndarray:
    """Raised-cosine neurons, eqs. (5)-(6), one product per neuron."""
    centres, radii = net
    u = (np.asarray(x, float)[None, :] - centres) / radii
    xi = np.where(np.abs(u) <= 1.0, 0.5 * (1.0 + np.cos(np.pi * u)), 0.0)
    return np.prod(xi, axis=1)


def project(theta, y, c, tol, hold=None):
    """Eq. (39) on one network: `(rate, sliding)`. `hold` forces the mode."""
    sq = float(theta @ theta)
    inner = float(theta @ y)
    sliding = (math.sqrt(sq) >= c * (1.0 - tol) and inner > 0.0) if hold is None else hold
    return (y - theta * (inner / sq) if sliding else y), sliding


SIZES = (len(NN1[0]), len(NN2[0]))
SLICES = (slice(5, 5 + SIZES[0]), slice(5 + SIZES[0], 5 + SIZES[0] + SIZES[1]))


def controller(t, y, P, init: bool = False):
    """Case 1 (n = 2, b = 1), docs/design.md 1.4-1.6; state `[x1, x2, u, a1d, a2d, theta1, theta2]`.
    Returns the unprojected weight rates and everything the metrics need. `init`: each
    filter at its target (the given `a1d`, `a2d` are ignored)."""
    x1, x2, u, a1d, a2d = y[:5]
    th = [y[s] for s in SLICES]
    phi = [features(NN1, [x1]), features(NN2, [x1, x2])]
    fhat = [float(th[0] @ phi[0]), float(th[1] @ phi[1])]
    f = [P["a1"] * x1**2, P["a2"] * x1 * x2 + P["a3"] * x1]
    kc1, kc2, bh = P["kc1"], P["kc2"], P["b_hat"]
    vc, v = bh * P["uc"], bh * u
    yd = P["yd_amp"] * math.sin(P["yd_freq"] * t)
    yd_dot = P["yd_amp"] * P["yd_freq"] * math.cos(P["yd_freq"] * t)
    b1, b2, b3 = (kc1**2 / (kc1**2 - x1**2), kc2**2 / (kc2**2 - x2**2), vc**2 / (vc**2 - v**2))
    z1 = x1 - yd
    alpha1 = -fhat[0] - P["k1"] * z1 - 0.5 * b1 * z1 + yd_dot * rho_quad(z1, yd, kc1) / b1
    a1d = alpha1 if init else a1d
    a1d_dot = (alpha1 - a1d) / P["tau1"]
    z2 = x2 - a1d
    alpha2 = (
        -fhat[1]
        - P["k2"] * z2
        - 0.5 * b2 * z2
        + a1d_dot * rho_quad(z2, a1d, kc2) / b2
        - b1 * z1 / b2
    )
    a2d = alpha2 if init else a2d
    a2d_dot = (alpha2 - a2d) / P["tau2"]
    z3 = v - a2d
    v_dot = -P["k3"] * z3 + a2d_dot * rho_quad(z3, a2d, vc) / b3 - b2 * z2 / b3
    d = P["d_amp"] * math.sin(P["d_freq"] * t + P["d_phase"])
    return dict(
        dx=[f[0] + x2, f[1] + u + d],
        u_dot=v_dot / bh,
        a_d=(a1d, a2d),
        a_d_dot=[a1d_dot, a2d_dot],
        y=[P["p1"] * phi[0] * b1 * z1, P["p2"] * phi[1] * b2 * z2],
        theta=th,
        z1=z1,
        alpha=(alpha1, alpha2),
        f_err=(abs(f[0] - fhat[0]), abs(f[1] - fhat[1])),
    )


def rhs(t, y, P, tol, hold=None):
    """The closed loop's rate and the projection mode used, per network."""
    c = controller(t, y, P)
    rates, modes = [], []
    for k, (theta, yk) in enumerate(zip(c["theta"], c["y"], strict=True)):
        rate, mode = project(
            theta, yk, P[f"c_theta{k + 1}"], tol, None if hold is None else hold[k]
        )
        rates.append(rate)
        modes.append(mode)
    return np.concatenate([c["dx"], [c["u_dot"]], c["a_d_dot"], *rates]), tuple(modes)


def initial_state(P) -> np.ndarray:
    """`theta = 0`, each filter at its target (`a1d(0) = alpha1(0)`, then `alpha2(0)`)."""
    y = np.concatenate([[P["x1_0"], P["x2_0"], P["u_0"], 0.0, 0.0], np.zeros(sum(SIZES))])
    c = controller(0.0, y, P, init=True)
    assert c["a_d_dot"] == [0.0, 0.0]
    return np.concatenate([[P["x1_0"], P["x2_0"], P["u_0"], *c["a_d"]], np.zeros(sum(SIZES))])


def sphere_tol_float64() -> float:
    return max(1e-9, 64 * float(np.finfo(np.float64).eps))


def rk4_rollout(P, dt: float, n_steps: int, projection: str):
    """Classic RK4 at fixed `dt`; returns the state at every step end `(n+1, dim)` and
    the mode per network decided at every step's start state (its first stage)."""
    frozen = projection == "frozen"
    tol = sphere_tol_float64() if frozen else 0.0
    y = initial_state(P)
    ys, modes = [y], []
    for j in range(n_steps):
        t = j * dt
        k1, mode = rhs(t, y, P, tol)
        hold = mode if frozen else None
        k2, _ = rhs(t + 0.5 * dt, y + 0.5 * dt * k1, P, 0.0, hold)
        k3, _ = rhs(t + 0.5 * dt, y + 0.5 * dt * k2, P, 0.0, hold)
        k4, _ = rhs(t + dt, y + dt * k3, P, 0.0, hold)
        y = y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if frozen:
            for k, s in enumerate(SLICES):
                norm, c = np.linalg.norm(y[s]), P[f"c_theta{k + 1}"]
                if norm > c:
                    y[s] = y[s] * (c / norm)
        ys.append(y)
        modes.append(mode)
    return np.array(ys), np.array(modes)


def metrics_of(ys, P, dt: float, settle_time: float) -> dict[str, float]:
    """The metrics (docs/design.md 4) from every step end of a run that stayed ok,
    `t = 0` included."""
    t = np.arange(len(ys)) * dt
    tail = t >= settle_time - 1e-9
    cs = [controller(ti, yi, P) for ti, yi in zip(t, ys, strict=True)]
    z1 = np.abs([c["z1"] for c in cs])
    x, u, a_d = ys[:, :2], ys[:, 2], ys[:, 3:5]
    kc = np.array([P["kc1"], P["kc2"]])
    m = {
        "margin_x1": np.min(kc[0] - np.abs(x[:, 0])),
        "margin_x2": np.min(kc[1] - np.abs(x[:, 1])),
        "margin_u": np.min(P["uc"] - np.abs(u)),
        "margin_alpha1d": np.min(kc[1] - np.abs(a_d[:, 0])),
        "margin_alpha2d": np.min((P["b_hat"] * P["uc"] - np.abs(a_d[:, 1])) / P["b_hat"]),
        "z1_max": z1.max(),
        "z1_tail_max": z1[tail].max(),
        "z1_tail_rms": math.sqrt(np.mean(z1[tail] ** 2)),
        "z1_iae": float(np.sum(0.5 * dt * (z1[1:] + z1[:-1]))),
        "u_abs_max": np.max(np.abs(u)),
        "udot_abs_max": max(abs(c["u_dot"]) for c in cs),
        "u_rms": math.sqrt(np.mean(u**2)),
    }
    m["margin_rel_min"] = min(
        m["margin_x1"] / kc[0], m["margin_x2"] / kc[1], m["margin_u"] / P["uc"]
    )
    for i in (1, 2):
        s = SLICES[i - 1]
        m[f"theta{i}_ratio_max"] = np.max(np.linalg.norm(ys[:, s], axis=1)) / P[f"c_theta{i}"]
        m[f"f_err{i}_tail_max"] = max(c["f_err"][i - 1] for c, k in zip(cs, tail, strict=True) if k)
        m[f"filter_err{i}_max"] = max(
            abs(c["alpha"][i - 1] - yi[2 + i]) for c, yi in zip(cs, ys, strict=True)
        )
    return {k: float(v) for k, v in m.items()}


# ---------------------------------------------------------------------------------------
# The run: NN1 on its sphere, released, caught again.
#
# Two specs, each compiled by another test as well (the compiled rollouts are cached per
# spec, so in a suite run they compile once): the recorded reference rollout of
# `test_rollout.test_pointwise_projection_overshoots_its_bound` (5 s, tail from 2 s,
# every 100 steps) and the batched rollouts of `test_fast` (3 s, tail from 1 s, 24
# samples). One numpy run of 5 s per mode serves both.

C_THETA1 = 0.2
DT = 1e-3
RECORDED = dict(t_final=5.0, settle=2.0, every=100)
BATCHED = dict(t_final=3.0, settle=1.0, size=24)
PROJECTIONS = ("frozen", "pointwise")
# The pointwise variant of a check is in the full tier (tests/conftest.py).
TIERED = ("frozen", pytest.param("pointwise", marks=pytest.mark.slow))


def _values() -> dict[str, float]:
    return dict(ib.default_params(ib.CASE1), c_theta1=C_THETA1)


@functools.cache
def numpy_run(projection: str):
    """The numpy loop over 5 s: parameters, states at every step end, modes per step."""
    P = _values()
    ys, modes = rk4_rollout(P, DT, round(RECORDED["t_final"] / DT), projection)
    return P, ys, modes


@functools.cache
def numpy_metrics(projection: str, t_final: float, settle: float) -> dict[str, float]:
    P, ys, _ = numpy_run(projection)
    return metrics_of(ys[: round(t_final / DT) + 1], P, DT, settle)


@functools.cache
def jax_recorded(projection: str):
    """The reference rollout (`rk4_step`), recorded every 100 steps, and its metrics."""
    spec = ib.Spec.from_times(
        ib.CASE1, RECORDED["t_final"], DT, RECORDED["settle"], projection=projection
    )
    run = ib.compiled_simulate(spec, record_every=RECORDED["every"])
    metrics, rec = run(ib.as_params(_values(), spec))
    return {k: np.asarray(v) for k, v in metrics.items()}, jax.tree.map(np.asarray, rec)


def jax_batched(projection: str, fast: bool):
    """The sweep's batched rollout (`fast`: the step `rk4_factored.rk4_step_factored`), the run's
    parameters in every sample of the batch; the metrics of sample 0."""
    spec = ib.Spec.from_times(
        ib.CASE1, BATCHED["t_final"], DT, BATCHED["settle"], projection=projection
    )
    params = {k: np.full(BATCHED["size"], v, np.float64) for k, v in _values().items()}
    spec = dataclasses.replace(spec, step="factored" if fast else "reference")
    cols = jax.device_get(batched_rollout(spec)(params))
    return {k: np.asarray(v)[0] for k, v in cols.items()}


def _flat(state) -> np.ndarray:
    return np.concatenate([state.x, state.u[:, None], state.alpha_d, *state.theta], axis=1)


def _on_off_on(norm_ratio: np.ndarray, sliding: np.ndarray, per: int):
    """Steps at which NN1 first slides, is first released, and slides again (from samples
    every `per` steps); checks that it is on its sphere while it slides and goes well
    inside once released, each phase lasting at least 0.1 s."""
    on = np.flatnonzero(sliding)
    assert on.size, "NN1 never slides"
    first_on = on[0]
    off = np.flatnonzero(~sliding[first_on:])
    assert off.size, "NN1 is never released"
    first_off = first_on + off[0]
    again = np.flatnonzero(sliding[first_off:])
    assert again.size, "NN1 is not caught again"
    back = first_off + again[0]
    assert np.all(norm_ratio[first_on:first_off] >= 1 - 1e-9)  # on the sphere
    assert norm_ratio[first_off + 1 : back].min() < 0.99  # left it
    assert (back - first_off) * per * DT >= 0.1 and (first_off - first_on) * per * DT >= 0.1
    return first_on * per, first_off * per, back * per


@pytest.mark.parametrize("projection", TIERED)
def test_numpy_reference_slides_releases_and_slides_again(projection):
    """The chosen run exercises both directions of (39) in the reference itself."""
    _, ys, modes = numpy_run(projection)
    norm = np.linalg.norm(ys[:, SLICES[0]], axis=1) / C_THETA1
    on, off, back = _on_off_on(norm[:-1], modes[:, 0], 1)
    print(f"{projection}: NN1 slides from {on * DT:.3f} s, released {off * DT:.3f} s, "
          f"caught again {back * DT:.3f} s")  # fmt: skip
    assert 0.02 < on * DT < 0.1 and 0.9 < off * DT < 1.2 and 1.3 < back * DT < 1.7
    if projection == "frozen":
        assert norm.max() <= 1 + 1e-12
    else:  # the literal law creeps past its bound
        assert norm.max() > 1 + 1e-5
    assert numpy_metrics(projection, 5.0, 2.0)["margin_rel_min"] > 0  # constraints held


@pytest.mark.parametrize("projection", TIERED)
def test_reference_rollout_follows_numpy(projection):
    """`integrate.rk4_step`: every state component at every 100th step end, the mode
    decided at those steps' start states, and every metric, against the numpy loop.
    Observed: states agree to ~1e-13, metrics to ~1e-13 relative."""
    _, ys, modes = numpy_run(projection)
    want = numpy_metrics(projection, RECORDED["t_final"], RECORDED["settle"])
    got, rec = jax_recorded(projection)
    every = RECORDED["every"]
    assert int(got["status"]) == mt.OK
    y_jax = _flat(rec.state)
    y_np = ys[::every]
    assert y_jax.shape == y_np.shape
    err = np.abs(y_jax - y_np).max(axis=0)
    print(f"{projection}: max |err| x {err[:2].max():.1e} u {err[2]:.1e} "
          f"alpha_d {err[3:5].max():.1e} theta1 {err[SLICES[0]].max():.1e} "
          f"theta2 {err[SLICES[1]].max():.1e}")  # fmt: skip
    assert err.max() < 1e-9
    # the modes, sampled at the recorded step starts (the last record is t_final)
    np.testing.assert_array_equal(rec.out.sliding[0][:-1], modes[::every, 0])
    np.testing.assert_array_equal(rec.out.sliding[1][:-1], modes[::every, 1])
    norm = np.linalg.norm(rec.state.theta[0], axis=1) / C_THETA1
    _on_off_on(norm[:-1], rec.out.sliding[0][:-1], every)  # on, off and on again
    assert set(want) == set(mt.metric_names(ib.CASE1, "iblf"))
    for name, value in want.items():
        assert float(got[name]) == pytest.approx(value, rel=1e-9, abs=1e-12), name


@pytest.mark.slow
@pytest.mark.parametrize("projection", PROJECTIONS)
def test_fast_rollout_follows_numpy(projection):
    """`rk4_factored.rk4_step_factored` (what a sweep runs): every metric over 3 s against the
    numpy loop. `z1_iae`, `theta1_ratio_max` and the tail errors depend on when NN1 is
    released (at ~1.05 s) and caught again (~1.5 s)."""
    want = numpy_metrics(projection, BATCHED["t_final"], BATCHED["settle"])
    got = jax_batched(projection, fast=True)
    assert int(got["status"]) == mt.OK
    for name, value in want.items():
        assert float(got[name]) == pytest.approx(value, rel=1e-9, abs=1e-12), name


# ---------------------------------------------------------------------------------------
# The adaptive-law coefficients on and near the sphere.

TOL = adaptation.sphere_tol(jnp.float64)


def _rate_of(theta, phi, beta, z, p, c_theta, tol, sliding=None):
    """`theta' = c Phi - s theta` from `weight_rate`'s coefficients, and the mode."""
    fhat = float(theta @ phi)
    w = adaptation.weight_rate(
        jnp.float64(fhat), jnp.float64(theta @ theta), jnp.float64(beta), jnp.float64(z),
        jnp.float64(p), jnp.float64(c_theta), tol, sliding,
    )  # fmt: skip
    return float(w.c) * phi - float(w.s) * theta, bool(w.sliding)


def _case(radius_ratio: float, direction: str, c_theta: float = 0.3):
    """A weight vector at `radius_ratio * c_theta` and features whose unprojected rate
    `y = p Phi beta z` points outward, inward or along the sphere (`theta . y` > 0, < 0,
    = 0), or is zero (z = 0)."""
    rng = np.random.default_rng(7)
    theta = np.concatenate([rng.normal(size=5), np.zeros(4)])
    theta *= radius_ratio * c_theta / np.linalg.norm(theta)
    tangent = np.concatenate([np.zeros(5), rng.normal(size=4)])  # exactly orthogonal
    normal = {"out": 1.0, "in": -1.0, "along": 0.0, "zero": 1.0}[direction]
    phi = 0.7 * tangent / np.linalg.norm(tangent) + normal * theta / np.linalg.norm(theta)
    z = 0.0 if direction == "zero" else 0.05
    return theta, phi, 1.3, z, 10.0, c_theta  # theta, Phi, beta, z, p, c_theta


def expected_rate(theta, phi, beta, z, p, c_theta, tol):
    y = p * phi * beta * z
    return project(theta, y, c_theta, tol)


@pytest.mark.parametrize("direction", ["out", "in", "along", "zero"])
@pytest.mark.parametrize(
    ("radius_ratio", "tol"),
    [
        (1.0, 0.0),  # on the sphere, pointwise
        (1.0, TOL),  # on the sphere, frozen
        (1.0 + 1e-6, 0.0),  # just past it (pointwise overshoot)
        (1.0 - 0.5 * TOL, TOL),  # inside, within the tolerance: counts as on the sphere
        (1.0 - 2.0 * TOL, TOL),  # inside, beyond the tolerance: interior
        (1.0 - 0.5 * TOL, 0.0),  # the same point without tolerance: interior
        (0.5, TOL),  # well inside
    ],
    ids=["on-pointwise", "on-frozen", "past", "in-tol", "out-of-tol", "in-no-tol", "inside"],
)
def test_weight_rate_on_and_near_the_sphere(radius_ratio, tol, direction):
    """The projected rate from `weight_rate` against (39) written out: the normal part is
    removed only on the sphere (within the tolerance) *and* when the rate points outward.
    An inward rate on the sphere is left alone: the weights leave the sphere."""
    case = _case(radius_ratio, direction)
    theta = case[0]
    got, sliding = _rate_of(*case, tol)
    want, want_sliding = expected_rate(*case, tol)
    on_sphere = radius_ratio >= 1.0 - tol
    assert want_sliding == (on_sphere and direction == "out")  # the rule, spelled out
    assert sliding == want_sliding
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    radial = float(theta @ got) / np.linalg.norm(theta)
    if want_sliding:
        assert abs(radial) < 1e-14  # tangent: the norm does not grow
    elif direction == "out":
        assert radial > 1e-3
    elif direction == "in":
        assert radial < -1e-3  # points inward: the weights leave the sphere
    else:
        assert abs(radial) < 1e-14  # along the sphere or zero: nothing to remove
    if direction == "zero":
        assert np.all(got == 0.0)


@pytest.mark.parametrize("held", [True, False])
@pytest.mark.parametrize("direction", ["out", "in"])
def test_weight_rate_holds_a_given_mode(held, direction):
    """A mode passed in (the frozen step's stages 2-4) is used whatever the rate's
    direction and the norm: sliding removes the normal part, interior keeps it."""
    case = _case(0.8, direction)
    theta, phi, beta, z, p, _ = case
    got, sliding = _rate_of(*case, 0.0, sliding=jnp.asarray(held))
    assert sliding == held
    y = p * phi * beta * z
    want = y - theta * (theta @ y) / (theta @ theta) if held else y
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)


def test_weight_rate_at_zero_weights():
    """`theta = 0` (the initial state): never sliding, rate `y`, no division by zero."""
    phi = np.linspace(0.1, 0.9, 9)
    got, sliding = _rate_of(np.zeros(9), phi, 1.2, 0.1, 10.0, 1e-3, 1.0)
    assert not sliding
    np.testing.assert_allclose(got, 10.0 * phi * 1.2 * 0.1, rtol=1e-15)


# ---------------------------------------------------------------------------------------
# The located projection against the continuous switching loop.
#
# Ground truth: the numpy loop above integrated by scipy's DOP853 (rtol = atol = 1e-12)
# between mode switches, each switch found by solve_ivp as an event: a network inside
# its ball switches to sliding when `|theta|^2 = c_theta^2` (its weights are then put on
# the sphere exactly), a sliding one is released when its unprojected rate turns inward,
# `theta . y = 0`. That is (39) in continuous time, with no step.


def switching_reference(P, t_eval):
    """The states at `t_eval` and the switches `(t, network, sliding)`."""
    t, y, modes = 0.0, initial_state(P), [False, False]
    rows, switches = np.empty((len(t_eval), len(y))), []
    while True:
        events = []
        for k, s in enumerate(SLICES):
            c = P[f"c_theta{k + 1}"]
            if modes[k]:
                ev = lambda t, y, k=k, s=s: float(y[s] @ controller(t, y, P)["y"][k])  # noqa: E731
                ev.direction = -1
            else:
                ev = lambda t, y, s=s, c=c: float(y[s] @ y[s]) - c * c  # noqa: E731
                ev.direction = 1
            ev.terminal = True
            events.append(ev)
        hold = tuple(modes)
        sol = solve_ivp(lambda t, y, h=hold: rhs(t, y, P, 0.0, h)[0], (t, float(t_eval[-1])), y,
                        method="DOP853", rtol=1e-12, atol=1e-12, events=events,
                        dense_output=True)  # fmt: skip
        assert sol.success, sol.message
        inside = (t_eval >= t) & (t_eval <= sol.t[-1])
        rows[inside] = sol.sol(t_eval[inside]).T
        if sol.status == 0:
            return rows, switches
        k = next(i for i, e in enumerate(sol.t_events) if len(e))
        t, y = float(sol.t[-1]), sol.y[:, -1].copy()
        modes[k] = not modes[k]
        switches.append((t, k, modes[k]))
        if modes[k]:
            y[SLICES[k]] *= P[f"c_theta{k + 1}"] / np.linalg.norm(y[SLICES[k]])


SWITCHING_T = 2.0


@functools.cache
def switching_truth():
    t_eval = np.round(np.arange(round(SWITCHING_T / 0.01) + 1) * 0.01, 12)
    return switching_reference(_values(), t_eval)


def recorded_error(projection: str, dt: float) -> np.ndarray:
    """Largest |error| per state component over the record (every 0.01 s) against the
    switching reference."""
    spec = ib.Spec.from_times(ib.CASE1, SWITCHING_T, dt, 1.0, projection=projection)
    _, rec = ib.compiled_simulate(spec, record_every=round(0.01 / dt))(
        ib.as_params(_values(), spec)
    )
    truth, _ = switching_truth()
    return np.abs(_flat(jax.tree.map(np.asarray, rec.state)) - truth).max(axis=0)


def test_switching_reference_enters_and_leaves_the_sphere():
    """The reference itself: NN1 is caught (~0.046 s), released (~1.04 s) and caught again
    (~1.50 s), as the fixed-step loop above sees it."""
    _, switches = switching_truth()
    assert [(k, on) for _, k, on in switches[:3]] == [(0, True), (0, False), (0, True)]
    assert 0.02 < switches[0][0] < 0.1 and 0.9 < switches[1][0] < 1.2
    assert 1.3 < switches[2][0] < 1.7


@pytest.mark.slow
def test_located_projection_keeps_rk4_order_through_the_switches():
    """`projection = "located"` against the switching reference: fourth order through
    the catch and release events, where the frozen step is not. Measured (u, the state
    that carries the error): located 1.7e-7 at dt = 2e-3, 1.0e-8 at 1e-3 (16x); frozen
    4.0e-4 and 7.5e-5."""
    loc_2, loc_1 = recorded_error("located", 2e-3), recorded_error("located", 1e-3)
    frozen = recorded_error("frozen", 2e-3)
    print(f"u error: located {loc_2[2]:.2e} (2e-3), {loc_1[2]:.2e} (1e-3); frozen {frozen[2]:.2e}")
    assert frozen[2] > 1e-5  # the reference sees the frozen step's switching error
    assert loc_2.max() < frozen.max() / 100
    assert loc_2[2] / loc_1[2] > 10  # order about 4 (16 measured)
    assert loc_1.max() < 1e-7
