"""The `[search]` config table: a frozen dataclass and its validation (no JAX here).

`iblf_jax.config.parse_config` calls `parse_search`; every bad key or value raises a
`IblfError` naming `search.KEY`, the value and what is allowed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from iblf_jax.designs.vary import Choice
from iblf_jax.errors import IblfError
from iblf_jax.schema.values import boolean, check_table, choice, finite, integer

OBJECTIVES = ("robustness", "tracking", "metric")
METHODS = ("random", "sobol", "cmaes", "gradient", "subset")  # subset: iblf_jax.probability
DIRECTIONS = ("min", "max")


@dataclass(frozen=True)
class Search:
    """The `[search]` table: what `iblf search` minimises and how (docs/guide/search.md)."""

    objective: str = "robustness"
    methods: tuple[str, ...] = METHODS[:4]  # subset runs only when named
    budget: int = 1024  # simulations per method and trial
    trials: int = 5  # independent trials (seeds seed, seed + 1, ...) per method
    threshold: float | None = None  # falsified / reached when the objective <= it
    seed: int = 0
    batch: int = 64  # points per vmapped call (random, sobol, the CMA-ES population)
    stop_at_threshold: bool = False  # end a trial when it reaches the threshold
    z1_bound: float | None = None  # tracking: |z1| < z1_bound for t >= settle_time
    metric: str | None = None  # metric: the column
    direction: str = "min"  # metric: "min" or "max"
    require_ok: bool = False  # a failed sample is worse than any feasible one
    starts: int = 8  # gradient: parallel starts
    sobol_starts: int = 64  # gradient: the Sobol batch the starts are the best of
    learning_rate: float = 0.02  # gradient: Adam step in unit-cube coordinates
    smooth: float = 0.0  # gradient: soft-min temperature beta (0: the hard minimum)

    @property
    def target(self) -> float:
        """The threshold in objective units (negated for a maximised metric)."""
        if self.threshold is None:  # robustness and tracking: falsified at 0
            return -math.inf if self.objective == "metric" else 0.0
        t = self.threshold
        return -t if self.objective == "metric" and self.direction == "max" else t


def _fail(key: str, value: Any, allowed: str) -> IblfError:
    return IblfError(f"search.{key} = {value!r}: {allowed}")


def _int(table: Mapping, key: str, default: int, minimum: int) -> int:
    return integer(f"search.{key}", table.get(key, default), minimum=minimum)


def _float(table: Mapping, key: str, default, *, positive=False, nonneg=False):
    v = table.get(key, default)
    return None if v is None else finite(f"search.{key}", v, positive=positive, nonneg=nonneg)


def _bool(table: Mapping, key: str, default: bool) -> bool:
    return boolean(f"search.{key}", table.get(key, default))


def _one_of(table: Mapping, key: str, default: str, allowed: Sequence[str]) -> str:
    return choice(f"search.{key}", table.get(key, default), allowed)


def check_box(vary: Mapping) -> None:
    """The search box (and the inputs of `iblf probability`) is the `[sweep.vary]` ranges:
    an empty table or a list of values is refused, at load and again by `search.box.Box`."""
    if not vary:
        raise IblfError("search: [sweep.vary] is empty; the search box needs ranges")
    for name, spec in vary.items():
        if isinstance(spec, Choice):
            raise IblfError(
                f"sweep.vary.{name} = {{ values = {list(spec.values)} }}: a search box "
                "needs ranges { low = ..., high = ... }"
            )


def parse_search(table: Mapping, metric_names: Sequence[str]) -> Search:
    """Validate a raw `[search]` table; `metric_names` are the plant's metric columns."""
    check_table(table, "search", tuple(Search.__dataclass_fields__))
    d = Search()
    methods = table.get("methods", list(d.methods))
    if not isinstance(methods, list | tuple) or not methods:
        raise _fail("methods", methods, f"must be a non-empty list of {', '.join(METHODS)}")
    for m in methods:
        if m not in METHODS:
            raise _fail("methods", m, f"allowed methods are {', '.join(METHODS)}")
    if len(set(methods)) < len(methods):
        raise _fail("methods", methods, "methods must not repeat")
    objective = _one_of(table, "objective", d.objective, OBJECTIVES)
    s = Search(
        objective=objective,
        methods=tuple(methods),
        budget=_int(table, "budget", d.budget, 1),
        trials=_int(table, "trials", d.trials, 1),
        threshold=_float(table, "threshold", d.threshold),
        seed=_int(table, "seed", d.seed, 0),
        batch=_int(table, "batch", d.batch, 2),
        stop_at_threshold=_bool(table, "stop_at_threshold", d.stop_at_threshold),
        z1_bound=_float(table, "z1_bound", d.z1_bound, positive=True),
        metric=table.get("metric", d.metric),
        direction=_one_of(table, "direction", d.direction, DIRECTIONS),
        require_ok=_bool(table, "require_ok", d.require_ok),
        starts=_int(table, "starts", d.starts, 1),
        sobol_starts=_int(table, "sobol_starts", d.sobol_starts, 1),
        learning_rate=_float(table, "learning_rate", d.learning_rate, positive=True),
        smooth=_float(table, "smooth", d.smooth, nonneg=True),
    )
    if objective == "tracking" and s.z1_bound is None:
        raise IblfError("search.z1_bound: missing; objective = 'tracking' needs it, e.g. 0.015")
    if objective != "tracking" and "z1_bound" in table:
        raise _fail("z1_bound", s.z1_bound, "only used by objective = 'tracking'")
    if objective == "metric":
        if "metric" not in table:
            raise IblfError("search.objective = 'metric' needs search.metric, one of "
                             + ", ".join(metric_names))  # fmt: skip
        if s.metric not in metric_names:
            raise _fail("metric", s.metric, f"allowed metric columns are {', '.join(metric_names)}")
    else:
        for key in ("metric", "direction"):
            if key in table:
                raise _fail(key, table[key], "only used by objective = 'metric'")
    if s.sobol_starts < s.starts:
        raise _fail("sobol_starts", s.sobol_starts, f"must be >= search.starts = {s.starts}")
    if s.stop_at_threshold and s.threshold is None and objective == "metric":
        raise _fail("stop_at_threshold", True, "a metric objective has no default "
                    "threshold, so no trial could stop: set search.threshold or leave it "
                    "false")  # fmt: skip
    first_step = s.sobol_starts + s.starts  # the Sobol batch, then the gradients at the starts
    if "gradient" in s.methods and s.budget <= first_step:
        raise _fail("budget", s.budget, f"the gradient method spends its first {first_step} "
                    f"simulations on its Sobol batch (search.sobol_starts = {s.sobol_starts}) "
                    f"and the gradients at its starts (search.starts = {s.starts}), so it would "
                    f"evaluate no gradient step: use a budget > {first_step}, or smaller "
                    "sobol_starts and starts")  # fmt: skip
    return s


def search_items(s: Search) -> list[tuple[str, Any]]:
    """The `[search]` keys to write back (`config.to_toml`): those `parse_search` accepts
    for this objective, unset ones (None) left out, so the table loads back equal."""
    items = []
    for key in Search.__dataclass_fields__:
        value = getattr(s, key)
        if value is None or (key == "direction" and s.objective != "metric"):
            continue
        items.append((key, list(value) if isinstance(value, tuple) else value))
    return items
