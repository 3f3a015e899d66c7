"""iblf-jax: IBLF backstepping neural control with state and input constraints.

Importing the package enables float64 in JAX (`jax_enable_x64`): every array the package
builds is cast to the dtype of its config, so float32 runs stay float32.
"""

import jax

jax.config.update("jax_enable_x64", True)

from iblf_jax.integrate import compiled_simulate, simulate, simulate_recorded  # noqa: E402
from iblf_jax.params import Spec, as_params, default_params, param_names  # noqa: E402
from iblf_jax.plants import CASE1, MANIPULATOR, Plant, get_plant, register  # noqa: E402
from iblf_jax.rbf import RBFNetwork  # noqa: E402

__all__ = [
    "CASE1",
    "MANIPULATOR",
    "Plant",
    "RBFNetwork",
    "Spec",
    "as_params",
    "compiled_simulate",
    "default_params",
    "get_plant",
    "param_names",
    "register",
    "simulate",
    "simulate_recorded",
]
