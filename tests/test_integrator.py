"""`[simulation] integrator = "etd4"` against ground truth (docs/design.md §3.6).

The exponential filter stages against closed-form solutions of a forced command filter
(exact for quadratic forcing at any `dt / tau`), their order on a smooth forcing and on
a stiff filter, the closed loop against the independent scipy DOP853 reference of
`test_rollout.py` on a stiff and a non-stiff case, the order on Case 2, float32 against
float64, the factored fast path against the reference step, and the config setting.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rollout import CASE1_REF, MAN_REF, flat_state, solve_reference

import iblf_jax as ib
from iblf_jax import metrics as mt
from iblf_jax.config import load_config, parse_config, to_toml
from iblf_jax.rk4 import etd4_filter_stages, phi123
from iblf_jax.sweep.audit import reference_spec
from iblf_jax.sweep.store import fingerprint

# ---------------------------------------------------------------------------------------
# a. The filter stages alone: y' = (a(t) - y) / tau, y(0) = y0.

STAGE_TIMES = (0.0, 0.5, 0.5, 1.0)  # c of the four stages


def filter_rollout(a, y0: float, dt: float, n: int, tau: float) -> float:
    """The step's filter recurrence for a forcing `a(t)` that does not depend on `y`:
    `y <- E y + sum_j G_j a(t + c_j dt)` with the library's coefficients."""
    st = etd4_filter_stages(dt, jnp.asarray([tau], jnp.float64))
    e_final = float(st.exp[-1][0])
    gains = [0.0 if g is None else float(g[0]) for g in st.gain[-1]]
    y = y0
    for k in range(n):
        forcing = [a(k * dt + c * dt) for c in STAGE_TIMES]
        y = e_final * y + sum(g * f for g, f in zip(gains, forcing, strict=True))
    return y


def exact_polynomial(coef, y0: float, t: float, tau: float) -> float:
    """The closed form for polynomial forcing: `y_p = sum_k (-tau)^k a^(k)(t)`, plus
    `(y0 - y_p(0)) exp(-t / tau)`."""
    P = np.polynomial.polynomial

    def particular(s):
        total, c, k = 0.0, np.asarray(coef, float), 0
        while c.size and np.any(c):
            total += (-tau) ** k * P.polyval(s, c)
            c, k = P.polyder(c), k + 1
        return total

    return particular(t) + (y0 - particular(0.0)) * math.exp(-t / tau)


@pytest.mark.parametrize("dt_over_tau", [0.2, 1.0, 5.0])
def test_filter_stages_exact_for_quadratic_forcing(dt_over_tau):
    """Exact (to rounding) for `a` constant, linear and quadratic in t at any step, where
    classic RK4 is not (at dt / tau = 5 it is unstable: |R(-5)| = 13.7)."""
    tau, t_end = 0.01, 0.2
    dt = dt_over_tau * tau
    n = round(t_end / dt)
    for coef in ([0.7], [0.3, -2.0], [0.1, 1.5, -4.0]):
        a = lambda t, c=coef: float(np.polynomial.polynomial.polyval(t, c))  # noqa: E731
        got = filter_rollout(a, 0.25, dt, n, tau)
        want = exact_polynomial(coef, 0.25, n * dt, tau)
        assert abs(got - want) < 1e-13, (coef, got, want)


def exact_harmonic(t: float, tau: float) -> float:
    """The closed form for `a = sin(20 t) + 0.3 cos(7 t)` from `y(0) = a(0)`: each
    harmonic `A sin(w t) + B cos(w t)` has the particular solution
    `(A (sin - w tau cos) + B (cos + w tau sin)) / (1 + (w tau)^2)`."""

    def particular(s):
        total = 0.0
        for amp_sin, amp_cos, w in ((1.0, 0.0, 20.0), (0.0, 0.3, 7.0)):
            wt, sn, cs = w * tau, math.sin(w * s), math.cos(w * s)
            total += (amp_sin * (sn - wt * cs) + amp_cos * (cs + wt * sn)) / (1.0 + wt * wt)
        return total

    return particular(t) + (0.3 - particular(0.0)) * math.exp(-t / tau)


