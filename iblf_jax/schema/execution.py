"""Where a sweep's chunks run: the `[execution]` table and the scheduler setting
(`[execution] scheduler`, `--scheduler`).

Pure Python: the config loader checks an address here without loading Dask or the sweep.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from iblf_jax.errors import IblfError
from iblf_jax.schema.values import check_keys, finite, integer, is_number

__all__ = ["Execution", "parse_execution", "parse_scheduler"]


def parse_scheduler(value: str, where: str = "--scheduler") -> tuple[str, int | str]:
    """`"local:N"` -> `("local", N)`; an address -> `("address", value)`.

    `where` names the setting in messages: `--scheduler` or `execution.scheduler`.
    """
    said = f"{where} {value!r}" if where.startswith("--") else f"{where} = {value!r}"
    if not isinstance(value, str) or not value.strip():
        raise IblfError(
            f"{said}: expected local:N or a scheduler address like tcp://HOST:8786 "
            "(leave it out to run in this process)"
        )
    if value.startswith("local:"):
        n = value.split(":", 1)[1]
        if not n.isdigit() or int(n) < 1:
            raise IblfError(f"{said}: local:N needs a worker count N >= 1")
        return "local", int(n)
    if "://" not in value and ":" not in value:
        raise IblfError(f"{said}: expected local:N or a scheduler address like tcp://HOST:8786")
    return "address", value


@dataclass(frozen=True)
class Execution:
    """Where a sweep's chunks run: not part of the results, so never in `to_toml`."""

    scheduler: str | None = None  # None: in this process; "local:N" or a Dask address
    retries: int = 2  # re-tries of a chunk whose task raises (Dask only)
    confirm_above_s: float = 3600.0  # the CLI asks before a longer run (iblf_jax/estimate.py)


def parse_execution(table: Mapping) -> Execution:
    check_keys(table, tuple(Execution.__dataclass_fields__), "execution.")
    scheduler = table.get("scheduler")
    if scheduler is not None:
        parse_scheduler(scheduler, "execution.scheduler")
    retries = integer("execution.retries", table.get("retries", 2), minimum=0)
    limit = table.get("confirm_above_s", Execution.confirm_above_s)
    if not (is_number(limit) and limit == math.inf):  # inf: never ask
        limit = finite("execution.confirm_above_s", limit, nonneg=True)
    return Execution(scheduler=scheduler, retries=retries, confirm_above_s=float(limit))
