"""Peer: one Case 1 sample through ``scipy.integrate.solve_ivp``.

Uses the NumPy peer's vector field (``case1_numpy.vector_field``, batch of one) with the
LITERAL pointwise projection (39) (``mode=None``): an adaptive solver meets the
projection's discontinuity as it comes, by shrinking its steps.  Independent of
``iblf_jax``.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from .case1_numpy import IX1, N_STATE, PARAM_NAMES, initial_state, reference, vector_field


def solve_one(
    params_row: dict[str, float],
    t_final: float,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    method: str = "DOP853",
    z1_dt: float | None = None,
) -> dict:
    """Integrate one sample from 0 to ``t_final`` (float64).

    ``params_row`` maps every flat Case 1 name to a float.  Returns ``y_final`` ``(69,)``,
    ``z1_max`` (max |z1| over the solver's accepted steps, t = 0 included, and, when
    ``z1_dt`` is given, also over the dense output on the grid ``0, z1_dt, 2 z1_dt, ...``),
    ``nfev``, ``n_steps`` (accepted steps), ``status`` and ``message`` (solve_ivp's),
    and ``sol`` (the ``OdeSolution`` dense output).
    """
    missing = [name for name in PARAM_NAMES if name not in params_row]
    if missing:
        raise ValueError(f"params_row lacks {missing}; needs all of {list(PARAM_NAMES)}")
    p = {name: np.array([float(params_row[name])], dtype=np.float64) for name in PARAM_NAMES}
    y0 = initial_state(p)[0]

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        return vector_field(t, y.reshape(1, N_STATE), p, None)[0]

    with np.errstate(all="ignore"):
        sol = solve_ivp(
            rhs,
            (0.0, float(t_final)),
            y0,
            method=method,
            rtol=rtol,
            atol=atol,
            dense_output=True,
        )
        amp, freq = p["yd_amp"][0], p["yd_freq"][0]
        z1 = np.abs(sol.y[IX1] - amp * np.sin(freq * sol.t))
        z1_max = float(np.max(z1))
        if z1_dt is not None and sol.sol is not None:
            n = int(np.floor(sol.t[-1] / z1_dt + 1e-9))
            tg = z1_dt * np.arange(n + 1)
            yd, _ = reference(tg, {"yd_amp": amp, "yd_freq": freq})
            z1_max = max(z1_max, float(np.max(np.abs(sol.sol(tg)[IX1] - yd))))
    return {
        "y_final": sol.y[:, -1].copy(),
        "t_end": float(sol.t[-1]),
        "z1_max": z1_max,
        "nfev": int(sol.nfev),
        "n_steps": len(sol.t) - 1,
        "status": int(sol.status),
        "message": sol.message,
        "sol": sol.sol,
    }
