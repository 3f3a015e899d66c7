"""Saltelli's design in the unit cube, one chunk at a time: a sweep design method.

The design is SALib's (`SALib.sample.sobol.sample` without second order): a scrambled
Sobol' sequence in `2 D` dimensions gives, for base point `i`, two points `A_i` (the first
`D` coordinates) and `B_i` (the last `D`); its `D + 2` rows are, in this order,

    A_i,  AB_i^(1), ..., AB_i^(D),  B_i          (AB^(j): A with column j taken from B)

so row `r` belongs to base point `r // (D + 2)`, and rows `start:stop` need only the base
points `start // (D + 2)` to `(stop - 1) // (D + 2)`: `qmc.Sobol.fast_forward` skips the
ones before. Pure numpy and scipy; the analysis lives in `iblf_jax.sensitivity`.
"""

from __future__ import annotations

import warnings

import numpy as np

from iblf_jax.errors import IblfError
from iblf_jax.schema.values import is_integer

__all__ = ["check_saltelli", "rows_per_base", "saltelli_unit"]


def rows_per_base(d: int) -> int:
    """Rows of the design per base point: `A`, the `D` mixed rows `AB^(j)`, `B`."""
    return d + 2


def _is_power_of_two(n: int) -> bool:
    return n >= 1 and n & (n - 1) == 0


def check_saltelli(d: int, samples: object) -> int:
    """Validate a Saltelli sample count `N (D + 2)`, `N` a power of two >= 2; returns it."""
    per = rows_per_base(d)
    ok = is_integer(samples)
    base = int(samples) // per if ok else 0
    if not ok or samples % per or not _is_power_of_two(base) or base < 2:
        raise IblfError(
            f"sweep.samples = {samples!r}: method 'saltelli' over {d} varied parameters needs "
            f"N * {per} rows with N a power of two >= 2 (e.g. {256 * per} for N = 256)"
        )
    return int(samples)


def saltelli_unit(d: int, seed: int, start: int, stop: int) -> np.ndarray:
    """Rows `start:stop` of the design in the unit cube, shape `(stop - start, d)`."""
    from scipy.stats import qmc  # here: checking a design imports no scipy

    if not 0 <= start <= stop:
        raise IblfError(f"rows {start}:{stop}: need 0 <= start <= stop")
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
