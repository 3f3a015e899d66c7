"""The config file as TOML, before any table is parsed: reading it, the `--set` overrides,
and the top level (its keys, `name`, `plant`). Imports nothing heavy: the `iblf` command
refuses a misspelt top-level key, a bad name or a file that is not TOML before JAX is
loaded (`iblf_jax.config.precheck`).
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from iblf_jax.errors import IblfError
from iblf_jax.schema.values import check_keys

_NAME = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]*")
TOP_KEYS = ("name", "plant", "params", "simulation", "sweep", "sensitivity", "execution", "search",
            "probability", "expect")  # fmt: skip
TABLES = ("simulation", "sweep", "params", "sensitivity", "execution", "search", "probability",
          "expect")  # fmt: skip


def read_toml(path: str | Path) -> dict:
    """The parsed TOML of a config file, or a one-line error naming the file."""
    path = Path(path)
    if path.is_dir():
        raise IblfError(f"config file {str(path)!r} is a folder, not a TOML file")
    if not path.exists():
        raise IblfError(f"config file {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as err:
        raise IblfError(f"config file {str(path)!r}: cannot read it ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise IblfError(
            f"config file {str(path)!r}: not UTF-8 text (byte {err.object[err.start]:#04x} "
            f"at offset {err.start})"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise IblfError(f"{path}: not valid TOML: {err}") from None


def table(raw: Mapping, key: str) -> Mapping:
    """`raw[key]`, a table (empty when absent)."""
    value = raw.get(key, {})
    if not isinstance(value, Mapping):
        raise IblfError(f"[{key}] must be a table, got {value!r}")
    return value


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
    (`simulation.dt`, `sweep.samples`), or in a table inside it
    (`sweep.vary.k1.low`); `name` and `plant` set the top-level keys. One setting given
    twice with two values (`k1=0.4` and `params.k1=0.5`) is refused: which was meant?
    """
    out = _copy(raw)
    given: dict[tuple[str, ...], tuple[str, Any]] = {}
    for item in overrides:
        name, value = parse_override(item)
        where = (
            tuple(name.split(".")) if "." in name or name in ("name", "plant") else ("params", name)
        )
        if where in given and given[where][1] != value:
            raise IblfError(
                f"--set {given[where][0]} and --set {item.strip()}: {'.'.join(where)} given "
                "twice with two values; give it once"
            )
        given[where] = (item.strip(), value)
        if name in ("name", "plant"):
            out[name] = value
        elif "." in name:
            *tables, key = name.split(".")
            if tables[0] not in TABLES:
                raise IblfError(f"--set {name}: tables are {', '.join(TABLES)}")
            where = out
            for i, tab in enumerate(tables):
                where = where.setdefault(tab, {})
                if not isinstance(where, dict):
                    raise IblfError(f"--set {name}: {'.'.join(tables[: i + 1])} is a value, "
                                    "not a table")  # fmt: skip
            where[key] = value
        else:
            out.setdefault("params", {})[name] = value
    return out


def _copy(table: Mapping) -> dict:
    """A copy of a raw config whose tables (at any depth) may be written."""
    return {k: (_copy(v) if isinstance(v, Mapping) else v) for k, v in table.items()}


def check_top(raw: Mapping) -> None:
    """The top level: only known keys, a folder-safe `name`, a `plant` string."""
    check_keys(raw, TOP_KEYS, "")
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
