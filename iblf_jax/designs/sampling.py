"""Designs over a `[sweep.vary]` box: parameter samples, whole or chunk by chunk
(docs/design.md §5.5).

Pure numpy + ``scipy.stats.qmc`` (imported by the methods that draw with it: checking a
design imports no scipy); no JAX and no I/O. :func:`draw_samples` turns the specs
of :func:`iblf_jax.designs.vary.parse_vary` into one float64 column per parameter, all of
the same length ``N``, with one of five methods:

- ``"grid"``: the Cartesian product of every parameter's points (first parameter slowest);
- ``"random"``: i.i.d. uniform points from ``numpy.random.default_rng(seed)``;
- ``"lhs"``: a Latin hypercube, exactly one point per stratum ``[j/N, (j+1)/N)`` per dimension;
- ``"sobol"``: a scrambled Sobol' sequence (balanced when ``N`` is a power of two);
- ``"saltelli"``: the design of Sobol' indices (:mod:`iblf_jax.designs.saltelli`).

Every method is deterministic given its inputs: the same call returns bitwise identical
arrays; :func:`draw_chunk` returns rows of them without drawing the others.
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any

import numpy as np

from iblf_jax.designs.saltelli import check_saltelli, saltelli_unit
from iblf_jax.designs.vary import Choice, Range, VarySpec, vary_key
from iblf_jax.errors import IblfError
from iblf_jax.schema.values import is_integer

__all__ = [
    "METHODS",
    "check_design",
    "design_bytes",
    "draw_chunk",
    "draw_samples",
    "grid_size",
    "sobol_rows",
]

METHODS: tuple[str, ...] = ("grid", "random", "lhs", "sobol", "saltelli")


# --------------------------------------------------------------------------- grid


def _grid_count(name: str, spec: VarySpec) -> int:
    """Number of grid points a spec contributes; a :class:`Range` needs ``count``."""
    if isinstance(spec, Choice):
        return len(spec.values)
    if spec.count is None:
        raise IblfError(
            f"{vary_key(name, 'count')}: method 'grid' needs a point count for the range "
            f"[{spec.low!r}, {spec.high!r}], e.g. count = 5"
        )
    return spec.count


def grid_size(vary: dict[str, VarySpec]) -> int:
    """Number of grid points: the product of every parameter's count (1 when empty)."""
    return math.prod(_grid_count(name, spec) for name, spec in vary.items())


def _grid_axis(name: str, spec: VarySpec) -> np.ndarray:
    """The 1-D points one parameter contributes to the grid."""
    if isinstance(spec, Choice):
        return np.asarray(spec.values, dtype=np.float64)
    count = _grid_count(name, spec)
    log = spec.scale == "log"
    if count == 1:
        mid = math.sqrt(spec.low * spec.high) if log else 0.5 * (spec.low + spec.high)
        return np.array([mid], dtype=np.float64)
    space = np.geomspace if log else np.linspace
    return space(spec.low, spec.high, count, dtype=np.float64)


def _draw_grid(vary: dict[str, VarySpec], samples: int | None) -> dict[str, np.ndarray]:
    """Cartesian product in dict order, first parameter slowest (like ``itertools.product``)."""
    size = grid_size(vary)
    if samples is not None and samples != size:
        raise IblfError(
            f"sweep.samples = {samples!r} does not match the grid size {size} "
            "(the product of the vary counts); leave samples out or set it to the grid size"
        )
    axes = [_grid_axis(name, spec) for name, spec in vary.items()]
    mesh = np.meshgrid(*axes, indexing="ij")
    return {name: np.ascontiguousarray(m.ravel()) for name, m in zip(vary, mesh, strict=True)}


# --------------------------------------------------------------------------- unit cube


def _unit_random(n: int, d: int, seed: int) -> np.ndarray:
    """i.i.d. uniform points in ``[0, 1)^d``."""
    return np.random.default_rng(seed).random((n, d))


