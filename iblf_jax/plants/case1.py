"""The paper's Case 1 (Section 4.1): a second-order academic plant, eqs. (48)-(50)."""

from __future__ import annotations

import numpy as np

from iblf_jax.plants.base import Plant
from iblf_jax.rbf_grid import RBFNetwork


def _drift(x, p):
    import jax.numpy as jnp  # here, not above: the plant is read without JAX

    x1, x2 = x[0], x[1]
    f1 = p["a1"] * x1 * x1  # eq. (48)
    f2 = p["a2"] * x1 * x2 + p["a3"] * x1  # eq. (49)
    return jnp.stack([f1, f2])


def _input_gain(p):
    return 1.0


# NN1: 9 centres -0.8 + 0.2 (s - 1), radius 0.4. The paper prints 2 (s - 1): a typo
# (docs/design.md §2.3). NN2: 5 x 11 grid, radii 0.6 and 0.7 (Section 4.1).
NN1 = RBFNetwork.grid([-0.8 + 0.2 * np.arange(9)], [0.4])
NN2 = RBFNetwork.grid([np.linspace(-0.8, 0.8, 5), np.linspace(-2.5, 2.5, 11)], [0.6, 0.7])

CASE1 = Plant(
    name="case1",
    order=2,
    drift=_drift,
    input_gain=_input_gain,
    networks=(NN1, NN2),
    constants=(("a1", 1.0), ("a2", 1.0), ("a3", 2.0)),
    defaults=(
        # Gains from the text (k = 0.5, 2.5, 2.5); eqs. (51), (53), (54) print 2, 0.4, 2.
        ("k1", 0.5),
        ("k2", 2.5),
        ("k3", 2.5),
        ("tau1", 1 / 15),
        ("tau2", 1 / 30),
        ("p1", 10.0),
        ("p2", 10.0),
        ("c_theta1", 0.3),
        ("c_theta2", 3.0),
        ("kc1", 0.8),
        ("kc2", 2.5),
        ("uc", 10.0),
        ("x1_0", 0.3),
        ("x2_0", 0.2),
        ("u_0", 0.0),
        ("yd_amp", 0.5),
        ("yd_freq", 0.2),
        ("d_amp", 0.0),
        ("d_freq", 0.2),
        ("d_phase", 0.0),
    ),
    description="Case 1 of the paper: f1 = a1 x1^2, f2 = a2 x1 x2 + a3 x1, b = 1",
)
