"""Sweepable parameters (a flat pytree of arrays) and the static spec of a rollout.

Every value a sweep may vary is an array leaf of a `dict[str, Array]` keyed by its flat,
1-based name (docs/design.md §5.1); all that fixes a shape or a loop length lives in `Spec`, a
frozen, hashable dataclass. A new parameter value never recompiles, nor does a new
`settle_time`, `t_final` (a uniform step, no record) or tsit5 tolerance alone: a
compiled rollout is built for `program_key(spec)` and takes those as traced arguments.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from iblf_jax.controllers import NAMES as CONTROLLERS
from iblf_jax.controllers import extra_defaults, extra_param_names, get_controller
from iblf_jax.errors import IblfError
from iblf_jax.plants.base import Plant
from iblf_jax.references import is_reference

if TYPE_CHECKING:
    import jax

Params = dict[str, "jax.Array"]

# "located": frozen, with the instant a network reaches its ball located inside the step
# (docs/design.md §1.9, iblf_jax/located.py).
PROJECTIONS = ("frozen", "pointwise", "located")
DTYPES = ("float32", "float64")
# "rk4": classic RK4 on every state; "etd4": the command filters' linear part integrated
# exactly, the rest classic RK4 (docs/design.md §3.6, iblf_jax/rk4.py); "tsit5": the
# error-controlled Tsitouras 5(4) pair, `dt` the output grid (docs/design.md §3.9,
# iblf_jax/adaptive.py).
INTEGRATORS = ("rk4", "etd4", "tsit5")
# How an RK4 step is computed, the same arithmetic either way up to rounding: "reference"
# (iblf_jax/rk4.py, explicit weight vectors: `iblf simulate`, the gradients) or "factored"
# (iblf_jax/rk4_factored.py, the weights in factored form: every batched command). Not a
# config key: `Config.spec` gives "factored", and a command that wants the reference step
# replaces it.
STEPS = ("reference", "factored")

# Fallbacks for a user-defined plant that does not give its own (the paper's cases do).
_GENERIC = {
    "k": 1.0, "tau": 0.05, "p": 10.0, "c_theta": 1.0, "kc": 1.0, "x_0": 0.0,
    "uc": 10.0, "u_0": 0.0, "yd_amp": 0.5, "yd_freq": 0.2,
    "d_amp": 0.0, "d_freq": 0.2, "d_phase": 0.0,
}  # fmt: skip


def param_names(plant: Plant, controller: str = "iblf") -> tuple[str, ...]:
    """The flat parameter names of a plant, in the canonical column order (docs/design.md §5.1).

    `p_i` and `c_theta_i` exist only for steps with a network (see `Plant.networks`).
    A controller variant's own parameters (`blf`: `kb1..kb{n+1}`) follow `uc, b_hat`;
    the IBLF (the default) has none.
    """
    n = plant.order
    names = [f"k{i}" for i in range(1, n + 2)]
    names += [f"tau{i}" for i in range(1, n + 1)]
    names += [f"p{i}" for i in plant.learned]
    names += [f"c_theta{i}" for i in plant.learned]
    names += [f"kc{i}" for i in range(1, n + 1)]
    names += ["uc", "b_hat"]
    names += extra_param_names(controller, n)
    names += [f"x{i}_0" for i in range(1, n + 1)]
    names += ["u_0", "yd_amp", "yd_freq", "d_amp", "d_freq", "d_phase"]
    names += [name for name, _ in plant.constants]
    if len(set(names)) < len(names):  # `model_checks.check_names` says which clash with what
        twice = next(name for name in names if names.count(name) > 1)
        raise IblfError(f"plant {plant.name!r} with controller {controller!r}: {twice!r} twice")
    return tuple(names)


def _generic_default(name: str) -> float:
    if name in _GENERIC:
        return _GENERIC[name]
    if name.startswith("x") and name.endswith("_0"):
        return _GENERIC["x_0"]
    stem = name.rstrip("0123456789")
    return _GENERIC[stem]


def default_params(plant: Plant, controller: str = "iblf") -> dict[str, float]:
    """The plant's nominal parameter values as Python floats, every name present.

    `b_hat` defaults to the plant's nominal input gain `b` (docs/design.md §1.2). A controller's own
    parameters default to what its module derives from the nominal values
    (`blf`: `docs/baselines.md`, rule (B6)).
    """
    given = dict(plant.defaults)
    values = dict(plant.constants)
    extra = extra_param_names(controller, plant.order)
    for name in param_names(plant):
        if name in values:
            continue
        if name == "b_hat":
            values[name] = given.get("b_hat", float(plant.input_gain(dict(plant.constants))))
        else:
            values[name] = float(given.get(name, _generic_default(name)))
    unknown = set(given) - set(param_names(plant))
    if unknown:
        raise IblfError(f"plant {plant.name!r}: defaults for unknown names {sorted(unknown)}")
    if extra:
        values.update(extra_defaults(controller, values, plant.order))
    return {name: float(values[name]) for name in param_names(plant, controller)}


@dataclass(frozen=True)
class Spec:
    """Everything static about a rollout: it decides shapes, loop lengths, the dtype."""

    plant: Plant
    dt: float = 1e-3
    n_steps: int = 40_000
    settle_steps: int = 15_000  # first step index counted in the tail (t >= settle_time)
    projection: str = "frozen"
    dtype: str = "float64"
    controller: str = "iblf"  # a variant of iblf_jax.controllers: a different compile
    integrator: str = "rk4"  # one of INTEGRATORS: a different compile
    step: str = "reference"  # one of STEPS: a different compile
    # A graded step (docs/design.md §3.7): `dt` for steps 0 .. coarse_start - 1, then
    # `coarse_dt` to `t_final`; None: `dt` throughout.
    coarse_dt: float | None = None
    coarse_start: int = 0
    weight: float = 1.0  # a step's share in the step-count averages (rms), in steps of dt
    joined_at: int = 0  # a coarse piece's first step, which follows a step of dt / weight
    # integrator = "tsit5" (docs/design.md §3.9): the tolerances and the most steps
    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = 200_000

    def __post_init__(self) -> None:
        if is_reference(self.controller):
            get_controller(self.controller)  # imported and checked against the interface
        elif self.controller not in CONTROLLERS:
            raise IblfError(f"controller = {self.controller!r}; allowed: {CONTROLLERS}")
        if self.projection not in PROJECTIONS:
            raise IblfError(f"projection = {self.projection!r}; allowed: {PROJECTIONS}")
        if self.integrator not in INTEGRATORS:
            raise IblfError(f"integrator = {self.integrator!r}; allowed: {INTEGRATORS}")
        if self.step not in STEPS:
            raise IblfError(f"step = {self.step!r}; allowed: {STEPS}")
        if self.dtype not in DTYPES:
            raise IblfError(f"dtype = {self.dtype!r}; allowed: {DTYPES}")
        if not self.dt > 0 or self.n_steps < 1:
            raise IblfError(f"need dt > 0 and n_steps >= 1, got {self.dt}, {self.n_steps}")
        if self.coarse_dt is not None:
            check_graded(self.t_final, self.dt, self.coarse_dt, self.coarse_start * self.dt)
        if self.integrator == "tsit5":
            check_adaptive(self)

    @classmethod
    def from_times(cls, plant: Plant, t_final: float, dt: float, settle_time: float,
                   coarse_dt: float | None = None, coarse_from: float | None = None,
                   **kw):  # fmt: skip
        """Step counts from times; `t_final / dt` must be a whole number of steps. With
        `coarse_dt` and `coarse_from`, the step is `dt` up to `coarse_from`, then
        `coarse_dt` (`check_graded` says which grids fit)."""
        n_steps = whole_steps(t_final, dt, f"simulation.t_final = {t_final}", f"dt = {dt}")
        settle_steps = math.ceil(settle_time / dt - 1e-9)
        if coarse_dt is not None:
            check_graded(t_final, dt, coarse_dt, coarse_from)
            kw.update(coarse_dt=coarse_dt, coarse_start=round(coarse_from / dt))
        return cls(plant, dt=dt, n_steps=n_steps, settle_steps=settle_steps, **kw)

    def phases(self) -> tuple[tuple[Spec, int, int], ...]:
        """The rollout as pieces of one step size each, `(spec, first step, steps)`: the
        whole run for a uniform step; for a graded one the `dt` steps up to `coarse_from`,
        then the `coarse_dt` steps to `t_final`, numbered on their own grid (step `k`
        ends at `(k + 1) coarse_dt`), so that every piece is a uniform spec."""
        if self.coarse_dt is None:
            return ((self, 0, self.n_steps),)
        fine = replace(self, coarse_dt=None, coarse_start=0)
        n = round(self.t_final / self.coarse_dt)
        start = round(self.coarse_start * self.dt / self.coarse_dt)
        settle = math.ceil(self.settle_steps * self.dt / self.coarse_dt - 1e-9)
        coarse = replace(fine, dt=self.coarse_dt, n_steps=n, settle_steps=settle,
                         weight=self.coarse_dt / self.dt, joined_at=start)  # fmt: skip
        return ((fine, 0, self.coarse_start), (coarse, start, n - start))

    @property
    def steps_total(self) -> int:
        """Steps of one rollout (`n_steps` for a uniform step)."""
        return sum(length for _, _, length in self.phases())

    @property
    def dt_max(self) -> float:
        """The largest step: how far apart two instants a rollout can tell may be."""
        return self.dt if self.coarse_dt is None else max(self.dt, self.coarse_dt)

    @property
    def t_final(self) -> float:
        return self.n_steps * self.dt

    @property
    def jnp_dtype(self):
        """The rollout's dtype; float64 is refused while JAX's 64-bit mode is off."""
        from iblf_jax.process import require_x64

        require_x64(self.dtype)
        return np.dtype(self.dtype)

    @property
    def param_names(self) -> tuple[str, ...]:
        """The flat parameter names of this rollout: the plant's and the controller's."""
        return param_names(self.plant, self.controller)

    @property
    def law(self):
        """The controller variant's module (`iblf_jax.controllers`)."""
        return get_controller(self.controller)


