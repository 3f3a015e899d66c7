"""The per-parameter bin tables and the worst-case table of a sweep
(`sweep.summary.bins_table`, `worst_table`), recomputed column by column in pandas.

Ground truth: the rules of "The worst-case tables" (docs/guide/results.md), written out here on
the sample rows of small Case 1 sweeps with mixed statuses (ok, failed at t = 0, failed
mid-run before and after `settle_time`):

- bins: 8 equal bins of a range (log-spaced for `scale = "log"`), the top end in the last
  bin; one bin per distinct value for a list or a grid axis (`count`);
- per bin: `samples`, `ok_fraction`, `margin_rel_min` (minimum over all samples),
  `z1_tail_max` and `z1_tail_rms_max` (maximum over the `ok` samples), `first_to_fail`
  (the most frequent `fail_var` among the *failed* samples; "" when none failed);
- worst table, per metric: margins at their minimum over all samples, every other metric
  at its maximum over the `ok` samples, with the sample behind it.

Ties follow `sweep/summary.py`'s stated rule: a most frequent `fail_var` shared by two
names goes to the first in sort order, a worst value reached by two samples to the first
`sample_id`. Each table is checked three ways: the functions on all rows at once, the
part-by-part reduction of `summarize` (parts of 4 rows), and its parquet files.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd
import pytest

from iblf_jax import metrics as mt
from iblf_jax.config import parse_config
from iblf_jax.plants import CASE1
from iblf_jax.sweep.runner import run_sweep
from iblf_jax.sweep.summary import bins_table, summarize, worst_table

# The horizon and chunk size of tests/test_sweep.py: the batched rollout is compiled once.
# No step-size audit (it has its own tests and compiles a rollout of its own).
SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64", "record_dt": 0.01,
       "audit": 0}  # fmt: skip
CHUNK = 4
N_BINS = 8

# Ranges wide enough that some samples stay ok, some fail at t = 0 (an infeasible
# alpha_1(0): fast references need large virtual controls), some fail mid-run before
# `settle_time` and some after it (in the tail, so their tail metrics are finite).
SOBOL_VARY = {
    "k1": {"low": 0.1, "high": 4.0},
    "x1_0": {"low": -0.6, "high": 0.6},
    "yd_amp": {"low": 0.2, "high": 0.75},
    "yd_freq": {"low": 1.0, "high": 30.0, "scale": "log"},
    "uc": {"values": [6.0, 10.0, 30.0]},
}
SOBOL_SAMPLES = 48
# A grid: two grid axes (`count`, one of them log) and a list.
GRID_VARY = {
    "x1_0": {"low": -0.5, "high": 0.5, "count": 4},
    "yd_freq": {"low": 2.0, "high": 20.0, "count": 3, "scale": "log"},
    "uc": {"values": [6.0, 30.0]},
}


def _config(vary, method, samples=None, name="tables"):
    sweep = {"method": method, "seed": 3, "chunk_size": CHUNK, "vary": vary}
    if samples is not None:
        sweep["samples"] = samples
    raw = {"name": name, "plant": "case1", "params": {}, "simulation": SIM, "sweep": sweep}
    return parse_config(raw)


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    """Per sweep (48-sample Sobol, 24-sample grid): the config, the rows, and the tables
    three ways: `bins_table` / `worst_table` on all rows at once, the part-by-part
    reduction of `summarize` (parts of 4 rows), and its parquet files read back."""
    out = {}
    for key, cfg in [
        ("sobol", _config(SOBOL_VARY, "sobol", samples=SOBOL_SAMPLES)),
        ("grid", _config(GRID_VARY, "grid")),
    ]:
        folder = tmp_path_factory.mktemp(key) / "sweep"
        run_sweep(cfg, folder, quiet=True, report=False)
        rows = pd.read_parquet(folder / "samples").sort_values("sample_id")
        rows = rows.reset_index(drop=True)
        summary = summarize(folder, figures=False)
        tables = {
            "on rows": (bins_table(rows, cfg), worst_table(rows, cfg)),
            "summarize": (summary.bins, summary.worst),
            "parquet": (
                pd.read_parquet(folder / "summary_bins.parquet"),
                pd.read_parquet(folder / "summary.parquet"),
            ),
            "markdown": summary.markdown,
        }
        out[key] = (cfg, rows, tables)
    return out


WAYS = ["on rows", "summarize", "parquet"]


def _mixed(rows: pd.DataFrame) -> None:
    """The rows hold every kind of sample the tables treat differently."""
    ok = rows["status"] == "ok"
    assert 0 < ok.sum() < len(rows)
    failed = rows[~ok]
    assert (failed["t_fail"] == 0).any()  # failed at t = 0: metrics NaN
    assert ((failed["t_fail"] > 0) & (failed["t_fail"] < SIM["settle_time"])).any()
    late = failed[failed["t_fail"] > SIM["settle_time"]]  # failed in the tail: finite tail
    assert len(late) and late["z1_tail_max"].notna().all()
    assert failed["fail_var"].nunique() >= 2


# ---------------------------------------------------------------------------------------
# Independent bin tables.


def _bin_of(value: float, low: float, high: float, log: bool) -> int:
    """Which of 8 equal bins of [low, high] (in log for a log range) holds `value`; the
    top end counts in the last bin. Refuses a value within 1e-9 of an inner edge (it
    could fall either way by rounding, and the test would not be about the rule)."""
    if log:
        value, low, high = math.log(value), math.log(low), math.log(high)
    pos = (value - low) / (high - low) * N_BINS
    assert -1e-12 <= pos <= N_BINS + 1e-12
    assert abs(pos - round(pos)) > 1e-9 or round(pos) in (0, N_BINS), (value, pos)
    return min(math.floor(pos), N_BINS - 1)


def _edge(low: float, high: float, j: int, log: bool) -> float:
    if log:
        return math.exp(math.log(low) + (math.log(high) - math.log(low)) * j / N_BINS)
    return low + (high - low) * j / N_BINS


def _modes(values) -> set[str]:
    counts = pd.Series(list(values)).value_counts()
    return set(counts[counts == counts.max()].index) if len(counts) else {""}


def expected_bins(rows: pd.DataFrame, vary: dict) -> list[dict]:
    """One record per (parameter, bin), in the order of the config's vary table;
    `first_to_fail` is the set of tied most frequent names."""
    out = []
    for name, entry in vary.items():
        if "values" in entry or "count" in entry:
            groups = [(v, v, rows[rows[name] == v]) for v in sorted(set(rows[name]))]
            if "values" in entry:
                assert {g[0] for g in groups} == set(entry["values"])
            else:
                assert len(groups) == entry["count"]
        else:
            log = entry.get("scale") == "log"
            low, high = entry["low"], entry["high"]
            which = np.array([_bin_of(v, low, high, log) for v in rows[name]])
            groups = [
                (_edge(low, high, b, log), _edge(low, high, b + 1, log), rows[which == b])
                for b in range(N_BINS)
            ]
        for lo, hi, g in groups:
            ok = g[g["status"] == "ok"]
            failed = g[g["status"] != "ok"]
            margins = [v for v in g["margin_rel_min"] if not math.isnan(v)]
            tails = [v for v in ok["z1_tail_max"] if not math.isnan(v)]
            rms = [v for v in ok["z1_tail_rms"] if not math.isnan(v)]
            out.append(
                {
                    "parameter": name,
                    "bin_low": lo,
                    "bin_high": hi,
                    "samples": len(g),
                    "ok_fraction": len(ok) / len(g) if len(g) else math.nan,
                    "margin_rel_min": min(margins) if margins else math.nan,
                    "z1_tail_max": max(tails) if tails else math.nan,
                    "z1_tail_rms_max": max(rms) if rms else math.nan,
                    "first_to_fail": _modes(failed["fail_var"]),
                    "rows": g,  # not a column: the samples of the bin
                }
            )
    return out


def _same(got, want) -> bool:
    """Floats equal to rounding, NaN equal to NaN."""
    got, want = float(got), float(want)
    if math.isnan(want):
        return math.isnan(got)
    return got == pytest.approx(want, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("way", WAYS)
@pytest.mark.parametrize("key", ["sobol", "grid"])
def test_bins_table_recomputed(sweeps, key, way):
    """Every row and column of the bin table against the rules, on mixed statuses."""
    _, rows, tables = sweeps[key]
    _mixed(rows)
    vary = SOBOL_VARY if key == "sobol" else GRID_VARY
    got = tables[way][0]
    want = expected_bins(rows, vary)
    assert list(got.columns) == [c for c in want[0] if c != "rows"]
    assert len(got) == len(want)
    assert list(got["parameter"]) == [w["parameter"] for w in want]
    for (_, g), w in zip(got.iterrows(), want, strict=True):
        where = (w["parameter"], w["bin_low"])
        for col in ("bin_low", "bin_high", "ok_fraction", "margin_rel_min", "z1_tail_max",
                    "z1_tail_rms_max"):  # fmt: skip
            assert _same(g[col], w[col]), (where, col, g[col], w[col])
        assert int(g["samples"]) == w["samples"], where
        # ties go to the name first in sort order (`summary.BinStats`)
        assert g["first_to_fail"] == min(w["first_to_fail"]), (where, g["first_to_fail"], w)
    # every sample is in exactly one bin of each parameter
    for name in vary:
        assert got.loc[got["parameter"] == name, "samples"].sum() == len(rows)


@pytest.mark.parametrize("key", ["sobol", "grid"])
def test_bins_data_tell_the_rules_apart(sweeps, key):
    """The sweeps can tell a right table from a plausible wrong one: in some bin the most
    frequent `fail_var` over all samples ("" for the ok ones) is not the one over the
    failed samples, and the largest tail error over all samples is not the one over ok."""
    _, rows, _ = sweeps[key]
    vary = SOBOL_VARY if key == "sobol" else GRID_VARY
    wrong_mode = wrong_tail = 0
    for w in expected_bins(rows, vary):
        g = w["rows"]
        failed = g[g["status"] != "ok"]
        if len(failed) and not (_modes(g["fail_var"]) & w["first_to_fail"]):
            wrong_mode += 1
        tails = g["z1_tail_max"].dropna()
        if len(tails) and not _same(tails.max(), w["z1_tail_max"]):
            wrong_tail += 1
    assert wrong_mode >= 1 and wrong_tail >= 1, (wrong_mode, wrong_tail)


# ---------------------------------------------------------------------------------------
# Independent worst-case table.


@pytest.mark.parametrize("way", WAYS)
@pytest.mark.parametrize("key", ["sobol", "grid"])
def test_worst_table_recomputed(sweeps, key, way):
    """Every row of the worst-case table: the worst value (margins: minimum over all
    samples; the rest: maximum over the ok samples), the first sample (by `sample_id`)
    that reaches it, and that sample's status, fail_var and varied parameters."""
    _, rows, tables = sweeps[key]
    _mixed(rows)
    vary = SOBOL_VARY if key == "sobol" else GRID_VARY
    got = tables[way][1].set_index("metric")
    names = mt.metric_names(CASE1, "iblf")
    assert list(got.index) == list(names)
    assert list(got.columns) == ["worst", "over", "sample_id", "status", "fail_var", *vary]
    by_id = rows.set_index("sample_id")
    pool_matters = 0
    for metric in names:
        margin = metric.startswith("margin_")
        pool = rows if margin else rows[rows["status"] == "ok"]
        values = pool[metric].dropna()
        g = got.loc[metric]
        assert g["over"] == ("all" if margin else "ok"), metric
        assert len(values), metric  # every metric has a value on these rows
        worst = values.min() if margin else values.max()
        assert _same(g["worst"], worst), (metric, g["worst"], worst)
        sid = int(g["sample_id"])
        assert sid == pool.loc[pool[metric] == worst, "sample_id"].min(), (metric, sid)
        row = by_id.loc[sid]
        assert g["status"] == row["status"] and g["fail_var"] == row["fail_var"], metric
        for p in vary:
            assert float(g[p]) == float(row[p]), (metric, p)
        # the other pool (ok only for a margin, all samples for the rest) would differ
        other = rows[rows["status"] == "ok"][metric] if margin else rows[metric]
        other = other.dropna()
        if len(other) and not _same(other.min() if margin else other.max(), worst):
            pool_matters += 1
    assert pool_matters >= 3  # on these rows, the choice of pool shows in several rows


@pytest.mark.parametrize("key", ["sobol", "grid"])
def test_the_first_quantity_to_cross_line(sweeps, key):
    """summary.md's line "First quantity to cross, among failed samples": each `fail_var`
    with its count over the failed samples only, the commonest first."""
    _, rows, tables = sweeps[key]
    counts = rows.loc[rows["status"] != "ok", "fail_var"].value_counts()
    assert counts.nunique() >= 2  # the order is not decided by ties alone
    line = [s for s in tables["markdown"].splitlines() if s.startswith("First quantity to cross")]
    assert len(line) == 1
    got = [(name, int(c)) for name, c in re.findall(r"`([^`]*)` (\d+)", line[0])]
    assert dict(got) == counts.to_dict() and len(got) == len(counts)
    assert [c for _, c in got] == sorted(counts, reverse=True)