def test_filter_stages_order_and_stiffness():
    """`a = sin(20 t) + 0.3 cos(7 t)`: fourth order in dt at `tau = 5e-3`; at a fixed
    `dt = 4e-3`, the error stays below 1e-6 for `dt / tau` from 0.1 to 40, where
    `(dt / tau)^4` grows by 10^10 (measured: 2e-8..2.4e-7; classic RK4 is unstable
    beyond `dt / tau = 2.79`)."""
    a = lambda t: math.sin(20 * t) + 0.3 * math.cos(7 * t)  # noqa: E731
    t_end = 0.4

    def error(dt, tau):
        n = round(t_end / dt)
        return abs(filter_rollout(a, a(0.0), dt, n, tau) - exact_harmonic(n * dt, tau))

    errs = [error(dt, 5e-3) for dt in (4e-3, 2e-3, 1e-3)]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    print("errors", errs, "orders", orders)
    for q in orders:
        assert 3.5 < q < 5.0
    stiff = [error(4e-3, tau) for tau in (0.04, 4e-3, 1e-3, 1e-4)]
    print("errors at dt = 4e-3, dt / tau = 0.1, 1, 4, 40:", stiff)
    assert max(stiff) < 1e-6


def test_phi_functions_float32_and_float64():
    """`phi_1..3` against their series summed in Python floats (and the closed forms
    where they do not cancel), across the series/closed-form switch at |z| = 1."""
    zs = np.array([-1e-6, -1e-3, -0.2, -0.999, -1.0, -1.001, -3.0, -40.0])

    def want(z, k):
        if abs(z) < 4:
            return sum(z**m / math.factorial(m + k) for m in range(60))
        tail = sum(z**j / math.factorial(j) for j in range(k))
        return (math.exp(z) - tail) / z**k

    for dtype, rtol in ((jnp.float64, 1e-14), (jnp.float32, 2e-6)):
        got = np.asarray(phi123(jnp.asarray(zs, dtype)), np.float64)
        for k in (1, 2, 3):
            w = np.array([want(z, k) for z in zs])
            np.testing.assert_allclose(got[k - 1], w, rtol=rtol, err_msg=f"phi_{k} {dtype}")


# ---------------------------------------------------------------------------------------
# b. The closed loop against scipy DOP853 (the independent numpy loop of test_rollout).

LOOP_T, LOOP_DT = 1.0, 1e-3


def etd4_run(plant, dtype="float64", record=True, fast=False, t_final=LOOP_T, dt=LOOP_DT, **over):
    spec = ib.Spec.from_times(plant, t_final, dt, t_final / 2, dtype=dtype, integrator="etd4")
    values = ib.default_params(plant)
    values.update(over)
    p = ib.as_params(values, spec)
    if record:
        metrics, rec = ib.compiled_simulate(spec, record_every=round(0.01 / dt))(p)
        return values, jax.tree.map(np.asarray, metrics), jax.tree.map(np.asarray, rec)
    spec = dataclasses.replace(spec, step="factored" if fast else "reference")
    f = jax.jit(lambda q: ib.simulate(q, spec))
    return values, jax.tree.map(np.asarray, f(p)), None


STIFF = dict(c_theta1=1e3, c_theta2=1e3, tau1=0.01, tau2=0.005)  # dt / tau2 = 0.2
NON_STIFF = dict(c_theta1=1e3, c_theta2=1e3)  # tau = 0.067, 0.033


@pytest.mark.slow
@pytest.mark.parametrize(
    ("overrides", "tol_u"),
    [pytest.param(NON_STIFF, 1e-4, id="non-stiff"), pytest.param(STIFF, 1e-3, id="stiff")],
)
def test_closed_loop_matches_dop853(overrides, tol_u):
    """Case 1 without the projection acting, 1 s at dt = 1e-3, every 10 ms. Measured
    max errors: non-stiff x 6e-7, u 4e-6, alpha_d 7e-6; stiff x 3e-5, u 1.5e-4,
    alpha_d 3.2e-4 (classic RK4 is 10x more accurate here, docs/design.md §3.6)."""
    values, metrics, rec = etd4_run(ib.CASE1, **overrides)
    assert metrics["status"] == mt.OK
    assert metrics["theta1_ratio_max"] < 0.9 and metrics["theta2_ratio_max"] < 0.9
    y_ref = solve_reference(CASE1_REF, values, rec.t.astype(np.float64)).y.T
    err = np.abs(flat_state(rec.state) - y_ref)
    print(f"max |err|: x {err[:, :2].max():.2e}, u {err[:, 2].max():.2e}, "
          f"alpha_d {err[:, 3:5].max():.2e}, theta {err[:, 5:].max():.2e}")  # fmt: skip
    assert err[:, :2].max() < tol_u / 10
    assert err[:, 2].max() < tol_u
    assert err[:, 3:5].max() < 2 * tol_u


