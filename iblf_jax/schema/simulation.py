"""The `[simulation]` table: the static settings of a rollout (docs/design.md §5.2)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from iblf_jax.controllers import get_controller
from iblf_jax.errors import IblfError
from iblf_jax.params import CONTROLLERS, DTYPES, INTEGRATORS, PROJECTIONS, Spec, check_graded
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
    coarse_dt: float | None = None  # a graded step: dt up to coarse_from, then coarse_dt
    coarse_from: float | None = None  # (docs/design.md §3.7); None: dt throughout
    # integrator = "tsit5" only (docs/design.md §3.9), None otherwise: written for it alone
    rtol: float | None = None
    atol: float | None = None
    max_steps: int | None = None

    @property
    def tolerances(self) -> dict:
        """`rtol`, `atol`, `max_steps` for `Spec` (the error-controlled step), else `{}`."""
        keys = ("rtol", "atol", "max_steps")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}

    @property
    def steps(self) -> str:
        """The step in words: `dt = 0.001`, or `dt = 0.00125 to 1 s, then 0.003125`."""
        if self.integrator == "tsit5":
            return f"tsit5, rtol = {self.rtol:g}, atol = {self.atol:g}, output every {self.dt:g}"
        if self.coarse_dt is None:
            return f"dt = {self.dt:g}"
        return f"dt = {self.dt:g} to {self.coarse_from:g} s, then {self.coarse_dt:g}"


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
        coarse_dt=_optional(table, "coarse_dt"),
        coarse_from=_optional(table, "coarse_from"),
        rtol=_optional(table, "rtol"),
        atol=_optional(table, "atol"),
        max_steps=None
        if table.get("max_steps") is None
        else integer("simulation.max_steps", table["max_steps"], minimum=1),
    )
    sim = _tolerances(sim)
    if sim.settle_time > sim.t_final:
        raise IblfError(
            f"simulation.settle_time = {sim.settle_time!r}: must be <= t_final = {sim.t_final!r}"
        )
    if sim.dt > sim.t_final:
        raise IblfError(f"simulation.dt = {sim.dt!r}: must be <= t_final = {sim.t_final!r}")
    if (sim.coarse_dt is None) != (sim.coarse_from is None):
        given, other = ("coarse_dt", "coarse_from") if sim.coarse_from is None else (
            "coarse_from", "coarse_dt")  # fmt: skip
        raise IblfError(f"simulation.{given} needs simulation.{other} too (a graded step, "
                        "docs/design.md §3.7)")  # fmt: skip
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
    if sim.coarse_dt is not None:
        check_graded(sim.t_final, sim.dt, sim.coarse_dt, sim.coarse_from)
    return sim


def _tolerances(sim: Simulation) -> Simulation:
    """`rtol`, `atol`, `max_steps` for the error-controlled step (its defaults where not
    given); refused for a fixed step, where they would mean nothing."""
    keys = ("rtol", "atol", "max_steps")
    if sim.integrator != "tsit5":
        given = [k for k in keys if getattr(sim, k) is not None]
        if given:
            raise IblfError(f"simulation.{given[0]} = {getattr(sim, given[0])!r}: applies to "
                            f"integrator = \"tsit5\" only, not {sim.integrator!r}")  # fmt: skip
        return sim
    if sim.projection != "located":
        raise IblfError(f"simulation.projection = {sim.projection!r}: integrator = \"tsit5\" "
                        "locates the switches itself, needs projection = \"located\"")  # fmt: skip
    if sim.coarse_dt is not None:
        raise IblfError("simulation.coarse_dt: integrator = \"tsit5\" chooses its own steps "
                        "(dt is its output grid)")  # fmt: skip
    spec_defaults = Spec.__dataclass_fields__
    return replace(sim, **{k: spec_defaults[k].default if getattr(sim, k) is None
                           else getattr(sim, k) for k in keys})  # fmt: skip


def _optional(table: Mapping, key: str) -> float | None:
    v = table.get(key)
    return None if v is None else finite(f"simulation.{key}", v, positive=True)
