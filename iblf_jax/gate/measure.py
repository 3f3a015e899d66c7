"""What a rule measures on a sweep's rows: the value, its interval, the value the rule
is judged on and the sample that decides it (pure functions of a table, no I/O).

- the worst of a metric: its minimum (a margin) or maximum (an error), ties to the
  first `sample_id`; no interval (a worst case is not an estimate); a sample without a
  value (NaN: failed before the metric was defined) is the worst of all;
- a quantile `qNN`: the value of a sample (the inverted empirical CDF, no
  interpolation), with the distribution-free 95 % interval of order statistics;
- `feasible`, `failed`: the fraction with its exact (Clopper-Pearson) 95 % interval,
  judged on its pessimistic end (the lower end of `feasible`, the upper of `failed`);
- `count.STATUS`: the count itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from iblf_jax.intervals import clopper_pearson
from iblf_jax.schema.expect import LEVEL, Rule, is_margin
from iblf_jax.status import OK_LABEL


@dataclass(frozen=True)
class Measure:
    """A rule's quantity on one table of rows."""

    value: float  # the point value (NaN: nothing to measure)
    judged: float  # the value the rule is judged on (an interval's end for a fraction)
    low: float = math.nan  # the 95 % interval, when the quantity has one
    high: float = math.nan
    n: int = 0  # the samples it is measured over
    sample: int | None = None  # the sample_id that decides it (a metric's worst, a quantile)
    note: str = ""  # how it was measured, in words

    @property
    def has_interval(self) -> bool:
        return not (math.isnan(self.low) and math.isnan(self.high))


def pool(rows: pd.DataFrame, rule: Rule) -> pd.DataFrame:
    """The rows a metric rule is measured over (all, or the `ok` ones)."""
    return rows if rule.pool == "all" else rows[rows["status"] == OK_LABEL]


def failed_mask(rows: pd.DataFrame, status: str) -> np.ndarray:
    s = rows["status"].to_numpy()
    return s != OK_LABEL if status == "failed" else s == status


def quantile_interval(sorted_values: np.ndarray, q: float, level: float = LEVEL):
    """The distribution-free interval of the `q` quantile: order statistics `x_(l)`,
    `x_(u)` with `P(x_(l) <= xi_q <= x_(u)) >= level` (binomial counts below `xi_q`);
    an end beyond the sample is infinite."""
    from scipy import stats

    n, alpha = len(sorted_values), 1 - level
    lo = int(stats.binom.ppf(alpha / 2, n, q))  # x_(lo), 1-based; 0: no lower bound
    hi = int(stats.binom.ppf(1 - alpha / 2, n, q)) + 1
    low = -math.inf if lo < 1 else float(sorted_values[lo - 1])
    high = math.inf if hi > n else float(sorted_values[hi - 1])
    return low, high


def measure(rule: Rule, rows: pd.DataFrame) -> Measure:
    """The quantity of `rule` (a sweep rule) on `rows` (sorted by `sample_id`)."""
    if rule.kind in ("feasible", "failed"):
        n = len(rows)
        k = int((rows["status"] == OK_LABEL).sum())
        k = k if rule.kind == "feasible" else n - k
        iv = clopper_pearson(k, n, LEVEL)
        end = iv.low if rule.kind == "feasible" else iv.high
        return Measure(
            iv.estimate,
            end,
            iv.low,
            iv.high,
            n,
            note=f"{k} of {n}, judged on the {'lower' if rule.kind == 'feasible' else 'upper'} end",
        )
    if rule.kind == "count":
        k = int(failed_mask(rows, rule.status).sum())
        return Measure(float(k), float(k), n=len(rows), note=f"of {len(rows)}")
    return _metric(rule, rows)


def _metric(rule: Rule, rows: pd.DataFrame) -> Measure:
    """A metric's worst or quantile over its pool. A sample without a value (NaN: it
    failed before the metric was defined, at `t = 0` for a margin, before
    `settle_time` for a tail metric) counts as the worst value there is: it decides a
    worst-case rule, which then fails, and ranks below every margin (above every error)
    in a quantile."""
    sel = pool(rows, rule)
    values = sel[rule.metric].to_numpy(dtype=float)
    ids = sel["sample_id"].to_numpy()
    n = len(values)
    over = f"over {'all' if rule.pool == 'all' else 'ok'} samples"
    if n == 0:
        return Measure(math.nan, math.nan, n=0, note=f"no sample {over}")
    missing = np.isnan(values)
    note = over + (f", {int(missing.sum())} without a value counted as the worst" if missing.any()
                   else "")  # fmt: skip
    worst = -math.inf if is_margin(rule.metric) else math.inf
    ranked = np.where(missing, worst, values)  # a missing value is the worst
    if rule.stat == "worst":
        i = int(np.argmin(ranked) if is_margin(rule.metric) else np.argmax(ranked))
        return Measure(float(values[i]), float(values[i]), n=n, sample=int(ids[i]),
                       note=f"worst {note}")  # fmt: skip
    order = np.argsort(ranked, kind="stable")
    k = max(1, math.ceil(rule.q * n - 1e-12))  # inverted CDF: smallest x with F(x) >= q
    i = order[k - 1]
    low, high = quantile_interval(ranked[order], rule.q)
    return Measure(float(values[i]), float(values[i]), low, high, n, int(ids[i]),
                   note=f"{rule.stat} {note}")  # fmt: skip
