"""Peer: a plain, vectorised NumPy implementation of the Case 1 closed loop (docs/design.md).

Independent of ``iblf_jax`` (written from ``docs/design.md`` §1-3 only), so that the
project's rollout can be checked and timed against it.  One batch of samples is one
``(batch, 69)`` array; every parameter is a ``(batch,)`` array.

State order (69 numbers per sample)::

    x1, x2, u, alpha1d, alpha2d, theta1[9], theta2[55]

``vector_field`` is the closed loop ``f(t, y, params, mode)``; ``rk4_rollout`` is classic
RK4 with the "frozen" projection (docs/design.md §1.9: mode decided at each step's start, held
through the four stages, then a rescale onto the ball).  ``mode=None`` in
``vector_field`` gives the literal pointwise projection (39), which the scipy peer uses.
"""

from __future__ import annotations

import math

import numpy as np

N_STATE = 69
IX1, IX2, IU, IA1D, IA2D = 0, 1, 2, 3, 4
TH1 = slice(5, 14)
TH2 = slice(14, 69)

# eqs. (5)-(6); NN1 centres -0.8 + 0.2 (s-1): the paper's 2 (s-1) is a typo (docs/design.md §2.3).
NN1_CENTRES = -0.8 + 0.2 * np.arange(9)
NN1_RADIUS = 0.4
NN2_X1_CENTRES = np.array([-0.8, -0.4, 0.0, 0.4, 0.8])
NN2_X1_RADIUS = 0.6
NN2_X2_CENTRES = -2.5 + 0.5 * np.arange(11)
NN2_X2_RADIUS = 0.7

# Case 1 defaults (docs/design.md §2.1): the text's gains k = (0.5, 2.5, 2.5), the undisturbed run.
CASE1_DEFAULTS: dict[str, float] = {
    "k1": 0.5,
    "k2": 2.5,
    "k3": 2.5,
    "tau1": 1.0 / 15.0,
    "tau2": 1.0 / 30.0,
    "p1": 10.0,
    "p2": 10.0,
    "c_theta1": 0.3,
    "c_theta2": 3.0,
    "kc1": 0.8,
    "kc2": 2.5,
    "uc": 10.0,
    "b_hat": 1.0,
    "x1_0": 0.3,
    "x2_0": 0.2,
    "u_0": 0.0,
    "yd_amp": 0.5,
    "yd_freq": 0.2,
    "d_amp": 0.0,
    "d_freq": 0.2,
    "d_phase": 0.0,
    "a1": 1.0,
    "a2": 1.0,
    "a3": 2.0,
}
PARAM_NAMES = tuple(CASE1_DEFAULTS)

# The plant's input gain b; Case 1 has b = 1 and no sweepable name for it (docs/design.md §5.1).
PLANT_B = 1.0
# Below this |r| use the series of atanh(r)/r (the atanh form, docs/design.md §7).
RHO_SERIES_BELOW = 1e-3
# Frozen projection: "on the sphere" means |theta| >= c (1 - 1e-9) (docs/design.md §1.9).
SPHERE_REL_TOL = 1e-9


def case1_params(batch: int, dtype=np.float64, seed: int | None = None) -> dict[str, np.ndarray]:
    """Case 1 default flat parameters, each a ``(batch,)`` array of ``dtype``.

    With ``seed``, ``k1, k2, k3, tau1, tau2`` are multiplied by factors uniform in
    ``[0.8, 1.2]`` and ``d_amp`` is drawn uniform in ``[-0.2, 0.2]``, all from
    ``numpy.random.default_rng(seed)`` (factors first, as one ``(5, batch)`` draw in
    that name order, then ``d_amp``).
    """
    params = {name: np.full(batch, value, dtype=dtype) for name, value in CASE1_DEFAULTS.items()}
    if seed is not None:
        rng = np.random.default_rng(seed)
        factors = rng.uniform(0.8, 1.2, size=(5, batch))
        for name, factor in zip(("k1", "k2", "k3", "tau1", "tau2"), factors, strict=True):
            params[name] = (params[name] * factor).astype(dtype)
        params["d_amp"] = rng.uniform(-0.2, 0.2, size=batch).astype(dtype)
    return params


# ---------------------------------------------------------------------------- pieces
#
# Internally a batch is held state-major, ``Y`` of shape ``(69, batch)``, so that each
# quantity is a contiguous row; the public functions take and return ``(batch, 69)``.


def _raised_cosine(x: np.ndarray, centres: np.ndarray, radius: float) -> np.ndarray:
    """Per-dimension factors xi(x; c, sigma) of eq. (6), shape ``(len(c),) + x.shape``."""
    d = x[None, :] - centres.astype(x.dtype)[:, None]
    xi = 0.5 + 0.5 * np.cos((math.pi / radius) * d)
    xi[np.abs(d) > radius] = 0.0
    return xi