# Settings a compiled rollout takes as traced arguments instead of constants: the step
# `settle_time` starts the tail at, the horizon's step count (a uniform step: the loop
# runs to a traced bound), and the error-controlled step's tolerances and step cap.
# (`dt` stays a constant: traced, XLA folds the step's constants otherwise, and rows
# move by an ulp.) Specs that differ only in them share one program
# (`program_key`).
ADAPTIVE = ("rtol", "atol", "max_steps")  # read by integrator = "tsit5" only
TRACED = ("settle_steps", "n_steps", *ADAPTIVE)
_PLACEHOLDER = {"settle_steps": 0, "n_steps": 1, "rtol": 1.0, "atol": 1.0, "max_steps": 1}


def program_key(spec: Spec, horizon: bool = True) -> tuple[Spec, dict]:
    """`(key, traced)`: the spec a compiled rollout is built for, and the values of the
    `TRACED` settings it is given as an argument (`with_traced` puts them back while
    tracing). The key holds placeholders for them, so that specs that differ only in
    them share one program:

    - `settle_steps`, always but for a graded step (its coarse piece's settle step is
      derived from the fine one's when the pieces are built);
    - with `horizon` (a program without a record, whose length fixes no shape, and
      that is not differentiated: reverse mode needs a loop of known length), for a
      uniform step `n_steps`;
    - for `integrator = "tsit5"`, `rtol`, `atol` and `max_steps` (a fixed step reads
      none of the three: there they are set to the placeholders and not traced)."""
    names = []
    if spec.coarse_dt is None:
        names.append("settle_steps")
        if horizon:
            names.append("n_steps")
    if spec.integrator == "tsit5":
        names += ADAPTIVE
    fixed = {} if spec.integrator == "tsit5" else {n: _PLACEHOLDER[n] for n in ADAPTIVE}
    key = replace(spec, **fixed, **{n: _PLACEHOLDER[n] for n in names})
    return key, {n: getattr(spec, n) for n in names}


