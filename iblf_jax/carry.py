"""The rollout's carry: the state, the failure status, the running metrics, and a
recorded trajectory sample; shared by the fixed-step rollout (`integrate`) and the
error-controlled one (`adaptive`), which both start from `initial_carry`."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from iblf_jax import metrics as mt
from iblf_jax.closed_loop import Outputs, State, initial_state
from iblf_jax.params import Params, Spec


class Status(NamedTuple):
    code: jnp.ndarray  # index into metrics.STATUSES
    var: jnp.ndarray  # index into metrics.fail_var_names, or -1
    t_fail: jnp.ndarray  # NaN while ok


class Carry(NamedTuple):
    """The scan carry: the state, the failure status and the running metrics."""

    y: State
    status: Status
    running: mt.Running


def initial_carry(p: Params, spec: Spec) -> Carry:
    """The carry at `t = 0`; a sample whose initial state is outside fails at `t = 0`."""
    plant, law = spec.plant, spec.law
    dtype = spec.jnp_dtype
    y0 = initial_state(p, plant, law)
    t0 = jnp.zeros((), dtype)
    code, var = mt.classify(*mt.violations(y0, p, plant, t=t0, law=law), plant.order)
    t_fail = jnp.where(code == mt.OK, jnp.nan, 0.0).astype(dtype)  # fails at t = 0
    return Carry(y0, Status(code, var, t_fail), mt.init_running(plant, dtype, law))


class Record(NamedTuple):
    """A recorded trajectory sample: time, state and the controller's outputs."""

    t: jnp.ndarray
    state: State
    out: Outputs
    alive: jnp.ndarray