@pytest.mark.slow
def test_order_four_on_a_smooth_problem():
    """Case 2 over 1 s with learning off (p2 = 0, the C-infinity loop of
    `test_rk4_order_is_four`): the error against DOP853 falls by ~14 from dt = 0.0125
    to 0.00625 (measured order 3.8; 3.7 from 0.025)."""
    overrides = dict(p2=0.0, x1_0=0.3, x2_0=-0.2)
    errs, y_ref = [], None
    for dt in (0.0125, 0.00625):
        spec = ib.Spec.from_times(ib.MANIPULATOR, 1.0, dt, 0.5, integrator="etd4")
        values = {**ib.default_params(ib.MANIPULATOR), **overrides}
        n = spec.n_steps
        _, rec = ib.compiled_simulate(spec, record_every=n)(ib.as_params(values, spec))
        if y_ref is None:
            y_ref = solve_reference(MAN_REF, values, np.array([0.0, 1.0])).y.T[-1]
        errs.append(np.max(np.abs(flat_state(jax.tree.map(np.asarray, rec.state))[-1] - y_ref)))
    order = math.log2(errs[0] / errs[1])
    print("errors at T", errs, "observed order", order)
    assert errs[-1] > 1e-10
    assert 3.5 < order < 4.6


# ---------------------------------------------------------------------------------------
# c. float32 against float64, the fast path against the reference step.


@pytest.mark.slow
def test_float32_and_fast_path():
    """Case 1 defaults with the projection acting (theta1 reaches its ball), 1 s: the
    float32 rollout within 1e-4 of float64 on every margin relative to its bound; the
    factored fast path within 1e-10 relative of the reference step in float64 (classic
    RK4's metrics differ from etd4's by far more, so a fast path that fell back to it
    fails)."""
    stiff = dict(tau2=0.005)
    _, ref64, _ = etd4_run(ib.CASE1, **stiff)
    _, ref32, _ = etd4_run(ib.CASE1, dtype="float32", **stiff)
    _, fast64, _ = etd4_run(ib.CASE1, record=False, fast=True, **stiff)
    assert ref64["status"] == ref32["status"] == fast64["status"] == mt.OK
    assert ref64["theta1_ratio_max"] > 1 - 1e-6, "projection never engaged"
    margins = [k for k in mt.metric_names(ib.CASE1, "iblf") if k.startswith("margin_")]
    for k in margins:
        assert abs(float(ref32[k]) - float(ref64[k])) < 1e-4 * 10.0, k  # bounds <= uc = 10
    for k in mt.metric_names(ib.CASE1, "iblf"):
        a, b = float(fast64[k]), float(ref64[k])
        assert abs(a - b) <= 1e-10 * max(abs(b), 1e-3), (k, a, b)


# ---------------------------------------------------------------------------------------
# d. The setting.


def test_integrator_setting(tmp_path):
    """Validated with a one-line message naming key, value and allowed values; in the
    resolved config.toml, hence in the fingerprint; the spec and the audit's reference
    spec carry it."""
    raw = {"name": "t", "plant": "case1", "simulation": {"t_final": 1.0, "settle_time": 0.5}}
    with pytest.raises(ValueError, match=r"^simulation.integrator = 'rk5': allowed values "
                                         r"are rk4, etd4, tsit5$"):  # fmt: skip
        parse_config({**raw, "simulation": {"integrator": "rk5"}})
    old = parse_config(raw)
    new = parse_config({**raw, "simulation": {**raw["simulation"], "integrator": "etd4"}})
    assert old.spec().integrator == "rk4" and new.spec().integrator == "etd4"
    assert 'integrator = "etd4"' in to_toml(new)
    assert fingerprint(to_toml(old)) != fingerprint(to_toml(new))
    path = tmp_path / "c.toml"
    path.write_text(to_toml(new))
    assert load_config(path) == new
    assert reference_spec(new).integrator == "etd4"
    with pytest.raises(ValueError, match="integrator"):
        ib.Spec(ib.CASE1, integrator="euler")