def _unit_lhs(n: int, d: int, seed: int) -> np.ndarray:
    """A Latin hypercube: one point per stratum ``[j/n, (j+1)/n)`` in every dimension."""
    from scipy.stats import qmc

    return qmc.LatinHypercube(d, seed=seed).random(n)


def _unit_sobol(n: int, d: int, seed: int) -> np.ndarray:
    """The first ``n`` points of a scrambled Sobol' sequence."""
    from scipy.stats import qmc

    engine = qmc.Sobol(d, scramble=True, seed=seed)
    m = n.bit_length() - 1
    if n == 1 << m:
        return engine.random_base2(m)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*balance properties.*", category=UserWarning)
        return engine.random(n)


_UNIT_CUBE = {"random": _unit_random, "lhs": _unit_lhs, "sobol": _unit_sobol}


def _map_column(spec: VarySpec, u: np.ndarray) -> np.ndarray:
    """Map unit coordinates ``u`` in ``[0, 1)`` onto a spec's values (float64)."""
    if isinstance(spec, Choice):
        values = np.asarray(spec.values, dtype=np.float64)
        idx = np.minimum(np.floor(u * len(values)).astype(np.int64), len(values) - 1)
        return values[idx]
    if spec.scale == "log":
        lo, hi = math.log(spec.low), math.log(spec.high)
        x = np.exp(lo + u * (hi - lo))
    else:
        x = spec.low + u * (spec.high - spec.low)
    # Rounding in exp/log (or in low + u * width) must not step outside the range.
    return np.clip(x, spec.low, spec.high)


def _check_samples(method: str, samples: Any) -> int:
    """A sample count for the random/lhs/sobol methods: a positive int."""
    if not is_integer(samples) or samples < 1:
        raise IblfError(
            f"sweep.samples = {samples!r}: method '{method}' needs a positive integer sample count"
        )
    return int(samples)


def _reject_counts(method: str, vary: dict[str, VarySpec]) -> None:
    """``count`` is a grid-only field; reject it under the other methods."""
    for name, spec in vary.items():
        if isinstance(spec, Range) and spec.count is not None:
            raise IblfError(
                f"{vary_key(name, 'count')} = {spec.count!r}: count is only used by method "
                f"'grid', not by '{method}'; remove it or set sweep.method = 'grid'"
            )


def check_design(vary: dict[str, VarySpec], method: str, samples: int | None) -> int:
    """Validate a method against its vary specs without drawing; returns the sample count.

    The errors are those of :func:`draw_samples`, so a config fails at load time.
    """
    if method not in METHODS:
        raise IblfError(f"sweep.method = {method!r}: must be one of {list(METHODS)}")
    if method == "saltelli":  # Sobol' indices' design (iblf_jax.sensitivity): N (D + 2) rows
        _reject_counts(method, vary)
        return check_saltelli(len(vary), samples)
    if method != "grid":
        _reject_counts(method, vary)
        return _check_samples(method, samples)
    size = grid_size(vary)
    if samples is not None and vary and samples != size:
        raise IblfError(
            f"sweep.samples = {samples!r} does not match the grid size {size} "
            "(the product of the vary counts); leave samples out or set it to the grid size"
        )
    return size if vary or samples is None else samples


