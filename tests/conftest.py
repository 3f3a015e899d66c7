"""Shared helpers for the numerics tests.

The test process is set up as the `iblf` command sets up its own (`iblf_jax.setup()`,
before JAX starts: one XLA CPU device per core, float64 on), as diffrax's tests enable
x64 in their conftest; importing the package itself changes nothing
(`tests/test_process.py`). float32 runs ask for it through `Spec.dtype`. Horizons are
short by default; anything over about 10 s is marked `slow`.
"""

from __future__ import annotations

from typing import NamedTuple

import iblf_jax as ib

ib.setup()  # before the first JAX computation of the session

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


class Run(NamedTuple):
    """One rollout: its spec, the parameter values used, metrics and the record."""

    spec: ib.Spec
    values: dict[str, float]
    metrics: dict[str, np.ndarray]  # numpy scalars, dtype kept
    rec: object  # `Record` with numpy leaves (None when not recorded)


def run_case(
    plant,
    *,
    t_final: float,
    dt: float = 1e-3,
    settle_time: float = 0.0,
    record_every: int | None = None,
    projection: str = "frozen",
    dtype: str = "float64",
    **overrides: float,
) -> Run:
    """Roll out `plant` with its default parameters updated by `overrides`.

    Uses the cached, jitted `compiled_simulate`, so tests that share a spec compile once.
    """
    spec = ib.Spec.from_times(plant, t_final, dt, settle_time, projection=projection, dtype=dtype)
    values = ib.default_params(plant)
    unknown = set(overrides) - set(values)
    assert not unknown, f"unknown parameter names {unknown}"
    values.update(overrides)
    p = ib.as_params(values, spec)
    if record_every is None:
        metrics, rec = ib.compiled_simulate(spec)(p), None
    else:
        metrics, rec = ib.compiled_simulate(spec, record_every=record_every)(p)
        rec = jax.tree.map(np.asarray, rec)
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    return Run(spec, values, metrics, rec)


@pytest.fixture(scope="session")
def simulate_case():
    """The `run_case` helper as a fixture."""
    return run_case
