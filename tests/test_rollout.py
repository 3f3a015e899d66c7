"""The JAX rollout against ground truth: an independent numpy closed loop under scipy
DOP853, RK4's order, the frozen projection's invariance and convergence, the online
metrics against the recorded trajectory, failure statuses, and float32 runs.

`ReferenceLoop` below is written from docs/design.md §1-2 alone (numpy, no iblf_jax code): its rho
is Gauss-Legendre quadrature of the integral definition (not the closed form), its
networks are built neuron by neuron from the centre lists of docs/design.md §2.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import iblf_jax as ib
from iblf_jax import metrics as mt

# ---------------------------------------------------------------------------------------
# Independent numpy closed loop (docs/design.md §1), order n = 2.

_GL_X, _GL_W = np.polynomial.legendre.leggauss(64)
_GL_S, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W


def rho_ref(z: float, a: float, k: float) -> float:
    """`int_0^1 k^2 / (k^2 - (s z + a)^2) ds`.

    64-point Gauss-Legendre quadrature, exact to rounding while the integrand's poles
    stay at least `0.02` from [0, 1] (in units of s: `min(k - |a|, k - |a + z|) / |z|`),
    which holds along these runs except right at a failure; closer to the poles |z| is
    no longer small next to the gaps and the antiderivative
    `(k / z)(atanh((a + z) / k) - atanh(a / k))` does not cancel. (Outside the domain,
    only ever in a trial stage of the event search, the quadrature's finite value.)
    """
    gap = min(k - abs(a), k - abs(a + z))
    if gap > 0 and gap < 0.02 * abs(z):
        return (k / z) * (math.atanh((a + z) / k) - math.atanh(a / k))
    w = _GL_S * z + a
    return float(np.dot(_GL_W, k * k / (k * k - w * w)))


@dataclass(frozen=True)
class Net:
    centres: np.ndarray  # (N, d), neuron by neuron, first input slowest
    radii: np.ndarray  # (d,)

    @classmethod
    def grid(cls, lists, radii):
        return cls(np.array(list(itertools.product(*lists)), float), np.asarray(radii, float))

    def __call__(self, x) -> np.ndarray:
        u = (np.asarray(x)[None, :] - self.centres) / self.radii
        xi = np.where(np.abs(u) <= 1.0, 0.5 * (1.0 + np.cos(np.pi * u)), 0.0)
        return np.prod(xi, axis=1)


CASE1_NETS = (
    Net.grid([[-0.8 + 0.2 * (s - 1) for s in range(1, 10)]], [0.4]),
    Net.grid([np.linspace(-0.8, 0.8, 5), np.linspace(-2.5, 2.5, 11)], [0.6, 0.7]),
)
MAN_NETS = (None, Net.grid([np.linspace(-1, 1, 5), np.linspace(-1, 1, 5)], [1.0, 1.0]))


def case1_drift(x1, x2, P):
    return P["a1"] * x1**2, P["a2"] * x1 * x2 + P["a3"] * x1


def manipulator_drift(x1, x2, P):
    return 0.0, -(P["m"] * P["g"] * P["l"] / (2 * P["M"])) * math.sin(x1)


@dataclass(frozen=True)
class ReferenceLoop:
    """docs/design.md §1 with n = 2; state `[x1, x2, u, alpha1d, alpha2d, theta_1..., theta_2...]`.

    No projection: used only where the weights stay inside their balls.
    """

    drift: object
    b: object  # P -> true input gain
    nets: tuple

    def sizes(self):
        return [0 if n is None else len(n.centres) for n in self.nets]

    def _controller(self, t, x1, x2, u, a1d, a2d, thetas, P, init=False):
        f1, f2 = self.drift(x1, x2, P)
        phi = [
            None if n is None else n(np.array([x1, x2])[: i + 1]) for i, n in enumerate(self.nets)
        ]
        fhat = [
            f if ph is None else float(th @ ph)
            for f, ph, th in zip((f1, f2), phi, thetas, strict=True)
        ]
        kc1, kc2, bh = P["kc1"], P["kc2"], P["b_hat"]
        vc, v = bh * P["uc"], bh * u
        yd = P["yd_amp"] * math.sin(P["yd_freq"] * t)
        yd_dot = P["yd_amp"] * P["yd_freq"] * math.cos(P["yd_freq"] * t)
        beta1 = kc1**2 / (kc1**2 - x1**2)
        beta2 = kc2**2 / (kc2**2 - x2**2)
        beta3 = vc**2 / (vc**2 - v**2)
        z1 = x1 - yd
        alpha1 = -fhat[0] - P["k1"] * z1 - 0.5 * beta1 * z1 + yd_dot * rho_ref(z1, yd, kc1) / beta1
        if init:
            a1d = alpha1
        a1d_dot = (alpha1 - a1d) / P["tau1"]
        z2 = x2 - a1d
        alpha2 = (
            -fhat[1]
            - P["k2"] * z2
            - 0.5 * beta2 * z2
            + a1d_dot * rho_ref(z2, a1d, kc2) / beta2
            - beta1 * z1 / beta2
        )
        if init:
            a2d = alpha2
        a2d_dot = (alpha2 - a2d) / P["tau2"]
        z3 = v - a2d
        v_dot = -P["k3"] * z3 + a2d_dot * rho_ref(z3, a2d, vc) / beta3 - beta2 * z2 / beta3
        theta_dot = [
            None if ph is None else P[f"p{i + 1}"] * ph * beta * z
            for i, (ph, beta, z) in enumerate(zip(phi, (beta1, beta2), (z1, z2), strict=True))
        ]
        d = P["d_amp"] * math.sin(P["d_freq"] * t + P["d_phase"])
        dx = (f1 + x2, f2 + self.b(P) * u + d)
        return dict(
            dx=dx, u_dot=v_dot / bh, a_d=(a1d, a2d), a_d_dot=(a1d_dot, a2d_dot),
            theta_dot=theta_dot, z=(z1, z2, z3),
        )  # fmt: skip

    def _split(self, y):
        thetas, k = [], 5
        for n in self.sizes():
            thetas.append(y[k : k + n] if n else None)
            k += n
        return thetas

    def rhs(self, t, y, P):
        x1, x2, u, a1d, a2d = y[:5]
        c = self._controller(t, x1, x2, u, a1d, a2d, self._split(y), P)
        parts = [
            c["dx"],
            [c["u_dot"]],
            c["a_d_dot"],
            *[th for th in c["theta_dot"] if th is not None],
        ]
        return np.concatenate([np.ravel(p) for p in parts])

    def initial_state(self, P):
        """`theta = 0`, filters at their targets: `alpha_{1,d}(0) = alpha_1(0)`, then
        `alpha_2(0)` with `alpha_{1,d}'(0) = 0`, `alpha_{2,d}(0) = alpha_2(0)`
        (docs/design.md §1.10)."""
        thetas = [None if n == 0 else np.zeros(n) for n in self.sizes()]
        x1, x2, u = P["x1_0"], P["x2_0"], P["u_0"]
        c = self._controller(0.0, x1, x2, u, None, None, thetas, P, init=True)
        assert c["a_d_dot"] == (0.0, 0.0)
        tail = [th for th in thetas if th is not None]
        return np.concatenate([[x1, x2, u, *c["a_d"]], *tail])


CASE1_REF = ReferenceLoop(case1_drift, lambda P: 1.0, CASE1_NETS)
MAN_REF = ReferenceLoop(manipulator_drift, lambda P: 1.0 / P["M"], MAN_NETS)


def flat_state(state) -> np.ndarray:
    """The recorded `State` (leaves with a leading time axis) as (T, dim) rows."""
    return np.concatenate([state.x, state.u[:, None], state.alpha_d, *state.theta], axis=1).astype(
        np.float64
    )


def solve_reference(ref: ReferenceLoop, P, t_eval, **kw):
    y0 = ref.initial_state(P)
    sol = solve_ivp(
        ref.rhs, (0.0, float(t_eval[-1])), y0, method="DOP853", rtol=1e-12, atol=1e-12,
        t_eval=t_eval, args=(P,), **kw,
    )  # fmt: skip
    assert sol.success, sol.message
    return sol


# ---------------------------------------------------------------------------------------
# a. Rollout against scipy DOP853 with the projection inactive.


@pytest.mark.parametrize(
    ("plant", "ref", "overrides"),
    [
        pytest.param(ib.MANIPULATOR, MAN_REF, {}, id="case2-defaults", marks=pytest.mark.slow),
        pytest.param(
            ib.MANIPULATOR, MAN_REF,
            dict(d_amp=-0.5, d_phase=0.3, M=0.55, x1_0=-0.3, u_0=0.4),
            id="case2-disturbed-gain-mismatch", marks=pytest.mark.slow,
        ),
        pytest.param(ib.CASE1, CASE1_REF, dict(c_theta1=1e3, c_theta2=1e3), id="case1-no-proj"),
        pytest.param(
            ib.CASE1, CASE1_REF,
            dict(c_theta1=1e3, c_theta2=1e3, d_amp=0.2, b_hat=1.2, x2_0=-0.4),
            id="case1-no-proj-disturbed-b_hat",
        ),
    ],
)  # fmt: skip
def test_rollout_matches_scipy_dop853(simulate_case, plant, ref, overrides):
    """x, u, filters, weights and z1 at every 0.1 s over 5 s, dt = 1e-3, against DOP853
    (rtol = atol = 1e-12) on the numpy loop. Observed max errors: z1 2e-11..2e-10,
    x 3e-11..1e-9, u 3e-10..1.3e-8, alpha_d up to 1.4e-8 (RK4 at dt = 1e-3)."""
    run = simulate_case(plant, t_final=5.0, dt=1e-3, settle_time=2.0, record_every=100, **overrides)
    assert run.metrics["status"] == mt.OK
    for i in plant.learned:  # the projection never acts
        assert run.metrics[f"theta{i}_ratio_max"] < 0.9
    t = run.rec.t.astype(np.float64)
    np.testing.assert_allclose(t, np.arange(51) * 0.1, rtol=0, atol=1e-12)
    sol = solve_reference(ref, run.values, t)
    y_ref = sol.y.T
    y_jax = flat_state(run.rec.state)
    assert y_jax.shape == y_ref.shape
    np.testing.assert_allclose(y_jax[0], y_ref[0], rtol=0, atol=1e-13)  # initial state
    err = np.abs(y_jax - y_ref)
    z1_ref = y_ref[:, 0] - run.values["yd_amp"] * np.sin(run.values["yd_freq"] * t)
    z1_err = np.max(np.abs(run.rec.out.z[:, 0] - z1_ref))
    print(
        f"max |err|: x {err[:, :2].max():.2e}, u {err[:, 2].max():.2e}, alpha_d "
        f"{err[:, 3:5].max():.2e}, theta {err[:, 5:].max():.2e}, z1 {z1_err:.2e}"
    )
    assert z1_err < 1e-8
    assert err[:, :2].max() < 1e-8
    assert err[:, 2].max() < 1e-7
    assert err.max() < 1e-6


# ---------------------------------------------------------------------------------------
# b. RK4's order of convergence.


@pytest.mark.slow
def test_rk4_order_is_four(simulate_case):
    """Case 2 over 1 s with the learning off (p2 = 0): the error at T against DOP853 for
    dt, dt/2, dt/4 falls by ~16 each time (observed orders 4.00, 4.04).

    p2 = 0 keeps theta = 0, which makes the closed loop C-infinity. With learning on, the
    raised cosines (eq. 6, only C^1 at the edge of their support) put kinks in the
    weight dynamics wherever x crosses a support edge (x_j in {-0.5, 0, 0.5} here), and
    the observed order at these step sizes scatters between ~2.4 and ~5.5.
    """
    t_final = 1.0
    overrides = dict(p2=0.0, x1_0=0.3, x2_0=-0.2)
    errs = []
    for dt in (0.025, 0.0125, 0.00625):
        n = round(t_final / dt)
        run = simulate_case(ib.MANIPULATOR, t_final=t_final, dt=dt, record_every=n, **overrides)
        assert run.metrics["status"] == mt.OK
        if not errs:
            sol = solve_reference(MAN_REF, run.values, np.array([0.0, t_final]))
            y_ref = sol.y.T[-1]
        y = flat_state(run.rec.state)[-1]
        assert np.all(y[5:] == 0.0)
        errs.append(np.max(np.abs(y - y_ref)))
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    print("errors at T", errs, "observed orders", orders)
    assert errs[-1] > 1e-10  # far above the reference's own error (~1e-12)
    for q in orders:
        assert 3.5 < q < 4.5


# ---------------------------------------------------------------------------------------
# c. Frozen projection: the ball is invariant, and it converges.

FROZEN_T = 5.0


@pytest.mark.slow
def test_frozen_projection_keeps_ball_and_converges(simulate_case):
    """Case 1 defaults (theta1 reaches its bound 0.3 within 0.1 s): at every recorded
    time |theta_i| <= c_theta_i (1 + 1e-12), and the z1 error against a dt = 2.5e-4 run
    more than halves from dt = 4e-3 to 2e-3."""
    runs = {
        dt: simulate_case(
            ib.CASE1,
            t_final=FROZEN_T,
            dt=dt,
            settle_time=FROZEN_T / 2,
            record_every=round(0.1 / dt),
        )
        for dt in (4e-3, 2e-3, 2.5e-4)
    }
    for dt, run in runs.items():
        assert run.metrics["status"] == mt.OK
        assert run.metrics["theta1_ratio_max"] > 1 - 1e-9, "projection never engaged"
        for i, th in zip(ib.CASE1.learned, run.rec.state.theta, strict=True):
            c = run.values[f"c_theta{i}"]
            norm = np.linalg.norm(th, axis=1)
            assert norm.max() <= c * (1 + 1e-12), (dt, i, norm.max() / c - 1)
            assert run.metrics[f"theta{i}_ratio_max"] <= 1 + 1e-12
        # it stays on the sphere for a while, i.e. the sliding mode is exercised
        on = np.linalg.norm(run.rec.state.theta[0], axis=1) >= 0.3 * (1 - 1e-9)
        assert on.sum() >= 10, dt
        assert np.any(run.rec.out.sliding[0])
    fine = runs[2.5e-4].rec.out.z[:, 0]
    errs = {dt: np.max(np.abs(runs[dt].rec.out.z[:, 0] - fine)) for dt in (4e-3, 2e-3)}
    ratio = errs[4e-3] / errs[2e-3]
    print(f"z1 errors vs dt = 2.5e-4: {errs}, ratio {ratio:.2f}")
    assert errs[2e-3] < errs[4e-3] / 2
    assert errs[2e-3] < 1e-4


@pytest.mark.slow
def test_pointwise_projection_overshoots_its_bound(simulate_case):
    """The literal eq. (39) evaluated inside the RK4 stages lets |theta1| creep past
    c_theta1 (docs/design.md §1.9); at dt = 1e-3 it overshoots ~0.7 % (observed), frozen never."""
    kw = dict(t_final=5.0, dt=1e-3, settle_time=2.0, record_every=100)
    pointwise = simulate_case(ib.CASE1, projection="pointwise", **kw)
    frozen = simulate_case(ib.CASE1, **kw)
    assert pointwise.metrics["status"] == mt.OK
    over = np.linalg.norm(pointwise.rec.state.theta[0], axis=1).max() / 0.3 - 1
    print(f"pointwise: max |theta1| / c_theta1 - 1 = {over:.3e}")
    assert over > 1e-4
    assert pointwise.metrics["theta1_ratio_max"] > 1 + 1e-4
    assert frozen.metrics["theta1_ratio_max"] <= 1 + 1e-12
    # both track the same reference: the runs stay close
    dz = np.max(np.abs(pointwise.rec.out.z[:, 0] - frozen.rec.out.z[:, 0]))
    assert dz < 0.05


# ---------------------------------------------------------------------------------------
# d. Online metrics against the recorded trajectory.


def metrics_from_record(rec, values, spec, settle_time):
    """docs/design.md §4 from a record of every step end (record_every = 1), in numpy."""
    plant, n = spec.plant, spec.plant.order
    t = rec.t.astype(np.float64)
    x, u, a_d = rec.state.x, rec.state.u, rec.state.alpha_d
    z1 = np.abs(rec.out.z[:, 0])
    tail = t >= settle_time - 1e-9
    kc = np.array([values[f"kc{i}"] for i in range(1, n + 1)])
    uc, bh = values["uc"], values["b_hat"]
    m = {}
    for i in range(n):
        m[f"margin_x{i + 1}"] = np.min(kc[i] - np.abs(x[:, i]))
    m["margin_u"] = np.min(uc - np.abs(u))
    for i in range(n - 1):
        m[f"margin_alpha{i + 1}d"] = np.min(kc[i + 1] - np.abs(a_d[:, i]))
    m[f"margin_alpha{n}d"] = np.min((bh * uc - np.abs(a_d[:, n - 1])) / bh)
    m["margin_rel_min"] = min(
        *(m[f"margin_x{i + 1}"] / kc[i] for i in range(n)), m["margin_u"] / uc
    )
    m["z1_max"] = z1.max()
    m["z1_tail_max"] = z1[tail].max()
    m["z1_tail_rms"] = math.sqrt(np.mean(z1[tail] ** 2))
    m["z1_iae"] = np.sum(0.5 * np.diff(t) * (z1[1:] + z1[:-1]))
    for i in plant.learned:
        m[f"f_err{i}_tail_max"] = np.max(np.abs(rec.out.f[tail, i - 1] - rec.out.fhat[tail, i - 1]))
    for k, i in enumerate(plant.learned):
        m[f"theta{i}_ratio_max"] = (
            np.max(np.linalg.norm(rec.state.theta[k], axis=1)) / values[f"c_theta{i}"]
        )
    for i in range(n):
        m[f"filter_err{i + 1}_max"] = np.max(np.abs(rec.out.alpha[:, i] - a_d[:, i]))
    m["u_abs_max"] = np.max(np.abs(u))
    m["udot_abs_max"] = np.max(np.abs(rec.out.u_dot))
    m["u_rms"] = math.sqrt(np.mean(u**2))
    return m, tail


@pytest.mark.slow
def test_online_metrics_equal_recorded(simulate_case):
    """Case 1 (b_hat = 1.25 so that `margin_alpha2d` is visibly in units of u, u_0 = 0.5
    so that the t = 0 sample counts in u_rms), 3 s with the tail from 1.5 s: the scan's
    reductions against the record of every step end."""
    run = simulate_case(
        ib.CASE1,
        t_final=3.0,
        dt=1e-3,
        settle_time=1.5,
        record_every=1,
        b_hat=1.25,
        d_amp=0.2,
        u_0=0.5,
    )
    assert run.metrics["status"] == mt.OK
    rec = run.rec
    assert rec.t.shape == (3001,) and np.all(rec.alive)
    np.testing.assert_allclose(rec.t, np.arange(3001) * 1e-3, rtol=0, atol=1e-12)
    expected, tail = metrics_from_record(rec, run.values, run.spec, 1.5)
    assert tail.sum() == 1501
    assert set(expected) == set(mt.metric_names(ib.CASE1, "iblf"))
    for name, want in expected.items():
        got = float(run.metrics[name])
        assert got == pytest.approx(float(want), rel=1e-12, abs=1e-14), name
    # the unscaled alpha_2d margin would differ: the division by b_hat is exercised
    unscaled = np.min(1.25 * 10.0 - np.abs(rec.state.alpha_d[:, 1]))
    assert abs(unscaled - float(run.metrics["margin_alpha2d"])) > 0.1
    # and the unrecorded rollout returns the same metrics
    plain = simulate_case(
        ib.CASE1, t_final=3.0, dt=1e-3, settle_time=1.5, b_hat=1.25, d_amp=0.2, u_0=0.5
    )
    for name in expected:
        assert float(plain.metrics[name]) == pytest.approx(float(run.metrics[name]), rel=1e-13)


# ---------------------------------------------------------------------------------------
# e. Failure statuses.

NAMES1 = mt.fail_var_names(ib.CASE1, "iblf")
FAIL_KW = dict(t_final=2.0, dt=1e-3, settle_time=0.02, record_every=1)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("overrides", "status", "var"),
    [
        (dict(x1_0=0.85), "state_violation", "x1"),
        (dict(x1_0=-0.85), "state_violation", "x1"),
        (dict(x1_0=0.8), "state_violation", "x1"),  # on the barrier is a violation
        (dict(x2_0=2.6), "state_violation", "x2"),
        (dict(u_0=10.5), "input_violation", "u"),
        (dict(u_0=-10.0), "input_violation", "u"),
        (dict(x1_0=0.85, u_0=11.0), "state_violation", "x1"),  # first match wins
        (dict(x1_0=0.75), "infeasible", "alpha1d"),  # |alpha_1(0)| > kc2 = 2.5
    ],
)
def test_initial_state_violations(simulate_case, overrides, status, var):
    run = simulate_case(ib.CASE1, **FAIL_KW, **overrides)
    m = run.metrics
    assert mt.STATUSES[int(m["status"])] == status
    assert NAMES1[int(m["fail_var"])] == var
    assert float(m["t_fail"]) == 0.0
    for name in mt.metric_names(ib.CASE1, "iblf"):
        assert np.isnan(m[name]), (name, m[name])
    assert not np.any(run.rec.alive)
    # frozen from the start
    y = flat_state(run.rec.state)
    np.testing.assert_array_equal(y, np.broadcast_to(y[0], y.shape))


def test_alpha1d_infeasible_at_start_is_real():
    """Independent check of the x1_0 = 0.75 case: alpha_1(0) from the numpy loop."""
    P = dict(ib.default_params(ib.CASE1), x1_0=0.75)
    y0 = CASE1_REF.initial_state(P)
    assert abs(y0[3]) >= P["kc2"]
    P["x1_0"] = 0.7  # still feasible at t = 0
    y0 = CASE1_REF.initial_state(P)
    assert abs(y0[3]) < P["kc2"] and abs(y0[4]) < P["uc"]


# x1_0 = 0.6: alpha_{2,d} runs into the input bound uc = 10 after ~0.07 s (found by a
# search over x1_0; the expected failure time is not hard-coded).
INFEASIBLE_X10 = 0.6


@pytest.mark.slow
@pytest.mark.parametrize("c_theta", [None, 1e3], ids=["defaults", "no-proj"])
def test_infeasible_alpha2d_then_frozen(simulate_case, c_theta):
    kw = {} if c_theta is None else dict(c_theta1=c_theta, c_theta2=c_theta)
    run = simulate_case(ib.CASE1, **FAIL_KW, x1_0=INFEASIBLE_X10, **kw)
    m, rec = run.metrics, run.rec
    assert mt.STATUSES[int(m["status"])] == "infeasible"
    assert NAMES1[int(m["fail_var"])] == "alpha2d"
    t_fail = float(m["t_fail"])
    dt = run.spec.dt
    assert 0 < t_fail < run.spec.t_final
    k_fail = round(t_fail / dt)
    assert t_fail == pytest.approx(k_fail * dt, abs=1e-12)  # a step end
    # the failed sample's metrics are finite (over the step ends before t_fail; the tail
    # starts at 0.02 s, before it)
    assert t_fail > 0.02 + dt
    for name in mt.metric_names(ib.CASE1, "iblf"):
        assert np.isfinite(m[name]), name
    assert 0 < float(m["margin_alpha2d"]) < 0.5
    assert float(m["margin_alpha2d"]) == pytest.approx(
        float(np.min(10.0 - np.abs(rec.state.alpha_d[:k_fail, 1]))), rel=1e-12
    )
    # alive strictly before t_fail, dead from t_fail on; state frozen from t_fail - dt
    np.testing.assert_array_equal(rec.alive, rec.t < t_fail - 0.5 * dt)
    y = flat_state(rec.state)
    frozen = y[k_fail - 1 :]
    np.testing.assert_array_equal(frozen, np.broadcast_to(frozen[0], frozen.shape))
    assert np.all(np.isfinite(y))
    assert np.any(y[k_fail - 1] != y[k_fail - 2])  # it was moving before
    if c_theta is not None:
        # Against the independent loop: |alpha_2d| reaches vc = 10 within a step or two
        # of t_fail (the stage states of the failing step may cross first).
        P = run.values

        def hits_bound(t, y, P):
            return 10.0 - abs(y[4]) - 1e-12

        hits_bound.terminal = True
        sol = solve_reference(CASE1_REF, P, np.array([0.0, 0.5]), events=hits_bound)
        t_star = float(sol.t_events[0][0])
        print(f"t_fail {t_fail}, reference crossing {t_star:.6f}")
        assert t_fail - 2 * dt <= t_star <= t_fail + dt


# ---------------------------------------------------------------------------------------
# f. float32.


def _rel(a, b):
    return abs(float(a) - float(b)) / abs(float(b))


@pytest.mark.slow
def test_float32_metrics_and_dtypes(simulate_case):
    """Case 1 defaults, 5 s, float32 vs float64. z1_max is reached at the start, before
    the projection matters: float32 rounding (u = 6e-8) amplified by the loop's O(1e2)
    sensitivity gives ~1e-5 at most (observed ~1e-5): rel 1e-4."""
    kw = dict(t_final=5.0, dt=1e-3, settle_time=2.0, record_every=100)
    r32 = simulate_case(ib.CASE1, dtype="float32", **kw)
    r64 = simulate_case(ib.CASE1, dtype="float64", **kw)
    for name, v in r32.metrics.items():
        if name in ("status", "fail_var"):
            assert np.issubdtype(v.dtype, np.integer)
        else:
            assert v.dtype == np.float32, name
    for leaf in [r32.rec.t, *r32.rec.state[:3], *r32.rec.state.theta, *r32.rec.out[:6]]:
        assert leaf.dtype == np.float32
    assert int(r32.metrics["status"]) == mt.OK
    assert _rel(r32.metrics["z1_max"], r64.metrics["z1_max"]) < 1e-4
    assert float(r32.metrics["theta1_ratio_max"]) <= 1 + 4 * np.finfo(np.float32).eps
    # the paper-level quantities agree to 1 % (differences ~1e-3 observed, see below)
    for name in mt.metric_names(ib.CASE1, "iblf"):
        assert _rel(r32.metrics[name], r64.metrics[name]) < 1e-2, name


@pytest.mark.slow
def test_float32_without_projection_tracks_float64(simulate_case):
    """Projection inactive: float32 follows float64 to float32 rounding times the loop's
    sensitivity (z1 within 1e-5; ~1e-6 observed), metrics to rel 1e-4."""
    kw = dict(t_final=5.0, dt=1e-3, settle_time=2.0, record_every=100, c_theta1=1e3, c_theta2=1e3)
    r32 = simulate_case(ib.CASE1, dtype="float32", **kw)
    r64 = simulate_case(ib.CASE1, dtype="float64", **kw)
    dz = np.max(np.abs(r32.rec.out.z[:, 0].astype(np.float64) - r64.rec.out.z[:, 0]))
    print(f"float32 vs float64, no projection: max |dz1| = {dz:.2e}")
    assert dz < 1e-5
    for name in mt.metric_names(ib.CASE1, "iblf"):
        if name.startswith("theta"):
            continue
        assert _rel(r32.metrics[name], r64.metrics[name]) < 1e-4, name


@pytest.mark.slow
def test_float32_frozen_projection_tracks_float64(simulate_case):
    kw = dict(t_final=5.0, dt=1e-3, settle_time=2.0, record_every=100)
    r32 = simulate_case(ib.CASE1, dtype="float32", **kw)
    r64 = simulate_case(ib.CASE1, dtype="float64", **kw)
    dz = np.max(np.abs(r32.rec.out.z[:, 0].astype(np.float64) - r64.rec.out.z[:, 0]))
    print(f"float32 vs float64, frozen projection: max |dz1| = {dz:.2e}")
    assert dz < 1e-5


@pytest.mark.slow
def test_recorded_trajectory_has_every_record_time_when_t_final_is_not_a_multiple():
    """t_final = 0.05 s with record_dt = 0.02 s: rows at 0, 0.02, 0.04 and 0.05, and the
    row at 0.04 is the end state of a run that stops there (ground truth: that run)."""
    from iblf_jax.config import parse_config
    from iblf_jax.run import run_single

    def run(t_final):
        sim = {"t_final": t_final, "dt": 1e-3, "settle_time": 0.0, "record_dt": 0.02}
        return run_single(parse_config({"name": "r", "plant": "case1", "simulation": sim}))[1]

    traj = run(0.05)
    np.testing.assert_allclose(traj["t"], [0.0, 0.02, 0.04, 0.05], rtol=0, atol=1e-12)
    short = run(0.04)
    cols = ["x1", "x2", "u"]
    np.testing.assert_allclose(traj.iloc[2][cols].to_numpy(float),
                               short.iloc[-1][cols].to_numpy(float), rtol=1e-12)  # fmt: skip
