"""The baseline controllers (`blf`, `quadratic`, docs/baselines.md) against ground truth.

- Both rollout paths against scipy DOP853 on an independent numpy closed loop written
  here from docs/baselines.md (B1)-(B7) (projection inactive: large `c_theta`);
- `V_dot` of each design along the JAX vector field (forward-mode derivative of the
  Lyapunov function written here) against the analytic expression (B8) at random states;
- the BLF keeps `|z_1| < kb_1` on a run that comes within 7 % of it, where the quadratic
  law from the same start goes past it; a run that leaves the BLF's domain reports
  `infeasible` / `z_i` in the step where the continuous loop (DOP853) reaches a bound;
- names, defaults, config rules, and no recompile for a new `kb` value.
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
from iblf_jax import metrics as mt
from iblf_jax.closed_loop import State, vector_field
from iblf_jax.config import parse_config

T_FINAL, DT, SETTLE, EVERY = 2.0, 1e-3, 1.0, 100  # one compile per (plant, controller)

# ---------------------------------------------------------------------------------------
# Independent numpy closed loop, n = 2 (docs/baselines.md (B1)-(B7)).


def net(lists, radii):
    centres = np.array(list(itertools.product(*lists)), float)
    radii = np.asarray(radii, float)

    def phi(x):
        u = (np.asarray(x)[None, :] - centres) / radii
        return np.prod(np.where(np.abs(u) <= 1, 0.5 * (1 + np.cos(np.pi * u)), 0.0), axis=1)

    phi.size = len(centres)
    return phi


NETS = {
    "case1": (
        net([[-0.8 + 0.2 * s for s in range(9)]], [0.4]),
        net([np.linspace(-0.8, 0.8, 5), np.linspace(-2.5, 2.5, 11)], [0.6, 0.7]),
    ),
    "manipulator": (None, net([np.linspace(-1, 1, 5), np.linspace(-1, 1, 5)], [1.0, 1.0])),
}


def drift(plant, x1, x2, P):
    if plant == "case1":
        return P["a1"] * x1**2, P["a2"] * x1 * x2 + P["a3"] * x1
    return 0.0, -(P["m"] * P["g"] * P["l"] / (2 * P["M"])) * math.sin(x1)


def gain_b(plant, P):
    return 1.0 if plant == "case1" else 1.0 / P["M"]


def gain(controller, z, bound):
    """`g(z)`: (B2) for the BLF, 1 for the quadratic design."""
    return bound**2 / (bound**2 - z**2) if controller == "blf" else 1.0


class Loop:
    """State `[x1, x2, u, alpha1d, alpha2d, theta...]`; no projection."""

    def __init__(self, plant, controller):
        self.plant, self.controller, self.nets = plant, controller, NETS[plant]

    def parts(self, t, y, P, init=False):
        x1, x2, u, a1d, a2d = y[:5]
        thetas, k = [], 5
        for n in self.nets:
            thetas.append(None if n is None else y[k : k + n.size])
            k += 0 if n is None else n.size
        f = drift(self.plant, x1, x2, P)
        phis = [
            None if n is None else n(np.array([x1, x2])[: i + 1]) for i, n in enumerate(self.nets)
        ]
        fhat = [fi if ph is None else th @ ph for fi, ph, th in zip(f, phis, thetas, strict=True)]
        bh = P["b_hat"]
        v = bh * u
        kb = (P.get("kb1"), P.get("kb2"), None if "kb3" not in P else bh * P["kb3"])
        yd = P["yd_amp"] * math.sin(P["yd_freq"] * t)
        yd_dot = P["yd_amp"] * P["yd_freq"] * math.cos(P["yd_freq"] * t)
        c = self.controller
        z1 = x1 - yd
        g1 = gain(c, z1, kb[0])
        alpha1 = -fhat[0] - P["k1"] * z1 - 0.5 * g1 * z1 + yd_dot
        a1d = alpha1 if init else a1d
        a1d_dot = (alpha1 - a1d) / P["tau1"]
        z2 = x2 - a1d
        g2 = gain(c, z2, kb[1])
        alpha2 = -fhat[1] - P["k2"] * z2 - 0.5 * g2 * z2 + a1d_dot - g1 * z1 / g2
        a2d = alpha2 if init else a2d
        a2d_dot = (alpha2 - a2d) / P["tau2"]
        z3 = v - a2d
        g3 = gain(c, z3, kb[2])
        v_dot = -P["k3"] * z3 + a2d_dot - g2 * z2 / g3
        u_plant = u
        if c == "quadratic":
            vc = bh * P["uc"]
            if abs(v) >= vc and v * v_dot > 0:
                v_dot = 0.0
            u_plant = min(max(u, -P["uc"]), P["uc"])
        d = P["d_amp"] * math.sin(P["d_freq"] * t + P["d_phase"])
        dx = [f[0] + x2, f[1] + gain_b(self.plant, P) * u_plant + d]
        dth = [P[f"p{i + 1}"] * ph * g * z for i, (ph, g, z) in
               enumerate(zip(phis, (g1, g2), (z1, z2), strict=True)) if ph is not None]  # fmt: skip
        return dict(dx=dx, u_dot=v_dot / bh, a_d=(a1d, a2d), a_d_dot=(a1d_dot, a2d_dot),
                    dth=dth, z=(z1, z2, z3))  # fmt: skip

    def rhs(self, t, y, P):
        c = self.parts(t, y, P)
        return np.concatenate([c["dx"], [c["u_dot"]], c["a_d_dot"], *c["dth"]])

    def y0(self, P):
        sizes = [n.size for n in self.nets if n is not None]
        c = self.parts(
            0.0,
            np.concatenate([[P["x1_0"], P["x2_0"], P["u_0"], 0, 0], np.zeros(sum(sizes))]),
            P,
            init=True,
        )
        return np.concatenate([[P["x1_0"], P["x2_0"], P["u_0"], *c["a_d"]], np.zeros(sum(sizes))])


def values(plant, controller, **overrides):
    v = ib.default_params(plant, controller)
    assert set(overrides) <= set(v), set(overrides) - set(v)
    v.update(overrides)
    return v


def spec_of(plant, controller):
    return ib.Spec.from_times(plant, T_FINAL, DT, SETTLE, controller=controller)


def recorded(plant, controller, **overrides):
    """The reference path with its trajectory every `EVERY` steps (cached compile)."""
    spec = spec_of(plant, controller)
    v = values(plant, controller, **overrides)
    cols, rec = ib.compiled_simulate(spec, EVERY)(ib.as_params(v, spec))
    return v, mt.decode(jax.device_get(cols), plant), jax.tree.map(np.asarray, rec)


@functools.lru_cache
def fast_fn(spec):
    factored = dataclasses.replace(spec, step="factored")
    return jax.jit(lambda q: ib.simulate(q, factored))


def fast_metrics(plant, controller, **overrides):
    """The fast (sweep) path, one sample (cached compile)."""
    spec = spec_of(plant, controller)
    v = values(plant, controller, **overrides)
    return mt.decode(jax.device_get(fast_fn(spec)(ib.as_params(v, spec))), plant)


def solve(loop, P, t_eval, **kw):
    sol = solve_ivp(loop.rhs, (0.0, float(t_eval[-1])), loop.y0(P), method="DOP853",
                    rtol=1e-12, atol=1e-12, t_eval=t_eval, args=(P,), **kw)  # fmt: skip
    assert sol.status in (0, 1), sol.message
    return sol


NO_PROJ = dict(c_theta2=1e3)
CASES = [
    pytest.param(ib.CASE1, "blf", dict(NO_PROJ, c_theta1=1e3, x1_0=0.15, x2_0=-0.3, d_amp=0.2),
                 id="case1-blf"),
    pytest.param(ib.MANIPULATOR, "blf", dict(NO_PROJ, x1_0=0.3, d_amp=-0.5, M=0.55, kb2=0.9),
                 id="case2-blf-mismatch"),
    pytest.param(ib.CASE1, "quadratic", dict(NO_PROJ, c_theta1=1e3, x1_0=0.4, b_hat=1.2),
                 id="case1-quadratic"),
    # uc = 2.5: the clip and the anti-windup hold (B7) for ~0.35 s of the run
    pytest.param(ib.MANIPULATOR, "quadratic", dict(NO_PROJ, x1_0=0.6, uc=2.5),
                 id="case2-quadratic-clipped"),
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize(("plant", "controller", "overrides"), CASES)
def test_both_paths_match_scipy(plant, controller, overrides):
    """The reference path's trajectory every 0.1 s, and both paths' metrics over every
    step end, against DOP853 (rtol = atol = 1e-12) on the numpy loop above.

    Observed: states within 2e-8 (smooth cases) and 1.8e-5 (clipped: at the clip's
    corners RK4 drops to first order, the error halves with dt); metrics within 1e-8
    relative (clipped: 1e-4)."""
    v, ref, rec = recorded(plant, controller, **overrides)
    fast = fast_metrics(plant, controller, **overrides)
    assert ref["status"] == "ok" and fast["status"] == "ok"
    for i in plant.learned:
        assert ref[f"theta{i}_ratio_max"] < 0.5  # the projection never acts
    loop = Loop(plant.name, controller)
    clipped = controller == "quadratic" and plant is ib.MANIPULATOR
    t_steps = np.arange(round(T_FINAL / DT) + 1) * DT
    sol = solve(loop, v, t_steps)
    y = sol.y.T
    jax_y = np.concatenate([rec.state.x, rec.state.u[:, None], rec.state.alpha_d,
                            *rec.state.theta], axis=1)  # fmt: skip
    err = np.abs(jax_y - y[::EVERY]).max(axis=0)
    print(f"{plant.name} {controller}: max state errors {err.max():.2e}")
    if clipped:  # first order at the clip's corners: 1.8e-5, 8.5e-6 at dt / 2 (observed)
        assert err[:2].max() < 2e-6 and err[2] < 1e-5 and err.max() < 5e-5
    else:  # as tests/test_rollout.py: x to 1e-8, u to 1e-7, filters and weights to 1e-6
        assert err[:2].max() < 1e-8 and err[2] < 1e-7 and err.max() < 1e-6
    if clipped:  # the clip really acted
        assert np.any(np.abs(y[:, 2]) >= v["uc"] * (1 - 1e-9))
    # metrics of the numpy solution at every step end, against both paths
    z = np.array([loop.parts(t, yk, v)["z"] for t, yk in zip(t_steps, y, strict=True)])
    want = {
        "margin_x1": np.min(v["kc1"] - np.abs(y[:, 0])),
        "margin_x2": np.min(v["kc2"] - np.abs(y[:, 1])),
        "margin_u": np.min(v["uc"] - np.abs(y[:, 2])),
        "margin_alpha1d": np.min(v["kc2"] - np.abs(y[:, 3])),
        "z1_max": np.max(np.abs(z[:, 0])),
        "z1_tail_max": np.max(np.abs(z[t_steps >= SETTLE - 1e-9, 0])),
        "z1_iae": np.sum(0.5 * DT * (np.abs(z[1:, 0]) + np.abs(z[:-1, 0]))),
        "u_abs_max": np.max(np.abs(y[:, 2])),
        "u_rms": math.sqrt(np.mean(y[:, 2] ** 2)),
    }
    rel = 1e-4 if clipped else 1e-8
    for name, w in want.items():
        for path, got in (("reference", ref), ("fast", fast)):
            assert float(got[name]) == pytest.approx(w, rel=rel, abs=1e-10), (path, name)
    for name in mt.metric_names(plant, "iblf"):  # the two paths agree to rounding
        assert float(fast[name]) == pytest.approx(float(ref[name]), rel=1e-10, abs=1e-13), name


@pytest.mark.parametrize("controller", ["blf", "quadratic"])
@pytest.mark.parametrize("plant", [ib.CASE1, ib.MANIPULATOR], ids=["case1", "case2"])
def test_vector_field_matches_numpy_rhs(plant, controller):
    """The JAX right-hand side against the numpy loop's at 40 random states, for the
    quadratic design half of them with `|u| > uc` (the clip and the anti-windup of (B7)
    act: the plant sees `+-uc`, the command stops where it pushes outward)."""
    rng = np.random.default_rng(5)
    spec = spec_of(plant, controller)
    no_proj = {f"c_theta{i}": 1e3 for i in plant.learned}  # the numpy loop has none
    v = values(plant, controller, d_amp=0.3, **no_proj)
    p = ib.as_params(v, spec)
    loop = Loop(plant.name, controller)
    sizes = [net.size for net in plant.networks if net is not None]
    field = jax.jit(lambda t, s: vector_field(t, s, p, plant, law=spec.law)[0])
    held = 0
    for k in range(40):
        t = rng.uniform(0, 20)
        yd = v["yd_amp"] * math.sin(v["yd_freq"] * t)
        x1 = yd + rng.uniform(-0.9, 0.9) * (v["kb1"] if controller == "blf" else 0.3)
        a1d = rng.uniform(-0.5, 0.5)
        x2 = a1d + rng.uniform(-0.9, 0.9) * (v["kb2"] if controller == "blf" else 0.5)
        a2d = rng.uniform(-2, 2)
        if controller == "blf":
            u = (a2d + rng.uniform(-0.9, 0.9) * v["b_hat"] * v["kb3"]) / v["b_hat"]
        else:
            u = rng.choice([-1, 1]) * v["uc"] * (rng.uniform(1.0, 1.3) if k % 2 else rng.uniform())
        thetas = [rng.normal(0, 0.3, s) for s in sizes]
        y = np.concatenate([[x1, x2, u, a1d, a2d], *thetas])
        want = loop.rhs(t, y, v)
        state = State(jnp.asarray([x1, x2]), jnp.asarray(u), jnp.asarray([a1d, a2d]),
                      tuple(map(jnp.asarray, thetas)))  # fmt: skip
        r = field(jnp.asarray(t), state)
        got = np.concatenate([r.x, [r.u], r.alpha_d, *r.theta])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        held += controller == "quadratic" and abs(u) > v["uc"] and want[2] == 0.0
    if controller == "quadratic":
        assert held >= 5  # the anti-windup really held the command in some states


# ---------------------------------------------------------------------------------------
# V_dot along the JAX vector field against the analytic expression (B8).


def lyapunov(controller, z, bounds):
    """`sum_i V_i(z_i)`: (B1) for the BLF, `z_i^2 / 2` for the quadratic design."""
    if controller == "blf":
        return jnp.sum(0.5 * bounds**2 * jnp.log(bounds**2 / (bounds**2 - z**2)))
    return jnp.sum(0.5 * z**2)


@pytest.mark.parametrize("controller", ["blf", "quadratic"])
@pytest.mark.parametrize("plant", [ib.CASE1, ib.MANIPULATOR], ids=["case1", "case2"])
def test_vdot_matches_analytic(plant, controller):
    """At 40 random states inside the domain (random weights, filters off their targets,
    a disturbance), `d/dt V(t, state)` by forward-mode differentiation through the closed
    loop equals (B8): `sum_i g_i z_i (f_i - fhat_i + alpha_{i,d} - alpha_i) - k_i g_i z_i^2
    - g_i^2 z_i^2 / 2` over i = 1..n, `+ g_n z_n d - k_{n+1} g_{n+1} z_{n+1}^2`."""
    rng = np.random.default_rng(3)
    n = plant.order
    v = values(plant, controller, d_amp=0.3, d_phase=0.4)
    spec = spec_of(plant, controller)
    p = ib.as_params(v, spec)
    b_hat = v["b_hat"]
    bounds = np.array([v["kb1"], v["kb2"], b_hat * v["kb3"]]) if controller == "blf" else None
    scale = bounds if bounds is not None else np.array([0.3, 1.0, 4.0])

    def V(t, state):
        yd = v["yd_amp"] * jnp.sin(v["yd_freq"] * t)
        tracked = jnp.concatenate([yd[None], state.alpha_d])
        z = jnp.concatenate([state.x, b_hat * state.u[None]]) - tracked
        return lyapunov(controller, z, bounds)

    @jax.jit
    def both(t, state):
        rates, out = vector_field(t, state, p, plant, law=spec.law)
        _, vdot = jax.jvp(V, (t, state), (jnp.ones_like(t), rates))
        return vdot, out

    worst = 0.0
    for _ in range(40):
        t = rng.uniform(0, 20)
        z = rng.uniform(-0.9, 0.9, n + 1) * scale
        a_d = rng.uniform(-1, 1, n) * np.array([0.5 * v["kc2"], 2.0])
        yd = v["yd_amp"] * math.sin(v["yd_freq"] * t)
        x = z[:n] + np.concatenate([[yd], a_d[:-1]])
        u = (z[n] + a_d[-1]) / b_hat
        theta = tuple(jnp.asarray(rng.normal(0, 0.3, net.size)) for net in plant.networks
                      if net is not None)  # fmt: skip
        state = State(jnp.asarray(x), jnp.asarray(u), jnp.asarray(a_d), theta)
        vdot, out = both(jnp.asarray(t), state)
        zz, f, fhat, alpha = (np.asarray(a) for a in (out.z, out.f, out.fhat, out.alpha))
        np.testing.assert_allclose(zz, z, rtol=0, atol=1e-12)
        g = np.array([gain(controller, zz[i], None if bounds is None else bounds[i])
                      for i in range(n + 1)])  # fmt: skip
        k = np.array([v[f"k{i}"] for i in range(1, n + 2)])
        e = a_d - alpha
        d = v["d_amp"] * math.sin(v["d_freq"] * t + v["d_phase"])
        want = np.sum(g[:n] * zz[:n] * (f - fhat + e) - k[:n] * g[:n] * zz[:n] ** 2
                      - 0.5 * g[:n] ** 2 * zz[:n] ** 2)  # fmt: skip
        want += g[n - 1] * zz[n - 1] * d - k[n] * g[n] * zz[n] ** 2
        worst = max(worst, abs(float(vdot) - want) / max(1.0, abs(want)))
    print(f"max relative V_dot error {worst:.2e}")
    assert worst < 1e-10


# ---------------------------------------------------------------------------------------
# The barrier, approached and crossed.

WIDE = dict(kb2=2.4, c_theta1=1e3, c_theta2=1e3)  # leave z_2, z_3 room: z_1 is tested


@pytest.mark.slow
def test_blf_keeps_z1_below_kb1_where_quadratic_does_not():
    """Case 1 from z_1(0) = 0.25 (kb_1 = 0.3), uc = 30: the BLF run comes within 7 % of
    kb_1 (max |z_1| = 0.279 observed) and stays below it at every step end of the
    scipy solution as well; the quadratic law from the same start passes 0.3."""
    kw = dict(WIDE, x1_0=0.25, x2_0=0.5, uc=30.0, kb3=27.0)
    v, m, rec = recorded(ib.CASE1, "blf", **kw)
    assert m["status"] == "ok"
    assert 0.9 * v["kb1"] < m["z1_max"] < v["kb1"]
    z = np.abs(rec.out.z)
    bounds = np.array([v["kb1"], v["kb2"], v["b_hat"] * v["kb3"]])
    assert np.all(z < bounds)
    t = np.arange(round(T_FINAL / DT) + 1) * DT
    loop = Loop("case1", "blf")
    sol = solve(loop, v, t)
    z_ref = np.array([loop.parts(tk, yk, v)["z"][0] for tk, yk in zip(t, sol.y.T, strict=True)])
    assert np.max(np.abs(z_ref)) == pytest.approx(float(m["z1_max"]), rel=1e-8)
    q_kw = {k: val for k, val in kw.items() if not k.startswith("kb")}
    _, mq, _ = recorded(ib.CASE1, "quadratic", **q_kw)
    assert mq["z1_max"] > v["kb1"]


@pytest.mark.slow
def test_blf_leaving_its_domain_fails_at_the_true_time():
    """A slow first filter (tau_1 = 0.3) cannot follow the barrier's growing alpha_1 (the
    filter lag e_1 grows like g_1 z_1 and B8's e-term beats the barrier): the continuous
    loop (DOP853 on the numpy loop) reaches z_2 = kb_2, with z_1 within 1e-6 of kb_1, at
    t* = 0.1092 s, where the law is undefined and it stops. The RK4 run reports
    `infeasible` through an error bound (z1 observed) in the step that contains t*
    (observed t_fail = 0.110; 0.1095 and 0.10925 at dt / 2, dt / 4), and its record
    before that stays inside every bound."""
    kw = dict(WIDE, x1_0=0.2, x2_0=1.0, tau1=0.3, uc=100.0, kb3=90.0)
    v, m, rec = recorded(ib.CASE1, "blf", **kw)
    assert m["status"] == "infeasible" and m["fail_var"] in ("z1", "z2")
    bounds = np.array([v["kb1"], v["kb2"], v["b_hat"] * v["kb3"]])
    assert np.all(np.abs(rec.out.z[rec.alive]) < bounds)
    assert m["margin_x1"] > 0 and m["margin_x2"] > 0  # no state crossed first
    loop = Loop("case1", "blf")
    sol = solve_ivp(loop.rhs, (0.0, T_FINAL), loop.y0(v), method="DOP853", rtol=1e-12,
                    atol=1e-12, args=(v,))  # fmt: skip
    assert sol.status == -1, "the continuous loop should break down"
    t_star = float(sol.t[-1])
    z_star = np.abs(loop.parts(t_star, sol.y[:, -1], v)["z"]) / bounds
    print(f"t_fail {m['t_fail']:.4f}, DOP853 stops at {t_star:.5f} with |z| / kb = {z_star}")
    assert z_star.max() > 1 - 1e-6  # it stopped on the boundary of the law's domain
    assert t_star - DT <= m["t_fail"] <= t_star + DT


@pytest.mark.slow
def test_blf_start_outside_kb_fails_at_zero():
    """The paper's Case 2 start x1(0) = 0.5 is on kb_1 = kc_1 - |yd_amp| = 0.5."""
    m = fast_metrics(ib.MANIPULATOR, "blf")
    assert (m["status"], m["fail_var"], float(m["t_fail"])) == ("infeasible", "z1", 0.0)
    m = fast_metrics(ib.MANIPULATOR, "blf", x1_0=0.3, kb2=0.1)  # z_2(0) = x2(0) - alpha_1(0)
    assert (m["status"], m["fail_var"], float(m["t_fail"])) == ("infeasible", "z2", 0.0)


