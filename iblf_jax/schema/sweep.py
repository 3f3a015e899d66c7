"""The `[sweep]` table and its `[sweep.vary]` box (docs/design.md §5.2, §5.5)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from iblf_jax.designs.sampling import METHODS, check_design
from iblf_jax.designs.vary import VarySpec, parse_vary
from iblf_jax.errors import IblfError
from iblf_jax.schema.values import boolean, check_keys, choice, integer

STATIC_KEYS = (
    "plant", "dt", "t_final", "settle_time", "dtype", "projection", "record_dt",
    "samples", "chunk_size", "drop_failed", "method", "seed", "audit", "audit_tol", "controller",
    "integrator",
)  # fmt: skip


@dataclass(frozen=True)
class Sweep:
    """The `[sweep]` table and its `[sweep.vary]` box (docs/design.md §5.2, §5.5)."""

    samples: int | None = None  # None: the grid size (method "grid" only)
    method: str = "sobol"
    seed: int = 0
    chunk_size: int = 1024
    # Run each chunk's horizon in segments and drop its failed samples between them
    # (segments.py): the cost of the survivors, a compile per bucketed batch size.
    drop_failed: bool = False
    vary: Mapping[str, VarySpec] = field(default_factory=dict)


def parse_sweep(table: Mapping, allowed: Sequence[str]) -> Sweep:
    check_keys(table, tuple(Sweep.__dataclass_fields__), "sweep.")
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
        drop_failed=boolean("sweep.drop_failed", table.get("drop_failed", d.drop_failed)),
        vary=parse_vary(vary_raw, allowed=allowed, static=STATIC_KEYS),
    )
    if sweep.method != "grid" and sweep.samples is None:
        raise IblfError(f"sweep.samples is required for method = {sweep.method!r}")
    check_design(dict(sweep.vary), sweep.method, sweep.samples)
    return sweep
