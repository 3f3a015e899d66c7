"""Saltelli's design for Sobol' indices over a `[sweep.vary]` box, one chunk at a time.

The unit-cube rows (SALib's order, row `r` in base point `r // (D + 2)`) come from
`iblf_jax.sweep.saltelli`, a sweep design method like the others; this module maps them
onto the box. Unit coordinates are mapped like every other sweep method: uniform in the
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
