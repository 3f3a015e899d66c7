"""Confidence intervals of a binomial proportion: `k` failures in `n` independent samples.

- `clopper_pearson`: the exact interval (Clopper and Pearson 1934), the quantiles of Beta
  distributions; its coverage is at least the nominal level for every `p` (conservative).
- `wilson`: the score interval (Wilson 1927); its coverage is close to nominal on
  average, and it never leaves `[0, 1]`.

With `k = 0` the exact upper bound is `1 - (alpha / 2)^(1 / n)` (about `3.7 / n` at
95 %, two-sided): "0 of 4096 failed" means "below 9.0e-4 at 95 %", not "never".
"""

from __future__ import annotations

import math
from typing import NamedTuple

from scipy import special, stats

from iblf_jax.errors import IblfError

METHODS = ("clopper-pearson", "wilson")


class Interval(NamedTuple):
    estimate: float  # k / n
    low: float
    high: float
    level: float  # e.g. 0.95
    method: str


def _check(k: int, n: int, level: float) -> None:
    if not (isinstance(n, int) and n >= 1):
        raise IblfError(f"n = {n!r}: must be an integer >= 1")
    if not (isinstance(k, int) and 0 <= k <= n):
        raise IblfError(f"k = {k!r}: must be an integer in [0, n = {n}]")
    if not 0.0 < level < 1.0:
        raise IblfError(f"level = {level!r}: must be in (0, 1)")


def clopper_pearson(k: int, n: int, level: float = 0.95) -> Interval:
    """The exact two-sided interval: `Beta(alpha/2; k, n-k+1)` to `Beta(1-alpha/2; k+1, n-k)`."""
    k, n = int(k), int(n)
    _check(k, n, level)
    alpha = 1.0 - level
    low = 0.0 if k == 0 else float(special.betaincinv(k, n - k + 1, alpha / 2))
    high = 1.0 if k == n else float(special.betaincinv(k + 1, n - k, 1 - alpha / 2))
    return Interval(k / n, low, high, level, "clopper-pearson")


def wilson(k: int, n: int, level: float = 0.95) -> Interval:
    """The Wilson score interval, `(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`."""
    k, n = int(k), int(n)
    _check(k, n, level)
    z = float(stats.norm.ppf(0.5 + level / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return Interval(p, max(0.0, centre - half), min(1.0, centre + half), level, "wilson")


def interval(k: int, n: int, level: float = 0.95, method: str = "clopper-pearson") -> Interval:
    """The interval of `method` (`METHODS`)."""
    if method == "clopper-pearson":
        return clopper_pearson(k, n, level)
    if method == "wilson":
        return wilson(k, n, level)
    raise IblfError(f"interval method {method!r}: allowed values are {', '.join(METHODS)}")


def describe(iv: Interval, k: int, n: int) -> str:
    """`"3 of 4096 (7.3e-04; 95 % interval 1.5e-04 .. 2.1e-03, Clopper-Pearson)"`, and
    `"0 of 4096: below 9.0e-04 at 95 %"` when nothing failed."""
    pct = f"{100 * iv.level:g} %"
    name = "Clopper-Pearson" if iv.method == "clopper-pearson" else "Wilson"
    if k == 0:
        return f"0 of {n}: below {iv.high:.3g} at {pct} ({name}, two-sided)"
    return (f"{k} of {n} ({iv.estimate:.3g}; {pct} interval {iv.low:.3g} .. {iv.high:.3g}, "
            f"{name})")  # fmt: skip
