"""Configs: TOML files parsed into frozen dataclasses, with `--set` overrides (docs/design.md §5).

Every rule raises an `IblfError` at load time that names the key, the value and what is
allowed; nothing is written before a config has passed.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from iblf_jax.controllers import get_controller
from iblf_jax.designs.sampling import METHODS, check_design
from iblf_jax.designs.vary import Choice, Range, VarySpec, parse_vary
from iblf_jax.errors import IblfError
from iblf_jax.params import (
    CONTROLLERS,
    DTYPES,
    INTEGRATORS,
    PROJECTIONS,
    Spec,
    default_params,
    param_names,
)
from iblf_jax.plants import Plant, get_plant
from iblf_jax.references import is_reference
from iblf_jax.schema.execution import parse_scheduler
from iblf_jax.schema.probability import (
    Probability,
    normal_items,
    parse_probability,
    probability_items,
)
from iblf_jax.schema.search import Search, check_box, parse_search, search_items
from iblf_jax.schema.values import choice, finite, integer, is_number

_NAME = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]*")
TOP_KEYS = ("name", "plant", "params", "simulation", "sweep", "sensitivity", "execution", "search",
            "probability")  # fmt: skip
STATIC_KEYS = (
    "plant", "dt", "t_final", "settle_time", "dtype", "projection", "record_dt",
    "samples", "chunk_size", "method", "seed", "audit", "audit_tol", "controller", "integrator",
)  # fmt: skip
# Outputs of `iblf sensitivity` (each with its rule for failed samples in iblf_jax.sensitivity).
SENSITIVITY_OUTPUTS = ("margin_rel_min", "z1_tail_max", "u_abs_max", "failed")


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


@dataclass(frozen=True)
class Sweep:
    """The `[sweep]` table and its `[sweep.vary]` box (docs/design.md §5.2, §5.5)."""

    samples: int | None = None  # None: the grid size (method "grid" only)
    method: str = "sobol"
    seed: int = 0
    chunk_size: int = 1024
    vary: Mapping[str, VarySpec] = field(default_factory=dict)


@dataclass(frozen=True)
class Sensitivity:
    base: int = 256  # N, a power of two: the Saltelli design runs N (D + 2) samples
    outputs: tuple[str, ...] = SENSITIVITY_OUTPUTS
    resamples: int = 1000  # bootstrap resamples for the confidence intervals
    seed: int = 0


@dataclass(frozen=True)
class Execution:
    """Where a sweep's chunks run: not part of the results, so never in `to_toml`."""

    scheduler: str | None = None  # None: in this process; "local:N" or a Dask address
    retries: int = 2  # re-tries of a chunk whose task raises (Dask only)
    confirm_above_s: float = 3600.0  # the CLI asks before a longer run (iblf_jax/estimate.py)


