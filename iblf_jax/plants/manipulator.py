"""The paper's Case 2 (Section 4.2): a single-link manipulator `M q'' + 0.5 m g l sin q = u`."""

from __future__ import annotations

import numpy as np

from iblf_jax.plants.base import Plant
from iblf_jax.rbf_grid import RBFNetwork


def _drift(x, p):
    import jax.numpy as jnp  # here, not above: the plant is read without JAX

    f1 = jnp.zeros_like(x[0])  # x1' = x2: f_1 = 0, known to the controller (no NN1)
    f2 = -(p["m"] * p["g"] * p["l"] / (2.0 * p["M"])) * jnp.sin(x[0])  # eq. (57)
    return jnp.stack([f1, f2])


def _input_gain(p):
    return 1.0 / p["M"]  # eq. (57) prints 2 x3 = u / M at M = 0.5


# The paper gives no NN2 parameters (docs/design.md §2.2): a 5 x 5 grid over the constraint box,
# radius 1.0 in each input, with p2 = 20 and c_theta2 = 15.
NN2 = RBFNetwork.grid([np.linspace(-1.0, 1.0, 5), np.linspace(-1.0, 1.0, 5)], [1.0, 1.0])

MANIPULATOR = Plant(
    name="manipulator",
    order=2,
    drift=_drift,
    input_gain=_input_gain,
    networks=(None, NN2),
    constants=(("M", 0.5), ("m", 1.0), ("l", 1.0), ("g", 9.8)),
    defaults=(
        ("k1", 0.5),
        ("k2", 2.5),
        ("k3", 2.5),
        ("tau1", 1 / 15),
        ("tau2", 1 / 45),
        ("p2", 20.0),
        ("c_theta2", 15.0),
        ("kc1", 1.0),
        ("kc2", 1.0),
        ("uc", 5.0),
        ("x1_0", 0.5),
        ("x2_0", 0.2),
        ("u_0", 0.0),
        ("yd_amp", 0.5),
        ("yd_freq", 0.2),
        ("d_amp", 0.0),
        ("d_freq", 0.2),
        ("d_phase", 0.0),
    ),
    positive_constants=("M",),
    description=(
        "Case 2 of the paper: single-link manipulator, f1 = 0 (known), "
        "f2 = -(m g l / 2M) sin x1, b = 1/M; NN2 5 x 5 over the box (docs/design.md §2.2)"
    ),
)
