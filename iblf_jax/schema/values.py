"""Value rules of a config, one set for every table: each raises an `IblfError` naming the
key, the value and what is allowed (docs/design.md §5.3).

Bools are not numbers here (`True` is an `int` in Python, never a count or a gain in a config).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from iblf_jax.errors import IblfError

__all__ = ["boolean", "check_keys", "check_table", "choice", "finite", "integer", "is_integer",
           "is_number"]  # fmt: skip


def is_number(value: Any) -> bool:
    """True for real numbers (Python or numpy), not for bools."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def is_integer(value: Any) -> bool:
    """True for integers (Python or numpy), not for bools."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)


def finite(key: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    """`value` as a finite float, `> 0` when `positive`, `>= 0` when `nonneg`."""
    if not is_number(value) or not math.isfinite(value):
        raise IblfError(f"{key} = {value!r}: must be a finite number")
    if positive and not value > 0:
        raise IblfError(f"{key} = {value!r}: must be > 0")
    if nonneg and not value >= 0:
        raise IblfError(f"{key} = {value!r}: must be >= 0")
    return float(value)


def integer(key: str, value: Any, *, minimum: int) -> int:
    """`value` as an int `>= minimum`."""
    if not is_integer(value) or value < minimum:
        raise IblfError(f"{key} = {value!r}: must be an integer >= {minimum}")
    return int(value)


def boolean(key: str, value: Any) -> bool:
    """`value`, a TOML `true` or `false`."""
    if not isinstance(value, bool):
        raise IblfError(f"{key} = {value!r}: must be true or false")
    return value


def choice(key: str, value: Any, allowed: Sequence[str]) -> Any:
    """`value`, one of `allowed`."""
    if value not in allowed:
        raise IblfError(f"{key} = {value!r}: allowed values are {', '.join(allowed)}")
    return value


def check_table(table: Any, name: str, fields: Sequence[str]) -> None:
    """`[name]` is a table whose keys are all in `fields` (`check_keys`)."""
    if not isinstance(table, Mapping):
        raise IblfError(f"[{name}] must be a table, got {table!r}")
    check_keys(table, fields, f"{name}.")


def check_keys(table: Mapping, allowed: Sequence[str], where: str) -> None:
    """Every key of `table` is in `allowed`; `where` prefixes the key in the message
    (`"simulation."`): the first unknown key named, the others listed after it."""
    unknown = [k for k in table if k not in allowed]
    if unknown:
        raise IblfError(
            f"unknown key {where}{unknown[0]}" + (f" (and {unknown[1:]})" if unknown[1:] else "")
            + f"; allowed: {', '.join(allowed)}"
        )  # fmt: skip