# ---------------------------------------------------------------------------------------
# Names, defaults, configs, compiles.


def test_names_defaults_and_config_rules():
    names = ib.param_names(ib.CASE1)
    assert not any(n.startswith("kb") for n in names)
    assert ib.param_names(ib.CASE1, "quadratic") == names
    blf = ib.param_names(ib.CASE1, "blf")
    assert [n for n in blf if n not in names] == ["kb1", "kb2", "kb3"]
    d = ib.default_params(ib.MANIPULATOR, "blf")
    assert (d["kb1"], d["kb2"], d["kb3"]) == pytest.approx((0.5, 0.5, 2.5))  # rule (B6)
    assert mt.fail_var_names(ib.CASE1, "blf")[-3:] == ("z1", "z2", "z3")
    raw = {"name": "t", "plant": "case1", "simulation": {"controller": "blf"}}
    cfg = parse_config(raw, ["kb2=1.5"])
    assert cfg.params["kb2"] == 1.5 and cfg.spec().controller == "blf"
    assert cfg.param_names == blf == cfg.spec().param_names
    with pytest.raises(ValueError, match=r"params.kb1 = -0.1: kb1 must be > 0"):
        parse_config(raw, ["kb1=-0.1"])
    with pytest.raises(ValueError, match=r"params.kb1 is not a parameter .*; allowed"):
        parse_config({"name": "t", "plant": "case1"}, ["kb1=0.2"])
    with pytest.raises(ValueError, match=r"simulation.controller = 'lqr': allowed values"):
        parse_config(raw, ["simulation.controller=lqr"])
    with pytest.raises(ValueError, match=r"controller"):
        ib.Spec(ib.CASE1, controller="lqr")


