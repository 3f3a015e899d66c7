"""Configs: TOML files parsed into frozen dataclasses, with `--set` overrides (docs/design.md §5).

Every rule raises an `IblfError` at load time that names the key, the value and what is
allowed; nothing is written before a config has passed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from iblf_jax.columns import metric_names
from iblf_jax.designs.sampling import check_design
from iblf_jax.designs.vary import Choice, Range, VarySpec
from iblf_jax.errors import IblfError
from iblf_jax.params import CONTROLLERS, Spec, default_params, param_names
from iblf_jax.plants import BUILTIN, Plant, get_plant
from iblf_jax.references import is_reference
from iblf_jax.schema.execution import Execution, parse_execution
from iblf_jax.schema.expect import Expect, parse_expect
from iblf_jax.schema.probability import (
    Probability,
    normal_items,
    parse_probability,
    probability_items,
)
from iblf_jax.schema.raw import (
    apply_overrides,
    check_top,
    parse_override,
    read_toml,
    table,
)
from iblf_jax.schema.search import Search, check_box, parse_search, search_items
from iblf_jax.schema.sensitivity import SENSITIVITY_OUTPUTS, Sensitivity, parse_sensitivity
from iblf_jax.schema.simulation import Simulation, controller_name, parse_simulation
from iblf_jax.schema.sweep import STATIC_KEYS, Sweep, parse_sweep
from iblf_jax.schema.values import finite, integer

__all__ = [
    "SENSITIVITY_OUTPUTS", "STATIC_KEYS", "Config", "Execution", "Sensitivity", "Simulation",
    "Sweep", "apply_overrides", "load_config", "parse_config", "parse_override", "to_toml",
    "with_samples",
]  # fmt: skip


# Names no parameter may have: a static setting ([params] refuses it, so the written
# config.toml would not load back) and the top-level keys (`--set name=...` sets those).
_RESERVED = {
    **{key: "a static setting, which [params] and [sweep.vary] refuse" for key in STATIC_KEYS},
    "name": "the config's name (--set name=... sets that)",
    "plant": "the config's plant (--set plant=... sets that)",
}


@dataclass(frozen=True)
class Config:
    """A resolved config: every parameter present, every setting validated."""

    name: str
    plant: str
    params: Mapping[str, float]
    simulation: Simulation = Simulation()  # noqa: RUF009 (frozen: one shared default is safe)
    sweep: Sweep | None = None
    sensitivity: Sensitivity | None = None
    execution: Execution = Execution()  # noqa: RUF009 (frozen, likewise)
    search: Search | None = None  # `iblf search` (iblf_jax/schema/search.py)
    probability: Probability | None = None  # `iblf probability` (iblf_jax/probability/)
    # `iblf check` (iblf_jax/schema/expect.py): a judgement of the results, never written
    # into config.toml (adding a rule changes no fingerprint)
    expect: Expect | None = None

    @property
    def plant_model(self) -> Plant:
        return get_plant(self.plant)

    def spec(self) -> Spec:
        s = self.simulation
        return Spec.from_times(
            self.plant_model, s.t_final, s.dt, s.settle_time,
            projection=s.projection, dtype=s.dtype, controller=s.controller,
            integrator=s.integrator, step="factored", coarse_dt=s.coarse_dt,
            coarse_from=s.coarse_from, **s.tolerances,
        )  # fmt: skip

    @property
    def param_names(self) -> tuple[str, ...]:
        """The flat parameter names (result columns) of this config's plant and controller."""
        return param_names(self.plant_model, self.simulation.controller)

    @property
    def record_every(self) -> int:
        return max(1, round(self.simulation.record_dt / self.simulation.dt))


# ---------------------------------------------------------------- value rules (docs/design.md §5.3)


def _rule(name: str, plant: Plant) -> tuple[str, float] | None:
    """`(">", 0)` for a positive parameter, `(">=", 0)` for a non-negative one."""
    stem = name.rstrip("0123456789")
    if stem in ("tau", "p", "c_theta", "kc", "kb") or name in ("uc", "b_hat"):
        return (">", 0.0)
    if stem == "k" or name in ("yd_freq", "d_freq"):
        return (">=", 0.0)
    if name in plant.positive_constants:
        return (">", 0.0)
    return None


def _check_sign(key: str, name: str, value: float, plant: Plant) -> None:
    rule = _rule(name, plant)
    if rule is None:
        return
    op, bound = rule
    ok = value > bound if op == ">" else value >= bound
    if not ok:
        raise IblfError(f"{key} = {value!r}: {name} must be {op} {bound:g}")


def _bounded_pairs(plant: Plant) -> list[tuple[str, str]]:
    """`(value, bound)` pairs with `|value| < bound`: initial states, `yd_amp`."""
    n = plant.order
    pairs = [(f"x{i}_0", f"kc{i}") for i in range(1, n + 1)]
    return [*pairs, ("u_0", "uc"), ("yd_amp", "kc1")]


def _extremes(spec: VarySpec) -> list[float]:
    return [spec.low, spec.high] if isinstance(spec, Range) else list(spec.values)


