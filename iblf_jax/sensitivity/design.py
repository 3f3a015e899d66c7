"""Saltelli's design for Sobol' indices over a `[sweep.vary]` box, one chunk at a time.

The design is SALib's (`SALib.sample.sobol.sample` without second order): a scrambled
Sobol' sequence in `2 D` dimensions gives, for base point `i`, two points `A_i` (the first
`D` coordinates) and `B_i` (the last `D`); its `D + 2` rows are, in this order,

    A_i,  AB_i^(1), ..., AB_i^(D),  B_i          (AB^(j): A with column j taken from B)

so row `r` belongs to base point `r // (D + 2)`, and rows `start:stop` need only the base
points `start // (D + 2)` to `(stop - 1) // (D + 2)`: `qmc.Sobol.fast_forward` skips the
ones before. A chunk of a sweep is generated without the rest of the design.

Unit coordinates are mapped onto the box like every other sweep method: uniform in the
range, or uniform in `log` for a `scale = "log"` range, or one of the listed values.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from iblf_jax.sweep.saltelli import check_saltelli, rows_per_base, saltelli_unit

__all__ = ["check_saltelli", "rows_per_base", "saltelli_columns", "saltelli_unit"]


def saltelli_columns(
    vary: Mapping, samples: int, seed: int, start: int = 0, stop: int | None = None
) -> dict[str, np.ndarray]:
    """Rows `start:stop` of the design on the `[sweep.vary]` box, one float64 column each.

    `vary` holds the specs of `iblf_jax.sweep.sampling.parse_vary`, in column order.
    """
    from iblf_jax.sweep.sampling import _map_column  # the mapping every sweep method uses

    d = len(vary)
    samples = check_saltelli(d, samples)
    stop = samples if stop is None else min(stop, samples)
    unit = saltelli_unit(d, seed, start, stop)
    return {name: _map_column(spec, unit[:, k]) for k, (name, spec) in enumerate(vary.items())}