@pytest.mark.slow
def test_new_kb_value_does_not_recompile():
    spec = spec_of(ib.MANIPULATOR, "blf")
    fn = fast_fn(spec)
    for kb1 in (0.45, 0.4, 0.35):
        fast_metrics(ib.MANIPULATOR, "blf", x1_0=0.3, kb1=kb1)
    assert fn._cache_size() == 1
    assert spec_of(ib.MANIPULATOR, "iblf") != spec  # another controller: another compile


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["blf", "quadratic"])
def test_a_sweep_runs_each_variant_and_matches_single_runs(tmp_path, controller):
    """`iblf sweep` with `simulation.controller`: every row equals the single run of its
    parameters (ground truth: `compiled_simulate`, one sample at a time), kb columns
    included for the BLF, and (for the BLF; the audit's code does not depend on which
    controller, so one variant compiles its re-run) the audit re-runs the same controller."""
    import json

    from iblf_jax.integrate import compiled_simulate
    from iblf_jax.sweep.runner import read_rows, run_sweep

    sim = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "controller": controller,
           "audit": 4 if controller == "blf" else 0}  # fmt: skip
    vary = {"k1": {"low": 0.2, "high": 2.0}, "x1_0": {"low": -0.5, "high": 0.5}}
    cfg = parse_config({"name": "v", "plant": "case1", "simulation": sim,
                        "sweep": {"samples": 6, "chunk_size": 4, "vary": vary}})  # fmt: skip
    out = run_sweep(cfg, tmp_path / controller, quiet=True, report=False)
    rows = read_rows(out)
    assert ("kb1" in rows) == (controller == "blf")
    spec = cfg.spec()
    for _, row in rows.iterrows():
        p = ib.as_params({n: float(row[n]) for n in spec.param_names}, spec)
        single = mt.decode(jax.device_get(compiled_simulate(spec)(p)), spec.plant)
        assert single["status"] == row["status"] and single["fail_var"] == row["fail_var"]
        for m in ("margin_rel_min", "z1_max", "u_abs_max"):
            assert single[m] == pytest.approx(row[m], rel=1e-9, abs=1e-12, nan_ok=True)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["controller"] == controller
    if controller == "blf":
        assert meta["audit"]["samples"] == 4 and not meta["audit"]["flagged"]
