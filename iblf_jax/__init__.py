"""iblf-jax: IBLF backstepping neural control with state and input constraints.

Importing the package changes nothing in the process: no JAX import, no `jax.config`
change, no environment variable, no signal handler, no matplotlib backend. The names
below are imported when first used. Process settings (one XLA CPU device per core,
float64) are made by `setup()`, which the `iblf` command calls first and a notebook
may call before its first JAX computation (`iblf_jax/process.py`).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "compiled_simulate": "iblf_jax.integrate",
    "simulate": "iblf_jax.integrate",
    "simulate_recorded": "iblf_jax.integrate",
    "Spec": "iblf_jax.params",
    "as_params": "iblf_jax.params",
    "default_params": "iblf_jax.params",
    "param_names": "iblf_jax.params",
    "CASE1": "iblf_jax.plants",
    "MANIPULATOR": "iblf_jax.plants",
    "Plant": "iblf_jax.plants",
    "get_plant": "iblf_jax.plants",
    "register": "iblf_jax.plants",
    "RBFNetwork": "iblf_jax.rbf_grid",
    "setup": "iblf_jax.process",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    """The public names, imported on first use (PEP 562)."""
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'iblf_jax' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