def with_traced(key: Spec, traced: dict) -> Spec:
    """The spec a program of `program_key` traces: `key` with its `TRACED` settings
    (traced scalars) put back, without `Spec`'s checks (they ran on the spec itself)."""
    spec = copy.copy(key)
    for name, value in traced.items():
        object.__setattr__(spec, name, value)
    return spec


def check_adaptive(spec: Spec) -> None:
    """The settings the error-controlled step needs (docs/design.md §3.9)."""
    if spec.projection != "located":
        raise IblfError(f"simulation.integrator = 'tsit5' locates the switches itself: "
                        f"needs projection = 'located', got {spec.projection!r}")  # fmt: skip
    if spec.coarse_dt is not None:
        raise IblfError("simulation.integrator = 'tsit5' chooses its own steps: leave out "
                        "simulation.coarse_dt")  # fmt: skip
    if not (spec.rtol > 0 and spec.atol > 0 and spec.max_steps >= 1):
        raise IblfError(f"simulation.rtol, atol = {spec.rtol!r}, {spec.atol!r}: must be > 0; "
                        f"max_steps = {spec.max_steps!r}: must be >= 1")  # fmt: skip


def whole_steps(t: float, dt: float, what: str, of: str) -> int:
    """`t / dt` as a whole number of steps (>= 1), or a one-line error naming `what`."""
    n = round(t / dt)
    if n < 1 or not math.isclose(n * dt, t, rel_tol=1e-9, abs_tol=0.0):
        raise IblfError(f"{what} is not a whole number of steps of {of}")
    return n


