"""Where a sweep's chunks run: the scheduler setting (`[execution] scheduler`, `--scheduler`).

Pure Python: the config loader checks an address here without loading Dask or the sweep.
"""

from __future__ import annotations

from iblf_jax.errors import IblfError

__all__ = ["parse_scheduler"]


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
