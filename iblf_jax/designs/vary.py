"""The `[sweep.vary]` box: parse it into `Range` / `Choice` specs (docs/design.md §5.5).

A config's `[sweep.vary]` table maps a flat parameter name to a range
`{low, high, scale?, count?}` or a list `{values}`. The box is what a sweep samples, what
`iblf search` searches and what `iblf sensitivity` and `iblf probability` take as inputs.
Pure Python; no JAX and no I/O.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Any

from iblf_jax.errors import IblfError
from iblf_jax.schema.values import finite, integer

__all__ = ["FIELDS", "SCALES", "Choice", "Range", "VarySpec", "parse_vary", "vary_key"]

SCALES: tuple[str, ...] = ("linear", "log")
FIELDS: tuple[str, ...] = ("low", "high", "scale", "count", "values")
_RANGE_FIELDS: tuple[str, ...] = ("low", "high", "scale", "count")
_PREFIX = "sweep.vary"


@dataclass(frozen=True)
class Range:
    """A continuous interval ``[low, high]``, uniform in ``scale`` (``"linear"`` or ``"log"``).

    ``count`` is the number of grid points and is only meaningful for the ``"grid"`` method.
    """

    low: float
    high: float
    scale: str = "linear"
    count: int | None = None


@dataclass(frozen=True)
class Choice:
    """A finite list of values; every method draws only these."""

    values: tuple[float, ...]


VarySpec = Range | Choice


def vary_key(name: str, field: str | None = None) -> str:
    """The dotted config key of a vary entry, or of one of its fields."""
    return f"{_PREFIX}.{name}" if field is None else f"{_PREFIX}.{name}.{field}"


def _parse_choice(name: str, entry: Mapping[str, Any]) -> Choice:
    """Validate ``{values = [...]}`` into a :class:`Choice`."""
    key = vary_key(name, "values")
    raw = entry["values"]
    if not isinstance(raw, list | tuple):
        raise IblfError(f"{key} = {raw!r}: must be a non-empty list of numbers")
    if len(raw) == 0:
        raise IblfError(f"{key} = []: must be a non-empty list of numbers")
    values = tuple(finite(f"{key}[{i}]", v) for i, v in enumerate(raw))
    return Choice(values=values)


def _parse_count(name: str, raw: Any) -> int:
    """Validate a grid ``count``: a positive int (not a bool, not a float)."""
    return integer(vary_key(name, "count"), raw, minimum=1)


def _parse_range(name: str, entry: Mapping[str, Any]) -> Range:
    """Validate ``{low, high, scale?, count?}`` into a :class:`Range`."""
    for field in ("low", "high"):
        if field not in entry:
            raise IblfError(
                f"{vary_key(name)}: missing '{field}'; a range needs both 'low' and 'high'"
            )
    low = finite(vary_key(name, "low"), entry["low"])
    high = finite(vary_key(name, "high"), entry["high"])
    if not low < high:
        raise IblfError(
            f"{vary_key(name)}: empty or inverted range low = {low!r}, high = {high!r}; "
            "need low < high"
        )
    scale = entry.get("scale", "linear")
    if not isinstance(scale, str) or scale not in SCALES:
        raise IblfError(f"{vary_key(name, 'scale')} = {scale!r}: must be one of {list(SCALES)}")
    if scale == "log" and low <= 0.0:
        raise IblfError(f"{vary_key(name, 'low')} = {low!r}: a log-scale range needs low > 0")
    count = entry.get("count")
    if count is not None:
        count = _parse_count(name, count)
    return Range(low=low, high=high, scale=scale, count=count)


def _parse_entry(name: str, entry: Any) -> VarySpec:
    """Validate one ``[sweep.vary]`` entry into a :class:`Range` or :class:`Choice`."""
    if not isinstance(entry, Mapping):
        raise IblfError(
            f"{vary_key(name)} = {entry!r}: must be a table, "
            "{ low = ..., high = ... } or { values = [...] }"
        )
    unknown = [f for f in entry if f not in FIELDS]
    if unknown:
        raise IblfError(
            f"{vary_key(name)}: unknown field(s) {unknown}; allowed fields are {list(FIELDS)}"
        )
    if "values" in entry:
        mixed = [f for f in _RANGE_FIELDS if f in entry]
        if mixed:
            raise IblfError(
                f"{vary_key(name)}: 'values' cannot be combined with {mixed}; give either "
                "{ values = [...] } or { low = ..., high = ... }"
            )
        return _parse_choice(name, entry)
    if not any(f in entry for f in _RANGE_FIELDS):
        raise IblfError(
            f"{vary_key(name)} = {dict(entry)!r}: give either "
            "{ low = ..., high = ... } or { values = [...] }"
        )
    return _parse_range(name, entry)


def parse_vary(
    table: dict, allowed: Collection[str], static: Collection[str] = ()
) -> dict[str, VarySpec]:
    """Validate the raw TOML ``[sweep.vary]`` table into specs, in the table's key order.

    Args:
        table: flat parameter name -> ``{low, high, scale?, count?}`` or ``{values}``.
        allowed: the sweepable parameter names (docs/design.md §5.1).
        static: names of static settings (``dt``, ``samples``, ...), rejected with a
            message saying they cannot be varied.

    Raises:
        IblfError: naming the offending key (``sweep.vary.NAME[.FIELD]``), its value and
            what is allowed.
    """
    if not isinstance(table, Mapping):
        raise IblfError(f"{_PREFIX} = {table!r}: must be a table of name -> range or values")
    allowed_set = frozenset(allowed)
    static_set = frozenset(static)
    out: dict[str, VarySpec] = {}
    for name, entry in table.items():
        if name in static_set:
            raise IblfError(f"{vary_key(name)}: '{name}' is a static setting and cannot be varied")
        if name not in allowed_set:
            raise IblfError(
                f"{vary_key(name)}: unknown parameter '{name}'; "
                f"allowed names are {sorted(allowed_set)}"
            )
        out[name] = _parse_entry(name, entry)
    return out