def check_graded(t_final: float, dt: float, coarse_dt: float, coarse_from: float | None):
    """A graded step's grids fit: `dt < coarse_dt`, `0 < coarse_from < t_final`, and
    `coarse_from` whole steps of both, `t_final` whole steps of `coarse_dt`."""
    if coarse_from is None:
        raise IblfError("simulation.coarse_dt needs simulation.coarse_from (when it starts)")
    if not coarse_dt > dt:
        raise IblfError(f"simulation.coarse_dt = {coarse_dt!r}: must be > dt = {dt!r}")
    if not 0 < coarse_from < t_final:
        raise IblfError(
            f"simulation.coarse_from = {coarse_from!r}: must be in (0, t_final = {t_final!r})"
        )
    whole_steps(coarse_from, dt, f"simulation.coarse_from = {coarse_from!r}", f"dt = {dt!r}")
    whole_steps(coarse_from, coarse_dt, f"simulation.coarse_from = {coarse_from!r}",
                f"coarse_dt = {coarse_dt!r}")  # fmt: skip
    whole_steps(t_final, coarse_dt, f"simulation.t_final = {t_final!r}",
                f"coarse_dt = {coarse_dt!r}")  # fmt: skip


def as_params(values: Mapping[str, float | np.ndarray], spec: Spec) -> Params:
    """Cast a mapping of flat names to arrays of the spec's dtype; every name required."""
    names = spec.param_names
    missing = [n for n in names if n not in values]
    extra = [n for n in values if n not in names]
    if missing or extra:
        raise IblfError(f"parameters: missing {missing}, unknown {extra}")
    import jax.numpy as jnp  # here: a config is read without JAX (iblf_jax.config)

    return {n: jnp.asarray(values[n], dtype=spec.jnp_dtype) for n in names}
