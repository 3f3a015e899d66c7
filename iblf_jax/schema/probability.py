"""The `[probability]` config table: a frozen dataclass and its validation (no JAX here).

`iblf_jax.config.parse_config` calls `parse_probability`; every bad key or value raises a
`IblfError` naming `probability.KEY`, the value and what is allowed.

The failure event is not set here: it is the `[search]` table's objective at or below
its threshold (`iblf_jax.probability.run`), so a failure means what `iblf search` calls
a falsification.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from iblf_jax.errors import IblfError
from iblf_jax.schema.values import check_table, finite, integer

ESTIMATORS = ("subset", "subset-is", "ce", "montecarlo")
MOVES = ("metropolis", "acs")  # subset's chain moves (`probability.subset.MOVES`)
INTERVALS = ("clopper-pearson", "wilson")
LATE = ()  # keys added after runs were made: written only when set (none now: see below)
MAX_DISTANCE = 1e6  # normal: standard deviations from the mean to the nearer end of the range


@dataclass(frozen=True)
class Normal:
    """A parameter drawn from a normal law truncated to its `[sweep.vary]` range."""

    mean: float
    std: float


@dataclass(frozen=True)
class Probability:
    estimator: str = "subset-is"  # the best measured (docs/studies/probability.md)
    samples: int = 10000  # montecarlo: i.i.d. samples
    per_level: int = 1000  # subset, ce: samples per level (N)
    p0: float = 0.1  # subset: conditional probability of a level; ce: the elite fraction
    max_levels: int = 16  # subset, ce: at most this many levels
    final_samples: int = 3000  # ce, subset-is: samples of the importance-sampling estimate
    defensive: float = 0.1  # ce, subset-is: weight of the input law in the proposal mixture
    proposal_std: float = 1.0  # subset: componentwise Metropolis step in normal space
    move: str = "acs"  # subset: the chains' move, "acs" (adaptive) or "metropolis"
    seed: int = 0
    batch: int = 100  # rollouts per vmapped call
    interval: str = "clopper-pearson"  # montecarlo: the interval of k / n
    level: float = 0.95  # montecarlo: its confidence level
    normal: Mapping[str, Normal] | None = None  # truncated-normal inputs (default: uniform)


def _fail(key: str, value: Any, allowed: str) -> IblfError:
    return IblfError(f"probability.{key} = {value!r}: {allowed}")


def _int(table: Mapping, key: str, default: int, minimum: int) -> int:
    return integer(f"probability.{key}", table.get(key, default), minimum=minimum)


def _number(table: Mapping, key: str, default: float, low: float, high: float) -> float:
    v = finite(f"probability.{key}", table.get(key, default))
    if not low < v < high:
        raise _fail(key, table.get(key, default), f"must be in ({low:g}, {high:g})")
    return v


def _defensive(table: Mapping, default: float) -> float:
    v = finite("probability.defensive", table.get("defensive", default))
    if not 0 <= v < 1:
        raise _fail("defensive", table.get("defensive", default), "must be in [0, 1), e.g. 0.1")
    return v


def _normal(table: Any, vary: Mapping) -> dict[str, Normal] | None:
    if table is None:
        return None
    if not isinstance(table, Mapping):
        raise _fail("normal", table, "must be a table NAME = { mean = ..., std = ... }")
    out = {}
    for name, spec in table.items():
        key = f"normal.{name}"
        if name not in vary:
            raise _fail(key, spec, f"not a parameter of [sweep.vary]: {', '.join(vary)}")
        if getattr(vary[name], "scale", None) != "linear" or hasattr(vary[name], "values"):
            raise _fail(key, spec, "needs a linear range { low = ..., high = ... } in [sweep.vary]")
        if not isinstance(spec, Mapping) or set(spec) != {"mean", "std"}:
            raise _fail(key, spec, "must be { mean = ..., std = ... }")
        mean, std = spec["mean"], spec["std"]
        for k, v in (("mean", mean), ("std", std)):
            finite(f"probability.{key}.{k}", v)
        if not std > 0:
            raise _fail(f"{key}.std", std, "must be > 0")
        lo, hi = vary[name].low, vary[name].high
        far = max(lo - mean, mean - hi, 0.0) / std
        if far > MAX_DISTANCE:
            end = lo if mean < lo else hi
            raise _fail(key, spec, f"the range [{lo:g}, {hi:g}] lies {far:.3g} standard "
                        f"deviations from the mean: truncated to it, the law is numerically "
                        f"a point mass at {end:g} (at most {MAX_DISTANCE:g} allowed); fix "
                        f"the parameter in [params] instead, or give a larger std")  # fmt: skip
        out[name] = Normal(float(mean), float(std))
    return out


def parse_probability(table: Mapping, vary: Mapping) -> Probability:
    """Validate a raw `[probability]` table; `vary` is the parsed `[sweep.vary]`."""
    check_table(table, "probability", tuple(Probability.__dataclass_fields__))
    d = Probability()
    estimator = table.get("estimator", d.estimator)
    if estimator not in ESTIMATORS:
        raise _fail("estimator", estimator, f"allowed values are {', '.join(ESTIMATORS)}")
    move = table.get("move", d.move)
    if move not in MOVES:
        raise _fail("move", move, f"allowed values are {', '.join(MOVES)}")
    interval = table.get("interval", d.interval)
    if interval not in INTERVALS:
        raise _fail("interval", interval, f"allowed values are {', '.join(INTERVALS)}")
    p = Probability(
        estimator=estimator,
        samples=_int(table, "samples", d.samples, 1),
        per_level=_int(table, "per_level", d.per_level, 2),
        p0=_number(table, "p0", d.p0, 0.0, 1.0),
        max_levels=_int(table, "max_levels", d.max_levels, 1),
        final_samples=_int(table, "final_samples", d.final_samples, 2),
        defensive=_defensive(table, d.defensive),
        proposal_std=_number(table, "proposal_std", d.proposal_std, 0.0, math.inf),
        move=move,
        seed=_int(table, "seed", d.seed, 0),
        batch=_int(table, "batch", d.batch, 2),
        interval=interval,
        level=_number(table, "level", d.level, 0.0, 1.0),
        normal=_normal(table.get("normal"), vary),
    )
    if p.estimator == "subset-is" and p.defensive == 0:
        raise _fail(
            "defensive",
            p.defensive,
            "must be in (0, 1) with estimator = 'subset-is' "
            "(the input law's share bounds every weight by 1 / defensive), e.g. 0.1",
        )
    inverse = 1.0 / p.p0
    if abs(inverse - round(inverse)) > 1e-9:
        raise _fail("p0", p.p0, "must be 1 / an integer (0.1, 0.2, 0.25, 0.5)")
    if p.per_level % round(inverse) or p.per_level < round(inverse):
        raise _fail("per_level", p.per_level, f"must be a multiple of 1 / p0 = {round(inverse)}")
    return p


def probability_items(p: Probability) -> list[tuple[str, Any]]:
    """The `[probability]` keys to write back (`config.to_toml`), `normal` left out (it is
    written as `[probability.normal]` by `normal_items`). `move` is always written: its
    default changed (from "metropolis" to "acs", with `estimator` from "subset" to
    "subset-is" and `final_samples` from 1000 to 3000), so a folder written before, whose
    text has no `move` line, no longer matches a config resolved now and is refused
    (`--resume`: "the config differs") instead of being continued with another move."""
    d = Probability()
    return [(k, getattr(p, k)) for k in Probability.__dataclass_fields__
            if k != "normal" and not (k in LATE and getattr(p, k) == getattr(d, k))]  # fmt: skip


def normal_items(p: Probability) -> list[tuple[str, str]]:
    """`NAME = { mean = ..., std = ... }` lines of `[probability.normal]`."""
    return [(name, f"{{ mean = {n.mean!r}, std = {n.std!r} }}")
            for name, n in (p.normal or {}).items()]  # fmt: skip
