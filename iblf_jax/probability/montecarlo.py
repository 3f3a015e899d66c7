"""Plain Monte Carlo of `P[g(x) <= c]`, `x` uniform in `[0, 1]^d`: `k` of `n` with an interval.

The c.o.v. of the estimate `k / n` is `sqrt((1 - P) / (n P))`: a c.o.v. of 0.1 at
`P = 1e-3` needs about `10^5` samples, at `P = 1e-6` about `10^8`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from iblf_jax.errors import IblfError
from iblf_jax.intervals import Interval, interval


@dataclass(frozen=True)
class MonteCarloResult:
    estimate: float
    cov: float  # sqrt((1 - p) / (n p)) at the estimate (inf when nothing failed)
    failed: int  # k
    simulations: int  # n
    interval: Interval
    failures: np.ndarray  # (k, d) unit points with g <= c
    failure_values: np.ndarray


def cov_of(p: float, n: int) -> float:
    """The c.o.v. of a plain Monte Carlo estimate of `p` from `n` samples."""
    return math.sqrt((1.0 - p) / (n * p)) if p > 0 else math.inf


def samples_for_cov(p: float, cov: float) -> float:
    """Samples plain Monte Carlo needs for c.o.v. `cov` at probability `p` (one where
    every sample fails, `p = 1`; none reach a c.o.v. of 0 below that, nor any at `p = 0`)."""
    if p >= 1.0:
        return 1.0
    if p <= 0.0 or cov <= 0.0:
        return math.inf
    return (1.0 - p) / (p * cov * cov)


def montecarlo(
    g: Callable[[np.ndarray], np.ndarray],
    dim: int,
    n: int,
    *,
    threshold: float = 0.0,
    seed: int = 0,
    batch: int = 1024,
    level: float = 0.95,
    method: str = "clopper-pearson",
    progress: Callable[[int, int], None] | None = None,
) -> MonteCarloResult:
    """`n` i.i.d. uniform points (numpy `default_rng(seed)`, drawn `batch` at a time: the
    same points whatever the batch), `g` on each batch; `progress(done, failed)`."""
    if n < 1:
        raise IblfError(f"n = {n!r}: must be >= 1")
    rng = np.random.default_rng(seed)
    pts, vals, done = [], [], 0
    while done < n:
        m = min(batch, n - done)
        x = rng.uniform(size=(m, dim))
        v = np.asarray(g(x), dtype=np.float64).reshape(m)
        fail = v <= threshold  # NaN is never a failure
        pts.append(x[fail])
        vals.append(v[fail])
        done += m
        if progress is not None:
            progress(done, sum(len(a) for a in vals))
    failures, values = np.concatenate(pts), np.concatenate(vals)
    k = len(values)
    return MonteCarloResult(k / n, cov_of(k / n, n), k, n, interval(k, n, level, method),
                            failures, values)  # fmt: skip