@dataclass(frozen=True)
class Config:
    """A resolved config: every parameter present, every setting validated."""

    name: str
    plant: str
    params: Mapping[str, float]
    simulation: Simulation = Simulation()
    sweep: Sweep | None = None
    sensitivity: Sensitivity | None = None
    execution: Execution = Execution()
    search: Search | None = None  # `iblf search` (iblf_jax/schema/search.py)
    probability: Probability | None = None  # `iblf probability` (iblf_jax/probability/)

    @property
    def plant_model(self) -> Plant:
        return get_plant(self.plant)

    def spec(self) -> Spec:
        s = self.simulation
        return Spec.from_times(
            self.plant_model, s.t_final, s.dt, s.settle_time,
            projection=s.projection, dtype=s.dtype, controller=s.controller,
            integrator=s.integrator, step="factored",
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


def _known(table: Mapping, allowed: Sequence[str], where: str) -> None:
    unknown = [k for k in table if k not in allowed]
    if unknown:
        raise IblfError(
            f"unknown key {where}{unknown[0]!r}" + (f" (and {unknown[1:]})" if unknown[1:] else "")
            + f"; allowed: {', '.join(allowed)}"
        )  # fmt: skip


def _table(raw: Mapping, key: str) -> Mapping:
    value = raw.get(key, {})
    if not isinstance(value, Mapping):
        raise IblfError(f"[{key}] must be a table, got {value!r}")
    return value


def _controller(value: Any) -> str:
    """A registered variant, or a user's `"package.module:NAME"` (imported and checked now)."""
    if isinstance(value, str) and is_reference(value):
        get_controller(value)
        return value
    return choice("simulation.controller", value, CONTROLLERS)


def _parse_simulation(table: Mapping) -> Simulation:
    _known(table, tuple(Simulation.__dataclass_fields__), "simulation.")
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
        controller=_controller(table.get("controller", d.controller)),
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


def _parse_sweep(table: Mapping, allowed: Sequence[str]) -> Sweep:
    _known(table, tuple(Sweep.__dataclass_fields__), "sweep.")
    d = Sweep()
    samples = table.get("samples")
    if samples is not None:
        samples = integer("sweep.samples", samples, minimum=1)
    vary_raw = table.get("vary", {})
    if not isinstance(vary_raw, Mapping):
        raise IblfError(f"[sweep.vary] must be a table, got {vary_raw!r}")
    sweep = Sweep(
        samples=samples,
        method=choice("sweep.method", table.get("method", d.method), METHODS),
        seed=integer("sweep.seed", table.get("seed", d.seed), minimum=0),
        chunk_size=integer("sweep.chunk_size", table.get("chunk_size", d.chunk_size), minimum=1),
        vary=parse_vary(vary_raw, allowed=allowed, static=STATIC_KEYS),
    )
    if sweep.method != "grid" and sweep.samples is None:
        raise IblfError(f"sweep.samples is required for method = {sweep.method!r}")
    check_design(dict(sweep.vary), sweep.method, sweep.samples)
    return sweep


def _parse_sensitivity(table: Mapping) -> Sensitivity:
    _known(table, tuple(Sensitivity.__dataclass_fields__), "sensitivity.")
    d = Sensitivity()
    base = integer("sensitivity.base", table.get("base", d.base), minimum=2)
    if base & (base - 1):
        raise IblfError(f"sensitivity.base = {base!r}: must be a power of two (e.g. 256)")
    outputs = table.get("outputs", list(d.outputs))
    if not isinstance(outputs, list | tuple) or not outputs:
        raise IblfError(
            f"sensitivity.outputs = {outputs!r}: must be a non-empty list of "
            + ", ".join(SENSITIVITY_OUTPUTS)
        )
    for out in outputs:
        choice("sensitivity.outputs", out, SENSITIVITY_OUTPUTS)
    if len(set(outputs)) < len(outputs):
        raise IblfError(f"sensitivity.outputs = {outputs!r}: names must not repeat")
    return Sensitivity(
        base=base,
        outputs=tuple(outputs),
        resamples=integer("sensitivity.resamples", table.get("resamples", d.resamples), minimum=10),
        seed=integer("sensitivity.seed", table.get("seed", d.seed), minimum=0),
    )


def _parse_execution(table: Mapping) -> Execution:
    _known(table, tuple(Execution.__dataclass_fields__), "execution.")
    scheduler = table.get("scheduler")
    if scheduler is not None:
        parse_scheduler(scheduler, "execution.scheduler")
    retries = integer("execution.retries", table.get("retries", 2), minimum=0)
    limit = table.get("confirm_above_s", Execution.confirm_above_s)
    if not (is_number(limit) and limit == math.inf):  # inf: never ask
        limit = finite("execution.confirm_above_s", limit, nonneg=True)
    return Execution(scheduler=scheduler, retries=retries, confirm_above_s=float(limit))


def parse_override(item: str) -> tuple[str, Any]:
    """`"NAME=VALUE"` -> `(NAME, value)`; VALUE is read as a TOML value, never `eval`ed.

    A bare word that is not TOML (`--set simulation.dtype=float32`) is taken as a string.
    """
    if "=" not in item:
        raise IblfError(f"--set {item!r}: expected NAME=VALUE")
    name, text = (s.strip() for s in item.split("=", 1))
    if not name:
        raise IblfError(f"--set {item!r}: empty NAME")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text
    return name, value


def apply_overrides(raw: Mapping, overrides: Sequence[str]) -> dict:
    """Put `--set` overrides into a raw config dict.

    A flat parameter name (`k1`) goes to `[params]`; a dotted name sets a key in a table
    (`simulation.dt`, `sweep.samples`); `name` and `plant` set the top-level keys.
    """
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in raw.items()}
    for item in overrides:
        name, value = parse_override(item)
        if name in ("name", "plant"):
            out[name] = value
        elif "." in name:
            table, key = name.split(".", 1)
            tables = ("simulation", "sweep", "params", "sensitivity", "execution", "search",
                      "probability")  # fmt: skip
            if table not in tables:
                raise IblfError(f"--set {name}: tables are {', '.join(tables)}")
            out.setdefault(table, {})[key] = value
        else:
            out.setdefault("params", {})[name] = value
    return out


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
    _known(raw, TOP_KEYS, "")
    name = raw.get("name")
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise IblfError(
            f"name = {name!r}: must be a folder name of letters, digits, '_', '-' and '.', "
            "not starting with '.'"
        )
    if "plant" not in raw:
        raise IblfError('plant: missing; e.g. plant = "case1" or plant = "manipulator"')
    if not isinstance(raw["plant"], str):
        raise IblfError(f"plant = {raw['plant']!r}: must be a plant name (a string)")
    plant = get_plant(raw["plant"])
    sim_table = _table(raw, "simulation")
    controller = _controller(sim_table.get("controller", "iblf"))  # first: it decides the
    # parameter names
    allowed = param_names(plant, controller)
    given = _table(raw, "params")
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
    simulation = _parse_simulation(_table(raw, "simulation"))
    _check_vary_names(raw, plant, controller, allowed)
    sweep = _parse_sweep(_table(raw, "sweep"), allowed) if "sweep" in raw else None
    _check_values(params, sweep.vary if sweep else {}, plant)
    sens = _parse_sensitivity(_table(raw, "sensitivity")) if "sensitivity" in raw else None
    execution = _parse_execution(_table(raw, "execution"))
    search = None
    if "search" in raw:
        from iblf_jax.metrics import metric_names

        search = parse_search(raw["search"], metric_names(plant, controller))
    probability = None
    if "probability" in raw:
        if sweep is None:
            raise IblfError("[probability]: the inputs are the [sweep.vary] box; no [sweep]")
        probability = parse_probability(raw["probability"], sweep.vary)
    if sweep is not None and (search or probability):  # their box: refused now, not at use
        check_box(sweep.vary)
    return Config(name=name, plant=raw["plant"], params=params, simulation=simulation, sweep=sweep,
                  sensitivity=sens, execution=execution, search=search,
                  probability=probability)  # fmt: skip


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> Config:
    """Read a TOML config file and validate it (docs/design.md §5)."""
    path = Path(path)
    if path.is_dir():
        raise IblfError(f"config file {str(path)!r} is a folder, not a TOML file")
    if not path.exists():
        raise IblfError(f"config file {str(path)!r} does not exist")
    try:
        raw = tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as err:
        raise IblfError(f"config file {str(path)!r}: cannot read it ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise IblfError(
            f"config file {str(path)!r}: not UTF-8 text (byte {err.object[err.start]:#04x} "
            f"at offset {err.start})"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise IblfError(f"{path}: not valid TOML: {err}") from None
    return parse_config(raw, overrides)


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
    lines += [
        f"{k} = {_toml_value(getattr(cfg.simulation, k))}" for k in Simulation.__dataclass_fields__
    ]
    if cfg.sweep is not None:
        lines += ["", "[sweep]"]
        for k in ("samples", "method", "seed", "chunk_size"):
            v = getattr(cfg.sweep, k)
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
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
