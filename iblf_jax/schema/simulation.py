"""The `[simulation]` table: the static settings of a rollout (docs/design.md §5.2)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from iblf_jax.controllers import get_controller
from iblf_jax.errors import IblfError
from iblf_jax.params import CONTROLLERS, DTYPES, INTEGRATORS, PROJECTIONS
from iblf_jax.references import is_reference
from iblf_jax.schema.values import check_keys, choice, finite, integer


@dataclass(frozen=True)
class Simulation:
    """The `[simulation]` table: static settings of the rollout (docs/design.md §5.2)."""

    t_final: float = 40.0
    dt: float = 1e-3
    settle_time: float = 15.0
    dtype: str = "float64"
    projection: str = "frozen"
    record_dt: float | None = None  # simulate only; None: max(0.01 s, dt)
    audit: int = 32  # sweeps: samples re-run at dt / 2 in float64 (0: no audit)
    audit_tol: float = 1e-3  # relative difference of margins and tail errors that flags
    controller: str = "iblf"  # "iblf", "blf" or "quadratic" (docs/baselines.md)
    integrator: str = "rk4"  # "rk4" or "etd4" (exact filter decay, docs/design.md §3.6)


def controller_name(value: Any) -> str:
    """A registered variant, or a user's `"package.module:NAME"` (imported and checked now)."""
    if isinstance(value, str) and is_reference(value):
        get_controller(value)
        return value
    return choice("simulation.controller", value, CONTROLLERS)


def parse_simulation(table: Mapping) -> Simulation:
    check_keys(table, tuple(Simulation.__dataclass_fields__), "simulation.")
    d = Simulation()
    sim = Simulation(
        t_final=finite("simulation.t_final", table.get("t_final", d.t_final), positive=True),
        dt=finite("simulation.dt", table.get("dt", d.dt), positive=True),
        settle_time=finite(
            "simulation.settle_time", table.get("settle_time", d.settle_time), nonneg=True
        ),
        dtype=choice("simulation.dtype", table.get("dtype", d.dtype), DTYPES),
        projection=choice(
            "simulation.projection", table.get("projection", d.projection), PROJECTIONS
        ),
        record_dt=None
        if table.get("record_dt") is None
        else finite("simulation.record_dt", table["record_dt"], positive=True),
        audit=integer("simulation.audit", table.get("audit", d.audit), minimum=0),
        audit_tol=finite(
            "simulation.audit_tol", table.get("audit_tol", d.audit_tol), positive=True
        ),
        controller=controller_name(table.get("controller", d.controller)),
        integrator=choice(
            "simulation.integrator", table.get("integrator", d.integrator), INTEGRATORS
        ),
    )
    if sim.settle_time > sim.t_final:
        raise IblfError(
            f"simulation.settle_time = {sim.settle_time!r}: must be <= t_final = {sim.t_final!r}"
        )
    if sim.dt > sim.t_final:
        raise IblfError(f"simulation.dt = {sim.dt!r}: must be <= t_final = {sim.t_final!r}")
    if sim.record_dt is None:
        sim = replace(sim, record_dt=min(max(0.01, sim.dt), sim.t_final))
    if sim.record_dt < sim.dt:
        raise IblfError(f"simulation.record_dt = {sim.record_dt!r}: must be >= dt = {sim.dt!r}")
    if sim.record_dt > sim.t_final:
        raise IblfError(
            f"simulation.record_dt = {sim.record_dt!r}: must be <= t_final = {sim.t_final!r}"
        )
    n_steps = round(sim.t_final / sim.dt)
    if not math.isclose(n_steps * sim.dt, sim.t_final, rel_tol=1e-9):
        raise IblfError(
            f"simulation.t_final = {sim.t_final!r}: must be a whole number of steps dt = {sim.dt!r}"
        )
    return sim