def features1(x1: np.ndarray) -> np.ndarray:
    """NN1 features Phi_1(x1), shape ``(batch, 9)``."""
    return _raised_cosine(np.asarray(x1), NN1_CENTRES, NN1_RADIUS).T


def features2(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """NN2 features Phi_2(x1, x2), shape ``(batch, 55)``, ``phi[a*11 + b] = xi1[a] xi2[b]``."""
    return _features2(np.asarray(x1), np.asarray(x2)).T


def _features1(x1: np.ndarray) -> np.ndarray:
    return _raised_cosine(x1, NN1_CENTRES, NN1_RADIUS)


def _features2(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    xi1 = _raised_cosine(x1, NN2_X1_CENTRES, NN2_X1_RADIUS)
    xi2 = _raised_cosine(x2, NN2_X2_CENTRES, NN2_X2_RADIUS)
    return (xi1[:, None, :] * xi2[None, :, :]).reshape(-1, x1.shape[0])


def rho(z: np.ndarray, a: np.ndarray, k: np.ndarray) -> np.ndarray:
    """rho(z, a; k) = (k^2/s) atanh(r)/r, s = k^2 - a (a+z), r = z k / s (eqs. 13, 24)."""
    k2 = k * k
    s = k2 - a * (a + z)
    r = z * k / s
    small = np.abs(r) < RHO_SERIES_BELOW
    r_safe = np.where(small, 0.5, r)
    r2 = r * r
    series = 1.0 + r2 * (1.0 / 3.0 + r2 * (1.0 / 5.0 + r2 * (1.0 / 7.0)))
    ratio = np.where(small, series, np.arctanh(r_safe) / r_safe)
    return (k2 / s) * ratio


def barrier_gain(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    """beta = k^2 / (k^2 - x^2)."""
    k2 = k * k
    return k2 / (k2 - x * x)


def reference(t, p: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """yd and its analytic derivative."""
    w = p["yd_freq"]
    return p["yd_amp"] * np.sin(w * t), p["yd_amp"] * w * np.cos(w * t)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-sample dot product of two ``(m, batch)`` arrays."""
    return np.einsum("ib,ib->b", a, b)


def _controller(t, Y: np.ndarray, p: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Everything the closed loop needs at one state (unprojected weight rates)."""
    x1, x2, u = Y[IX1], Y[IX2], Y[IU]
    a1d, a2d = Y[IA1D], Y[IA2D]
    yd, yd_dot = reference(t, p)

    # Step 1, eq. (15).
    phi1 = _features1(x1)
    z1 = x1 - yd
    beta1 = barrier_gain(x1, p["kc1"])
    rho1 = rho(z1, yd, p["kc1"])
    fhat1 = _dot(Y[TH1], phi1)
    alpha1 = -fhat1 - p["k1"] * z1 - 0.5 * beta1 * z1 + yd_dot * rho1 / beta1
    a1d_dot = (alpha1 - a1d) / p["tau1"]  # eq. (16)

    # Step 2, eq. (26) (eq. (54)'s alpha_1d is alpha_1d', docs/design.md §2.3).
    phi2 = _features2(x1, x2)
    z2 = x2 - a1d
    beta2 = barrier_gain(x2, p["kc2"])
    rho2 = rho(z2, a1d, p["kc2"])
    fhat2 = _dot(Y[TH2], phi2)
    alpha2 = -fhat2 - p["k2"] * z2 - 0.5 * beta2 * z2 + a1d_dot * rho2 / beta2 - beta1 * z1 / beta2
    a2d_dot = (alpha2 - a2d) / p["tau2"]  # eq. (27)

    # Step 3: input as extended state v = b_hat u, bound vc = b_hat uc (eqs. 32-35).
    vc = p["b_hat"] * p["uc"]
    v = p["b_hat"] * u
    z3 = v - a2d
    beta3 = barrier_gain(v, vc)
    rho3 = rho(z3, a2d, vc)
    v_dot = -p["k3"] * z3 + a2d_dot * rho3 / beta3 - beta2 * z2 / beta3

    # Adaptive laws, eq. (38), before the projection (39).
    rate1 = phi1 * (p["p1"] * beta1 * z1)
    rate2 = phi2 * (p["p2"] * beta2 * z2)
    return {
        "z1": z1,
        "alpha1": alpha1,
        "alpha2": alpha2,
        "a1d_dot": a1d_dot,
        "a2d_dot": a2d_dot,
        "v_dot": v_dot,
        "rate1": rate1,
        "rate2": rate2,
    }


def _plant(t, Y: np.ndarray, p: dict[str, np.ndarray]):
    x1, x2, u = Y[IX1], Y[IX2], Y[IU]
    d = p["d_amp"] * np.sin(p["d_freq"] * t + p["d_phase"])
    x1_dot = p["a1"] * x1 * x1 + x2  # f1 = a1 x1^2
    x2_dot = p["a2"] * x1 * x2 + p["a3"] * x1 + PLANT_B * u + d  # f2 = a2 x1 x2 + a3 x1
    return x1_dot, x2_dot


def _on_sphere_outward(theta: np.ndarray, rate: np.ndarray, c: np.ndarray, rel_tol: float):
    """|theta| >= c (1 - rel_tol) and theta . rate > 0, per sample."""
    norm = np.sqrt(_dot(theta, theta))
    return (norm >= c * (1.0 - rel_tol)) & (_dot(theta, rate) > 0.0)


def _tangential(theta: np.ndarray, rate: np.ndarray, sliding: np.ndarray, out: np.ndarray):
    """Eq. (39) into ``out``: y - theta (theta . y) / |theta|^2 where ``sliding``, else y."""
    out[...] = rate
    if sliding.any():  # most steps have no sample on the sphere: skip the dot products
        idx = np.flatnonzero(sliding)
        th, r = theta[:, idx], rate[:, idx]
        out[:, idx] = r - th * (_dot(th, r) / _dot(th, th))


def _assemble(t, Y, p, ctl, mode) -> np.ndarray:
    x1_dot, x2_dot = _plant(t, Y, p)
    th1, th2 = Y[TH1], Y[TH2]
    if mode is None:  # literal pointwise (39): on (or past) the sphere and pointing out
        s1 = _on_sphere_outward(th1, ctl["rate1"], p["c_theta1"], 0.0)
        s2 = _on_sphere_outward(th2, ctl["rate2"], p["c_theta2"], 0.0)
    else:
        s1, s2 = mode[0], mode[1]
    dY = np.empty_like(Y)
    dY[IX1] = x1_dot
    dY[IX2] = x2_dot
    dY[IU] = ctl["v_dot"] / p["b_hat"]  # u' = v' / b_hat
    dY[IA1D] = ctl["a1d_dot"]
    dY[IA2D] = ctl["a2d_dot"]
    _tangential(th1, ctl["rate1"], s1, dY[TH1])
    _tangential(th2, ctl["rate2"], s2, dY[TH2])
    return dY


def _field(t, Y, p, mode) -> np.ndarray:
    return _assemble(t, Y, p, _controller(t, Y, p), mode)


def vector_field(t, y: np.ndarray, params: dict[str, np.ndarray], mode=None) -> np.ndarray:
    """Closed-loop derivative of ``y`` ``(batch, 69)``, same shape.

    ``mode``: boolean ``(batch, 2)``, True where network i slides on its sphere (the
    tangential projection is applied whatever the state), False for the plain rate; or
    ``None`` for the literal pointwise projection (39): tangential where
    ``|theta_i| >= c_theta_i`` and ``theta_i . y_i > 0``.
    """
    p = {name: np.asarray(value) for name, value in params.items()}
    Y = np.ascontiguousarray(np.asarray(y).T)
    m = None if mode is None else np.ascontiguousarray(np.asarray(mode, dtype=bool).T)
    return np.ascontiguousarray(_field(t, Y, p, m).T)


def _initial_state(p: dict[str, np.ndarray]) -> np.ndarray:
    x1 = np.asarray(p["x1_0"])
    dtype = x1.dtype
    Y = np.zeros((N_STATE, x1.shape[0]), dtype=dtype)
    Y[IX1] = x1
    Y[IX2] = p["x2_0"]
    Y[IU] = p["u_0"]
    t0 = dtype.type(0.0)
    # alpha_1(0) does not depend on alpha_1d; set alpha_1d(0) = alpha_1(0), then alpha_2(0)
    # (with alpha_1d'(0) = 0 now) does not depend on alpha_2d.
    Y[IA1D] = _controller(t0, Y, p)["alpha1"]
    Y[IA2D] = _controller(t0, Y, p)["alpha2"]
    return Y


def initial_state(params: dict[str, np.ndarray]) -> np.ndarray:
    """Initial state ``(batch, 69)``: theta = 0, filters at their targets (docs/design.md §1.10)."""
    p = {name: np.asarray(value) for name, value in params.items()}
    return np.ascontiguousarray(_initial_state(p).T)


def _rescale_onto_ball(Y: np.ndarray, p: dict[str, np.ndarray]) -> None:
    for sl, c in ((TH1, p["c_theta1"]), (TH2, p["c_theta2"])):
        th = Y[sl]
        norm = np.sqrt(_dot(th, th))
        over = norm > c
        if over.any():
            idx = np.flatnonzero(over)
            th[:, idx] *= c[idx] / norm[idx]


def _rk4_step(t: float, Y: np.ndarray, p: dict[str, np.ndarray], dt: float, projection: str):
    dtype = Y.dtype
    t = dtype.type(t)
    h = dtype.type(dt)
    half = dtype.type(0.5) * h
    if projection == "pointwise":
        k1 = _field(t, Y, p, None)
        k2 = _field(t + half, Y + half * k1, p, None)
        k3 = _field(t + half, Y + half * k2, p, None)
        k4 = _field(t + h, Y + h * k3, p, None)
        return Y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    # Frozen projection, docs/design.md §1.9: mode from the start state (stage 1's rates) ...
    ctl = _controller(t, Y, p)
    mode = (
        _on_sphere_outward(Y[TH1], ctl["rate1"], p["c_theta1"], SPHERE_REL_TOL),
        _on_sphere_outward(Y[TH2], ctl["rate2"], p["c_theta2"], SPHERE_REL_TOL),
    )
    # ... held through the four stages ...
    k1 = _assemble(t, Y, p, ctl, mode)
    k2 = _field(t + half, Y + half * k1, p, mode)
    k3 = _field(t + half, Y + half * k2, p, mode)
    k4 = _field(t + h, Y + h * k3, p, mode)
    Y_next = Y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    # ... then rescale onto the ball.
    _rescale_onto_ball(Y_next, p)
    return Y_next


def _check_projection(projection: str) -> None:
    if projection not in ("frozen", "pointwise"):
        raise ValueError(f"projection={projection!r}; allowed: 'frozen', 'pointwise'")


def rk4_step(
    t: float, y: np.ndarray, params: dict[str, np.ndarray], dt: float, projection: str = "frozen"
) -> np.ndarray:
    """One classic RK4 step of ``y`` ``(batch, 69)`` from ``t`` with the frozen projection.

    ``projection="pointwise"``: the literal (39) in every stage, no rescale (for
    cross-checks against the diffrax and scipy peers only).
    """
    _check_projection(projection)
    p = {name: np.asarray(value) for name, value in params.items()}
    Y = np.ascontiguousarray(np.asarray(y).T)
    return np.ascontiguousarray(_rk4_step(t, Y, p, dt, projection).T)


def rk4_rollout(
    params: dict[str, np.ndarray],
    dt: float,
    n_steps: int,
    settle_time: float = 15.0,
    projection: str = "frozen",
) -> dict[str, np.ndarray]:
    """Fixed-step RK4 rollout, frozen projection; no failure handling (NaNs just propagate).

    Returns ``y_final`` ``(batch, 69)``, ``z1_max`` (max |z1| over the step ends,
    t = 0 included), ``z1_tail_max`` (the same over step ends with t >= settle_time,
    NaN if there are none), ``theta1_ratio_max`` / ``theta2_ratio_max``
    (max |theta_i| / c_theta_i over the step ends).  Step n starts at ``t = n * dt``.
    ``projection="pointwise"`` swaps in the literal (39) (see ``rk4_step``).
    """
    _check_projection(projection)
    p = {name: np.asarray(value) for name, value in params.items()}
    Y = _initial_state(p)
    dtype = Y.dtype

    def z1_abs(t_float: float) -> np.ndarray:
        yd, _ = reference(dtype.type(t_float), p)
        return np.abs(Y[IX1] - yd)

    def theta_ratio(sl, c):
        return np.sqrt(_dot(Y[sl], Y[sl])) / c

    with np.errstate(all="ignore"):
        z1_max = z1_abs(0.0)
        z1_tail = z1_max.copy() if settle_time <= 0.0 else np.full_like(z1_max, -np.inf)
        r1 = theta_ratio(TH1, p["c_theta1"])
        r2 = theta_ratio(TH2, p["c_theta2"])
        for n in range(n_steps):
            Y = _rk4_step(n * dt, Y, p, dt, projection)
            t_end = (n + 1) * dt
            z1 = z1_abs(t_end)
            z1_max = np.maximum(z1_max, z1)
            if t_end >= settle_time:
                z1_tail = np.maximum(z1_tail, z1)
            r1 = np.maximum(r1, theta_ratio(TH1, p["c_theta1"]))
            r2 = np.maximum(r2, theta_ratio(TH2, p["c_theta2"]))
    z1_tail = np.where(z1_tail == -np.inf, np.nan, z1_tail).astype(dtype)
    return {
        "y_final": np.ascontiguousarray(Y.T),
        "z1_max": z1_max,
        "z1_tail_max": z1_tail,
        "theta1_ratio_max": r1,
        "theta2_ratio_max": r2,
    }
