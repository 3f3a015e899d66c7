"""The BLF's bounds on its errors, each crossed on its own, with `b_hat != 1`.

`blf.error_margins` is `kb_i - |z_i|` for `z_1 = x_1 - yd`, `z_i = x_i - alpha_{i-1,d}`
and, for the input step, `z_{n+1} = b_hat u - alpha_{n,d}` against `b_hat kb_{n+1}`,
reported in units of u (divided by `b_hat`): docs/baselines.md (B1), (B6). The ground
truth is that formula in numpy, at states built to sit inside every bound but one; with
`b_hat = 1` a law that forgot `b_hat` could not be told apart, so `b_hat = 2.5` here.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from iblf_jax.closed_loop import State
from iblf_jax.controllers import blf

B_HAT = 2.5
P = {"kb1": 0.3, "kb2": 0.8, "kb3": 4.0, "b_hat": B_HAT, "yd_amp": 0.2, "yd_freq": 1.5}


def expected(t, x, u, alpha_d):
    yd = P["yd_amp"] * math.sin(P["yd_freq"] * t)
    z = np.array([x[0] - yd, x[1] - alpha_d[0], B_HAT * u - alpha_d[1]])
    bounds = np.array([P["kb1"], P["kb2"], B_HAT * P["kb3"]])
    return (bounds - np.abs(z)) * np.array([1.0, 1.0, 1.0 / B_HAT])


def state_at(t, z, alpha_d):
    """The state whose errors are `z` (z_3 in units of v = b_hat u)."""
    yd = P["yd_amp"] * math.sin(P["yd_freq"] * t)
    x = np.array([z[0] + yd, z[1] + alpha_d[0]])
    u = (z[2] + alpha_d[1]) / B_HAT
    return x, u


@pytest.mark.parametrize("crossed", [None, 0, 1, 2])
def test_blf_error_margins_cross_each_bound_alone(crossed):
    rng = np.random.default_rng(7 + (crossed or 0))
    p = {k: jnp.asarray(v) for k, v in P.items()}
    bounds = np.array([P["kb1"], P["kb2"], B_HAT * P["kb3"]])
    for _ in range(20):
        t = rng.uniform(0.0, 10.0)
        alpha_d = rng.uniform(-3.0, 3.0, 2)
        z = rng.uniform(-0.95, 0.95, 3) * bounds  # inside every bound
        if crossed is not None:
            z[crossed] = rng.choice([-1, 1]) * rng.uniform(1.05, 1.5) * bounds[crossed]
        x, u = state_at(t, z, alpha_d)
        state = State(jnp.asarray(x), jnp.asarray(u), jnp.asarray(alpha_d), ())
        got = np.asarray(blf.error_margins(jnp.asarray(t), state, p))
        want = expected(t, x, u, alpha_d)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        assert [i for i in range(3) if got[i] <= 0] == ([] if crossed is None else [crossed])
