"""Tsitouras' 5(4) embedded Runge-Kutta pair and its dense output (docs/design.md §3.9).

Ch. Tsitouras, "Runge-Kutta pairs of order 5(4) satisfying only the first column
simplifying assumption", Comput. Math. Appl. 62 (2011) 770-775: seven stages, the last
at the step's result (first same as last), a fifth-order solution, a fourth-order
embedded one for the error estimate, and a fourth-degree interpolant on the step.

`attempt` takes one step of the closed loop with every network's projection mode decided
at the step's start state and held through the stages (as the frozen RK4 step holds it,
docs/design.md §1.9); the error-controlled rollout finds the switches inside the step on
the interpolant and cuts the step there.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from iblf_jax import metrics as mt
from iblf_jax.closed_loop import State, vector_field
from iblf_jax.rk4 import first_bad, start_tol

# The tableau (the paper's Table 1). Row s of A gives stage s + 2; row 6 (stage 7) is B.
C = (0.0, 0.161, 0.327, 0.9, 0.9800255409045097, 1.0, 1.0)
A = (
    (0.161,),
    (-0.008480655492356989, 0.335480655492357),
    (2.897153057105493, -6.359448489975075, 4.3622954328695815),
    (5.325864828439257, -11.748883564062828, 7.4955393428898365, -0.09249506636175525),
    (5.86145544294642, -12.92096931784711, 8.159367898576159, -0.071584973281401,
     -0.028269050394068383),
    (0.09646076681806523, 0.01, 0.4798896504144996, 1.379008574103742, -3.290069515436081,
     2.324710524099774),
)  # fmt: skip
B = (*A[-1], 0.0)  # the fifth-order solution: stage 7 is the result (FSAL)
B_HAT = (0.09468075576583945, 0.009183565540343254, 0.4877705284247616, 1.234297566930479,
         -2.7077123499835256, 1.866628418170587, 1.0 / 66.0)  # fmt: skip
E = tuple(b - bh for b, bh in zip(B, B_HAT, strict=True))  # the error estimate's weights
ORDER = 5  # of the solution; the error estimate is of order 4 (its exponent: 1 / 5)


def _dense_weights() -> np.ndarray:
    """The interpolant's weights `b_i(s)` as polynomial coefficients, `(7, 5)`, lowest
    degree first: `y(t + s h) = y + h sum_i b_i(s) k_i` (the paper's section 3; each
    weight written as its leading coefficient times its factors in `s`)."""
    P = np.polynomial.polynomial
    factored = (
        (-1.0530884977290216, ((0.0, 1.0), (-1.3299890189751412, 1.0),
                               (0.7139816917074209, -1.4364028541716351, 1.0))),
        (0.1017, ((0.0, 0.0, 1.0), (1.2949852507374631, -2.1966568338249754, 1.0))),
        (2.490627285651252793, ((0.0, 0.0, 1.0), (1.57803468208092486, -2.38535645472061657,
                                                  1.0))),
        (-16.54810288924490272, ((0.0, 0.0, 1.0), (-1.21712927295533244, 1.0),
                                 (-0.61620406037800089, 1.0))),
        (47.37952196281928122, ((0.0, 0.0, 1.0), (-1.203071208372362603, 1.0),
                                (-0.658047292653547382, 1.0))),
        (-34.87065786149660974, ((0.0, 0.0, 1.0), (-1.2, 1.0), (-2.0 / 3.0, 1.0))),
        (2.5, ((0.0, 0.0, 1.0), (-1.0, 1.0), (-0.6, 1.0))),
    )  # fmt: skip
    rows = []
    for lead, factors in factored:
        poly = np.array([lead])
        for f in factors:
            poly = P.polymul(poly, f)
        rows.append(np.pad(poly, (0, 5 - len(poly))))
    return np.array(rows)


DENSE = _dense_weights()
DENSE_RATE = np.array([np.pad(np.polynomial.polynomial.polyder(r), (0, 1)) for r in DENSE])


class Attempt(NamedTuple):
    """One attempted step: what the controller, the events and the grid need of it."""

    y1: State  # the fifth-order result (weights not yet put back on their balls)
    error: State  # the embedded error estimate, per component
    ks: State  # the seven stage rates, stacked on a leading axis of 7
    out: object  # closed_loop.Outputs at the start state (its modes decided there)
    push: jnp.ndarray  # (7, networks): theta . (unprojected rate) at each stage state
    crossed: jnp.ndarray  # the flags of the first stage state outside the domain
    nonfinite: jnp.ndarray


def attempt(t, y: State, p, spec, h, release) -> Attempt:
    """One Tsit5 step of length `h` from `(t, y)`; the modes are decided at `y` (with the
    sphere tolerance of a frozen step's start, `release` forcing the interior mode of a
    network just released) and held through the stages; the domain is checked on every
    stage state, the result included (stage 7).

    Stages 2..7 are one `lax.scan` over the rows of the tableau, so that the vector
    field is compiled once, not seven times."""
    plant, law = spec.plant, spec.law
    dtype = y.x.dtype
    k1, out = vector_field(t, y, p, plant, sliding=None, tol=start_tol(spec), law=law,
                           release=release)  # fmt: skip
    a = np.zeros((6, 7))
    for s, row in enumerate(A):
        a[s, : len(row)] = row
    ks = jax.tree.map(lambda k: jnp.zeros((7, *k.shape), k.dtype).at[0].set(k), k1)
    m = len(plant.learned)
    push = jnp.zeros((7, m), dtype).at[0].set(jnp.stack(out.push) if m else jnp.zeros(0, dtype))

    def stage(carry, row):
        ks, push, flags, _ = carry
        coeffs, c, s = row
        y_stage = jax.tree.map(lambda a0, k: a0 + h * jnp.tensordot(coeffs, k, axes=1), y, ks)
        flags = first_bad(flags, mt.violations(y_stage, p, plant, t=t + c * h, law=law))
        k, out_s = vector_field(t + c * h, y_stage, p, plant, sliding=out.sliding, tol=0.0,
                                law=law)  # fmt: skip
        ks = jax.tree.map(lambda buf, v: buf.at[s].set(v), ks, k)
        if m:
            push = push.at[s].set(jnp.stack(out_s.push))
        return (ks, push, flags, y_stage), None

    rows = (jnp.asarray(a, dtype), jnp.asarray(C[1:], dtype), jnp.arange(1, 7))
    start = (ks, push, mt.no_violations(plant, law), y)
    (ks, push, flags, y1), _ = jax.lax.scan(stage, start, rows)
    error = jax.tree.map(lambda k: h * jnp.tensordot(jnp.asarray(E, dtype), k, axes=1), ks)
    return Attempt(y1, error, ks, out, push, *flags)


def _combine(weights, ks):
    """`sum_i weights[i] k_i` over the stacked stage rates, the weights traced."""
    return jax.tree.map(lambda k: jnp.tensordot(weights, k, axes=1), ks)


def _powers(s, dtype):
    return jnp.asarray(s, dtype) ** jnp.arange(5, dtype=dtype)


def dense(y: State, ks, h, s) -> State:
    """The interpolant at `t + s h` (`s` in [0, 1])."""
    dtype = y.x.dtype
    w = jnp.asarray(DENSE, dtype) @ _powers(s, dtype)
    return jax.tree.map(lambda a, d: a + h * d, y, _combine(w, ks))


def dense_rate(ks, s) -> State:
    """The interpolant's time derivative at `t + s h`."""
    dtype = ks.x.dtype
    return _combine(jnp.asarray(DENSE_RATE, dtype) @ _powers(s, dtype), ks)


def dense_theta(theta0, ks_theta, h, s):
    """One network's weights on the interpolant (the event search's cheap evaluation)."""
    w = jnp.asarray(DENSE, theta0.dtype) @ _powers(s, theta0.dtype)
    return theta0 + h * jnp.tensordot(w, ks_theta, axes=1)