def _check_values(params: Mapping[str, float], vary: Mapping[str, VarySpec], plant) -> None:
    # Every value that is simulated passes the same rules: the [params] values (what
    # `iblf simulate` runs, varied or not) and every value a sweep may draw.
    for name, value in params.items():
        _check_sign(f"params.{name}", name, value, plant)
    for name, bound in _bounded_pairs(plant):
        if not abs(params[name]) < params[bound]:
            what = "the reference amplitude" if name == "yd_amp" else "the initial state"
            raise IblfError(
                f"params.{name} = {params[name]!r}: {what} must satisfy "
                f"|{name}| < {bound} = {params[bound]:g}"
            )
    for name, spec in vary.items():
        for v in _extremes(spec):
            _check_sign(f"sweep.vary.{name}", name, v, plant)
    for name, bound in _bounded_pairs(plant):
        if bound in vary and name != "yd_amp":
            continue  # a sample whose initial state is outside fails at t = 0 (docs/design.md §3.4)
        # yd_amp has no runtime check (rho_1 needs |yd| < kc1): its worst case must hold.
        limit = min(_extremes(vary[bound])) if bound in vary else params[bound]
        values = _extremes(vary[name]) if name in vary else [params[name]]
        key = f"sweep.vary.{name}" if name in vary else f"params.{name}"
        worst = max(values, key=abs)
        if not abs(worst) < limit:
            what = "the reference amplitude" if name == "yd_amp" else "the initial state"
            of = f"the smallest {bound} of sweep.vary.{bound}" if bound in vary else bound
            raise IblfError(f"{key} = {worst!r}: {what} must satisfy |{name}| < {of} = {limit:g}")


# ---------------------------------------------------------------- parsing


def _check_model(plant: Plant, controller: str, dtype: str) -> None:
    """`model_checks.check_model` of a user's plant or controller (it imports JAX to trace
    their functions). A built-in plant with a built-in controller passes it by
    construction (`tests/test_user_models.py` checks every pair), so a config of theirs
    is read without JAX: the `iblf` command refuses it before loading JAX."""
    if BUILTIN.get(plant.name) is plant and controller in CONTROLLERS:
        return
    from iblf_jax.model_checks import check_model

    check_model(plant, controller, dtype, _RESERVED)


def _owner_hint(name: str, plant: Plant, controller: str) -> str:
    """`" (it belongs to simulation.controller = 'blf')"` for another controller's parameter."""
    owners = [c for c in CONTROLLERS if c != controller and name in param_names(plant, c)]
    if not owners:
        return ""
    return f" (it belongs to simulation.controller = {' or '.join(map(repr, owners))})"


def _check_vary_names(raw: Mapping, plant: Plant, controller: str, allowed) -> None:
    """A varied name of another controller, named with its owner (before the generic check)."""
    vary = raw.get("sweep", {}).get("vary", {}) if isinstance(raw.get("sweep"), Mapping) else {}
    for name in vary if isinstance(vary, Mapping) else ():
        if name not in allowed and (hint := _owner_hint(name, plant, controller)):
            raise IblfError(
                f"sweep.vary.{name} is not a parameter of plant {plant.name!r} with "
                f"simulation.controller = {controller!r}{hint}"
            )


