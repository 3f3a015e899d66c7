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

import numbers
import warnings
from collections.abc import Mapping

import numpy as np
from scipy.stats import qmc

__all__ = ["check_saltelli", "rows_per_base", "saltelli_columns", "saltelli_unit"]


def rows_per_base(d: int) -> int:
    """Rows of the design per base point: `A`, the `D` mixed rows `AB^(j)`, `B`."""
    return d + 2


def _is_power_of_two(n: int) -> bool:
    return n >= 1 and n & (n - 1) == 0


def check_saltelli(d: int, samples: object) -> int:
    """Validate a Saltelli sample count `N (D + 2)`, `N` a power of two >= 2; returns it."""
    per = rows_per_base(d)
    ok = isinstance(samples, numbers.Integral) and not isinstance(samples, bool | np.bool_)
    base = int(samples) // per if ok else 0
    if not ok or samples % per or not _is_power_of_two(base) or base < 2:
        raise ValueError(
            f"sweep.samples = {samples!r}: method 'saltelli' over {d} varied parameters needs "
            f"N * {per} rows with N a power of two >= 2 (e.g. {256 * per} for N = 256)"
        )
    return int(samples)


def saltelli_unit(d: int, seed: int, start: int, stop: int) -> np.ndarray:
    """Rows `start:stop` of the design in the unit cube, shape `(stop - start, d)`."""
    if not 0 <= start <= stop:
        raise ValueError(f"rows {start}:{stop}: need 0 <= start <= stop")
    per = rows_per_base(d)
    first, last = start // per, -(-stop // per)  # base points covering the rows
    engine = qmc.Sobol(2 * d, scramble=True, seed=seed)
    if first:  # fast_forward(0) is an error in scipy
        engine.fast_forward(first)
    with warnings.catch_warnings():  # a chunk need not be a power of two long
        warnings.filterwarnings("ignore", message=".*balance properties.*", category=UserWarning)
        base = engine.random(last - first)
    a, b = base[:, :d], base[:, d:]
    block = np.repeat(a[:, None, :], per, axis=1)  # (points, D + 2, D): every row A_i first
    j = np.arange(d)
    block[:, 1 + j, j] = b[:, j]  # AB^(j): column j of B
    block[:, -1] = b
    rows = block.reshape(-1, d)
    return rows[start - first * per : stop - first * per]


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
