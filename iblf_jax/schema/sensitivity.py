"""The `[sensitivity]` table of `iblf sensitivity` (docs/design.md §5.2)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from iblf_jax.errors import IblfError
from iblf_jax.schema.values import check_keys, choice, integer

# Outputs of `iblf sensitivity` -> what a sample that did not stay `ok` contributes
# (iblf_jax/sensitivity/analysis.output_table applies it; docs/guide/sensitivity.md).
OUTPUT_FILLS: dict[str, str] = {
    "margin_rel_min": "0 (the failure used up a margin)",
    "z1_tail_max": "kc1, the state bound (tracking lost)",
    "u_abs_max": "uc, the input bound (all of the input used)",
    "failed": "1 (0 for an ok sample)",
}
SENSITIVITY_OUTPUTS = tuple(OUTPUT_FILLS)


@dataclass(frozen=True)
class Sensitivity:
    base: int = 256  # N, a power of two: the Saltelli design runs N (D + 2) samples
    outputs: tuple[str, ...] = SENSITIVITY_OUTPUTS
    resamples: int = 1000  # bootstrap resamples for the confidence intervals
    seed: int = 0


def parse_sensitivity(table: Mapping) -> Sensitivity:
    check_keys(table, tuple(Sensitivity.__dataclass_fields__), "sensitivity.")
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