def parse_config(raw: Mapping, overrides: Sequence[str] = ()) -> Config:
    """Validate a raw TOML dict (plus overrides) into a `Config`."""
    raw = apply_overrides(raw, overrides)
    check_top(raw)
    plant = get_plant(raw["plant"])
    sim_table = table(raw, "simulation")
    controller = controller_name(sim_table.get("controller", "iblf"))  # first: it decides the
    # parameter names
    simulation = parse_simulation(sim_table)
    _check_model(plant, controller, simulation.dtype)  # before any default is computed
    allowed = param_names(plant, controller)
    given = table(raw, "params")
    params = default_params(plant, controller)
    for key, value in given.items():
        if key in STATIC_KEYS:
            raise IblfError(
                f"params.{key} is a static setting; put it under [simulation] or [sweep]"
            )
        if key not in allowed:
            raise IblfError(
                f"params.{key} is not a parameter of plant {plant.name!r} with "
                f"simulation.controller = {controller!r}{_owner_hint(key, plant, controller)}"
                "; allowed: " + ", ".join(allowed)
            )
        params[key] = finite(f"params.{key}", value)
    _check_vary_names(raw, plant, controller, allowed)
    sweep = parse_sweep(table(raw, "sweep"), allowed) if "sweep" in raw else None
    _check_values(params, sweep.vary if sweep else {}, plant)
    sens = parse_sensitivity(table(raw, "sensitivity")) if "sensitivity" in raw else None
    execution = parse_execution(table(raw, "execution"))
    if sweep is not None and sweep.drop_failed and simulation.integrator == "tsit5":
        raise IblfError(
            'sweep.drop_failed = true with simulation.integrator = "tsit5": its batches '
            "already drop every finished sample (a refilled pool of lanes); leave out drop_failed"
        )
    if sweep is not None and sweep.drop_failed and simulation.coarse_dt is not None:
        raise IblfError(
            "sweep.drop_failed = true segments a rollout of one step size; "
            "leave out simulation.coarse_dt (a graded step) or drop_failed"
        )
    search = None
    if "search" in raw:
        search = parse_search(raw["search"], metric_names(plant, controller))
        if "gradient" in search.methods and simulation.coarse_dt is not None:
            raise IblfError(
                "search.methods: 'gradient' differentiates a rollout of one step size; "
                "leave out simulation.coarse_dt (a graded step) for it"
            )
        if "gradient" in search.methods and simulation.integrator == "tsit5":
            raise IblfError(
                "search.methods: 'gradient' with simulation.integrator = \"tsit5\": the "
                "error-controlled rollout's gradients are not checked against finite "
                "differences; use a fixed step (rk4) or the other search methods"
            )
    probability = None
    if "probability" in raw:
        if sweep is None:
            raise IblfError("[probability]: the inputs are the [sweep.vary] box; no [sweep]")
        probability = parse_probability(raw["probability"], sweep.vary)
    if sweep is not None and (search or probability):  # their box: refused now, not at use
        check_box(sweep.vary)
    expect = None
    if "expect" in raw:
        expect = parse_expect(raw["expect"], metric_names(plant, controller))
    return Config(name=raw["name"], plant=raw["plant"], params=params, simulation=simulation,
                  sweep=sweep,
                  sensitivity=sens, execution=execution, search=search,
                  probability=probability, expect=expect)  # fmt: skip


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read a TOML config file and validate it (docs/design.md §5)."""
    return parse_config(read_toml(path), overrides)


def precheck(path: str | Path, overrides: Sequence[str] = ()) -> Config | None:
    """What `load_config` refuses, as far as it is checked without importing JAX: all of
    it for a built-in plant and controller (the `Config`, as `load_config` gives it); for
    a user's plant or controller (their modules import JAX) the file, the overrides and
    the top level (None). The `iblf` command runs it before its process set-up loads JAX."""
    raw = apply_overrides(read_toml(path), overrides)
    check_top(raw)
    sim = raw.get("simulation", {})
    controller = sim.get("controller", "iblf") if isinstance(sim, Mapping) else "iblf"
    if is_reference(raw["plant"]) or (isinstance(controller, str) and is_reference(controller)):
        return None
    return parse_config(raw)


def with_samples(cfg: Config, samples: int) -> Config:
    """The config with `sweep.samples` replaced (the `--samples` option)."""
    if cfg.sweep is None:
        raise IblfError("--samples needs a config with a [sweep] table")
    integer("--samples", samples, minimum=1)
    check_design(dict(cfg.sweep.vary), cfg.sweep.method, samples)
    return replace(cfg, sweep=replace(cfg.sweep, samples=samples))


# ---------------------------------------------------------------- writing


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _vary_entry(spec: VarySpec) -> str:
    if isinstance(spec, Choice):
        return f"{{ values = {_toml_value(list(spec.values))} }}"
    parts = [f"low = {_toml_value(spec.low)}", f"high = {_toml_value(spec.high)}"]
    if spec.scale != "linear":
        parts.append(f"scale = {_toml_value(spec.scale)}")
    if spec.count is not None:
        parts.append(f"count = {spec.count}")
    return "{ " + ", ".join(parts) + " }"


def to_toml(cfg: Config) -> str:
    """The resolved config as TOML: every parameter, every setting; it loads back equal."""
    lines = [f"name = {_toml_value(cfg.name)}", f"plant = {_toml_value(cfg.plant)}", "", "[params]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in cfg.params.items()]
    lines += ["", "[simulation]"]
    lines += [  # an unset optional setting (None) is left out: old texts stay the same
        f"{k} = {_toml_value(getattr(cfg.simulation, k))}"
        for k in Simulation.__dataclass_fields__
        if getattr(cfg.simulation, k) is not None
    ]
    if cfg.sweep is not None:
        lines += ["", "[sweep]"]
        for k in ("samples", "method", "seed", "chunk_size"):
            v = getattr(cfg.sweep, k)
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
        if cfg.sweep.drop_failed:  # left out when off: the texts of older configs stay
            lines.append("drop_failed = true")
        lines += ["", "[sweep.vary]"]
        lines += [f"{k} = {_vary_entry(v)}" for k, v in cfg.sweep.vary.items()]
    if cfg.sensitivity is not None:
        lines += ["", "[sensitivity]"]
        lines += [f"{k} = {_toml_value(getattr(cfg.sensitivity, k))}"
                  for k in Sensitivity.__dataclass_fields__]  # fmt: skip
    if cfg.search is not None:
        lines += ["", "[search]"] + [f"{k} = {_toml_value(v)}" for k, v in search_items(cfg.search)]
    if cfg.probability is not None:
        lines += ["", "[probability]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in probability_items(cfg.probability)]
        if cfg.probability.normal:
            lines += ["", "[probability.normal]"]
            lines += [f"{k} = {v}" for k, v in normal_items(cfg.probability)]
    return "\n".join(lines) + "\n"