def draw_samples(
    vary: dict[str, VarySpec], method: str, samples: int | None, seed: int
) -> dict[str, np.ndarray]:
    """Draw one float64 column per varied parameter, all of the same length ``N``.

    Args:
        vary: specs from :func:`parse_vary`, in column order.
        method: ``"grid"``, ``"random"``, ``"lhs"`` or ``"sobol"``.
        samples: ``N``. For ``"grid"`` it must be ``None`` or equal :func:`grid_size`;
            for the other methods a positive int.
        seed: seeds the random/lhs/sobol generators (unused by ``"grid"``).

    Returns:
        Parameter name -> array of shape ``(N,)``; ``{}`` when ``vary`` is empty (the
        caller then runs ``N`` copies of the defaults).

    Raises:
        IblfError: for an unknown method, a bad sample count, a grid range without
            ``count`` or a ``count`` under a non-grid method.
    """
    if method not in METHODS:
        raise IblfError(f"sweep.method = {method!r}: must be one of {list(METHODS)}")
    if method == "saltelli":
        return draw_chunk(vary, method, samples, seed, 0, check_design(vary, method, samples))
    if method != "grid":
        n = _check_samples(method, samples)
    if not vary:
        return {}
    if method == "grid":
        return _draw_grid(vary, samples)
    _reject_counts(method, vary)
    unit = _UNIT_CUBE[method](n, len(vary), seed)
    return {name: _map_column(spec, unit[:, j]) for j, (name, spec) in enumerate(vary.items())}


# --------------------------------------------------------------------------- chunks


def _random_rows(d: int, seed: int, start: int, stop: int) -> np.ndarray:
    """Rows `start:stop` of `_unit_random(n, d, seed)`: PCG64 skipped ahead, no earlier rows.

    `Generator.random` takes one 64-bit draw per double, row-major, so row `r` starts at
    draw `r d`.
    """
    bits = np.random.PCG64(seed)
    bits.advance(start * d)
    return np.random.Generator(bits).random((stop - start, d))


def sobol_rows(d: int, seed: int, start: int, stop: int) -> np.ndarray:
    """Rows `start:stop` of `_unit_sobol(n, d, seed)`: the sequence fast-forwarded."""
    from scipy.stats import qmc

    engine = qmc.Sobol(d, scramble=True, seed=seed)
    if start:
        engine.fast_forward(start)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*balance properties.*", category=UserWarning)
        return engine.random(stop - start)


@functools.lru_cache(maxsize=2)
def _lhs_whole(n: int, d: int, seed: int) -> np.ndarray:
    # A Latin hypercube's strata are permutations of all n rows: no row is known without
    # the whole design. Held once per process (n d floats; the sweep's size guard counts it).
    out = _unit_lhs(n, d, seed)
    out.setflags(write=False)
    return out


def draw_chunk(
    vary: dict[str, VarySpec], method: str, samples: int | None, seed: int, start: int, stop: int
) -> dict[str, np.ndarray]:
    """Rows `start:stop` of :func:`draw_samples`, equal to them bit for bit.

    Memory and work are those of the chunk alone for ``"grid"`` (index arithmetic),
    ``"random"`` (the generator skipped ahead) and ``"sobol"`` (the sequence
    fast-forwarded); ``"lhs"`` builds its whole design once per process and slices it.
    """
    n = check_design(vary, method, samples)
    if not 0 <= start <= stop <= n:
        raise IblfError(f"rows {start}:{stop} outside a design of {n} samples")
    if not vary:
        return {}
    names, specs = list(vary), list(vary.values())
    if method == "grid":
        axes = [_grid_axis(name, spec) for name, spec in vary.items()]
        idx = np.unravel_index(np.arange(start, stop), [len(a) for a in axes])
        return {name: a[i] for name, a, i in zip(names, axes, idx, strict=True)}
    d = len(vary)
    if method == "random":
        unit = _random_rows(d, seed, start, stop)
    elif method == "sobol":
        unit = sobol_rows(d, seed, start, stop)
    elif method == "saltelli":
        unit = saltelli_unit(d, seed, start, stop)
    else:
        unit = _lhs_whole(n, d, seed)[start:stop]
    return {
        name: _map_column(spec, unit[:, j])
        for j, (name, spec) in enumerate(zip(names, specs, strict=True))
    }


def design_bytes(vary: dict[str, VarySpec], method: str, samples: int | None) -> int:
    """Host memory a design holds beyond one chunk (only ``"lhs"`` holds all its rows)."""
    if method != "lhs" or not vary:
        return 0
    n = check_design(vary, method, samples)
    return 3 * 8 * n * len(vary)  # the design, scipy's permutations and its jitter
