"""Worst-case tables of a sweep folder: `DIR/summary.md`, `summary.parquet`, `summary_bins.parquet`.

Reads the store only (never the runner) and works on a partly finished sweep. Memory is
bounded whatever the sample count: the tables are reduced part by part (`WorstCases`,
`BinStats`: every column is a count, a minimum, a maximum or a tally, so reducing part
by part gives exactly the table of all rows at once), and the figures plot at most
`FIGURE_ROWS` samples (every k-th `sample_id` beyond that; the per-bin lines still come
from all samples).
"""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.config import Config
from iblf_jax.designs.vary import Choice, Range
from iblf_jax.errors import IblfError
from iblf_jax.files import beside, shell_line, simulate_line, write_atomic, write_text_atomic
from iblf_jax.status import OK_LABEL
from iblf_jax.sweep.plan import SweepPlan
from iblf_jax.sweep.store import Store

N_BINS = 8
FIGURE_ROWS = 50_000
MAIN_METRICS = ("margin_rel_min", "z1_tail_max", "z1_tail_rms", "u_abs_max")


@dataclass(frozen=True)
class Summary:
    markdown: str
    worst: pd.DataFrame  # one row per metric: its worst value and the sample behind it
    bins: pd.DataFrame  # per varied parameter and bin: counts, feasibility, worst values
    rows: pd.DataFrame  # the sample rows the figures show (all of them up to FIGURE_ROWS)
    headline: str = ""  # a few lines for the terminal


def is_margin(metric: str) -> bool:
    """Margins are worst at their minimum, over all samples; errors at their maximum, over
    the samples that stayed `ok` (a failed sample's tracking error says little)."""
    return metric.startswith("margin_")


# ---------------------------------------------------------------- reductions, part by part


@dataclass
class WorstCases:
    """The worst value of every metric and the sample behind it, reduced part by part.

    Ties keep the first sample in `sample_id` order (parts are added in that order).
    """

    metrics: tuple[str, ...]
    varied: tuple[str, ...]
    best: dict = field(default_factory=dict)  # metric -> (value, row dict)

    def add(self, rows: pd.DataFrame) -> WorstCases:
        ok = rows["status"] == OK_LABEL
        for metric in self.metrics:
            pool = rows if is_margin(metric) else rows[ok]
            values = pool[metric].dropna()
            if not len(values):
                continue
            idx = values.idxmin() if is_margin(metric) else values.idxmax()
            value = float(values[idx])
            old = self.best.get(metric)
            if old is None or (value < old[0] if is_margin(metric) else value > old[0]):
                r = rows.loc[idx]
                rec = {"sample_id": int(r["sample_id"]), "status": r["status"],
                       "fail_var": r["fail_var"]}  # fmt: skip
                rec.update({p: float(r[p]) for p in self.varied})
                self.best[metric] = (value, rec)
        return self

    def table(self) -> pd.DataFrame:
        out = []
        for metric in self.metrics:
            over = "all" if is_margin(metric) else OK_LABEL
            rec = {"metric": metric, "worst": np.nan, "over": over}
            if metric in self.best:
                value, row = self.best[metric]
                rec.update(worst=value, **row)
            out.append(rec)
        return pd.DataFrame(out)


def _edges(spec) -> np.ndarray | None:
    if isinstance(spec, Choice) or (isinstance(spec, Range) and spec.count is not None):
        return None  # one bin per distinct value
    if spec.scale == "log":
        return np.geomspace(spec.low, spec.high, N_BINS + 1)
    return np.linspace(spec.low, spec.high, N_BINS + 1)


@dataclass
class _Bin:
    samples: int = 0
    ok: int = 0
    margin: float = np.nan
    tail: float = np.nan
    tail_rms: float = np.nan
    fail_vars: Counter = field(default_factory=Counter)


def _nanmin(a: float, b) -> float:
    return float(np.fmin(a, b))


def _nanmax(a: float, b) -> float:
    return float(np.fmax(a, b))


@dataclass
class BinStats:
    """Per varied parameter and bin: samples, ok fraction, worst margin (all samples),
    worst tail errors (ok samples), the commonest first quantity to cross (failed samples;
    ties go to the name first in sort order)."""

    vary: dict
    stats: dict = field(default_factory=dict)  # (name, key) -> _Bin, key: bin index or value

    def add(self, rows: pd.DataFrame) -> BinStats:
        ok = (rows["status"] == OK_LABEL).to_numpy()
        for name, spec in self.vary.items():
            edges = _edges(spec)
            if edges is None:
                keys = rows[name].to_numpy()
            else:
                keys = np.clip(np.searchsorted(edges, rows[name], side="right") - 1, 0, N_BINS - 1)
            for key in np.unique(keys):
                sel = keys == key
                g, gok = rows[sel], rows[sel & ok]
                b = self.stats.setdefault((name, key.item()), _Bin())
                b.samples += int(sel.sum())
                b.ok += int((sel & ok).sum())
                b.margin = _nanmin(b.margin, g["margin_rel_min"].min())
                b.tail = _nanmax(b.tail, gok["z1_tail_max"].max())
                b.tail_rms = _nanmax(b.tail_rms, gok["z1_tail_rms"].max())
                b.fail_vars.update(rows.loc[sel & ~ok, "fail_var"].tolist())
        return self

    def table(self) -> pd.DataFrame:
        out = []
        for name, spec in self.vary.items():
            edges = _edges(spec)
            if edges is None:
                keys = sorted(k for (n, k) in self.stats if n == name)
                bounds = [(k, k, k) for k in keys]
            else:
                bounds = [(b, edges[b], edges[b + 1]) for b in range(N_BINS)]
            for key, low, high in bounds:
                b = self.stats.get((name, key), _Bin())
                first = ""
                if b.fail_vars:
                    top = max(b.fail_vars.values())
                    first = min(k for k, v in b.fail_vars.items() if v == top)
                out.append({
                    "parameter": name, "bin_low": float(low), "bin_high": float(high),
                    "samples": b.samples, "ok_fraction": b.ok / b.samples if b.samples else np.nan,
                    "margin_rel_min": b.margin, "z1_tail_max": b.tail,
                    "z1_tail_rms_max": b.tail_rms, "first_to_fail": first,
                })  # fmt: skip
        return pd.DataFrame(out)


def worst_table(rows: pd.DataFrame, cfg: Config) -> pd.DataFrame:
    """For every metric: the worst value, the sample that produced it and its parameters."""
    metrics = tuple(mt.metric_names(cfg.plant_model, cfg.spec().controller))
    return WorstCases(metrics, tuple(cfg.sweep.vary)).add(rows).table()


def bins_table(rows: pd.DataFrame, cfg: Config) -> pd.DataFrame:
    """Per varied parameter and bin: where the controller breaks and how it tracks."""
    return BinStats(dict(cfg.sweep.vary)).add(rows).table()


# ---------------------------------------------------------------- text


def _fmt(v) -> str:
    if isinstance(v, float | np.floating):
        return "nan" if not np.isfinite(v) else f"{v:.4g}"
    return str(v)


def _md_table(frame: pd.DataFrame) -> list[str]:
    cols = list(frame.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in frame.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    return lines


def rerun_command(out: Path, row: pd.Series, varied) -> str:
    """The `iblf simulate` command that re-runs one sample alone, as it works when pasted
    (into `DIR-sampleID`, beside the sweep, never inside it)."""
    target = beside(out, f"-sample{int(row['sample_id'])}")
    return simulate_line(out, target, row, varied)


def markdown(counts: dict, n_rows: int, plan: SweepPlan, worst: pd.DataFrame,
             bins: pd.DataFrame, out: Path = Path("DIR"),
             audit: dict | None = None) -> str:  # fmt: skip
    cfg, total = plan.cfg, plan.samples
    ok = int(counts.get(OK_LABEL, 0))
    lines = [f"# Sweep `{cfg.name}`: worst cases", ""]
    if audit:  # the step-size audit, from meta.json (iblf_jax.sweep.audit)
        from iblf_jax.sweep.audit import markdown as audit_markdown

        lines += [*audit_markdown(audit), ""]
    if n_rows < total:
        lines += [f"**Partial sweep: {n_rows} of {total} samples on disk.**", ""]
    lines += [
        f"{n_rows} samples, plant `{cfg.plant}`, method `{cfg.sweep.method}`, "
        f"{cfg.simulation.steps}, t_final = {cfg.simulation.t_final:g} s, "
        f"settle_time = {cfg.simulation.settle_time:g} s, {cfg.simulation.dtype}.",
        "",
        "| status | samples | fraction |",
        "|---|---|---|",
    ]
    for status in mt.STATUSES:
        c = int(counts.get(status, 0))
        lines.append(f"| {status} | {c} | {c / n_rows:.3f} |")
    lines += ["", f"Feasible (status ok) fraction: **{ok / n_rows:.3f}**.", "",
              f"Failed (status not ok): {failure_line(n_rows - ok, n_rows)}.", ""]  # fmt: skip
    fails = counts.get("_fail_vars", {})
    if fails:
        lines += ["First quantity to cross, among failed samples: "
                  + ", ".join(f"`{k}` {v}" for k, v in sorted(fails.items(), key=lambda kv: -kv[1]))
                  + ".", ""]  # fmt: skip
    lines += [
        "## Worst value of each metric",
        "",
        "Margins (`margin_*`, bound minus |value|) are worst at their minimum over all "
        "samples, up to the failure of a failed one; errors and efforts are worst at their "
        "maximum over the samples that stayed `ok`.",
        "",
    ]
    lines += _md_table(worst)
    shown = worst.dropna(subset=["sample_id"]) if "sample_id" in worst else worst.iloc[:0]
    if len(shown):
        row = shown.iloc[0]
        lines += ["", f"Re-run a row alone (here the worst `{row['metric']}`, sample "
                  f"{int(row['sample_id'])}):", "", "```",
                  rerun_command(out, row, cfg.sweep.vary), "```"]  # fmt: skip
    for name in cfg.sweep.vary:
        lines += ["", f"## By `{name}`", ""]
        lines += _md_table(bins[bins["parameter"] == name].drop(columns="parameter"))
    return "\n".join(lines) + "\n"


def failure_line(failed: int, n: int) -> str:
    """`failed` of `n` with its exact 95 % interval (Clopper-Pearson), or "below X at 95 %"
    when nothing failed: a sweep's failure fraction is an estimate, and "0 of 4096" is not
    "never" (`iblf_jax.intervals`)."""
    from iblf_jax.intervals import clopper_pearson, describe

    return describe(clopper_pearson(failed, n, 0.95), failed, n)


def headline(counts: dict, n_rows: int, worst: pd.DataFrame, out: Path) -> str:
    """The few lines a sweep prints when it ends: statuses, feasibility, worst cases."""
    parts = ", ".join(f"{s} {int(counts.get(s, 0))}" for s in mt.STATUSES if counts.get(s))
    ok = int(counts.get(OK_LABEL, 0))
    lines = [f"{n_rows} samples: {parts}; feasible fraction {ok / n_rows:.3f}",
             f"  failed: {failure_line(n_rows - ok, n_rows)}"]  # fmt: skip
    w = worst.set_index("metric")
    for metric in MAIN_METRICS:
        if metric in w.index and np.isfinite(w.loc[metric, "worst"]):
            lines.append(
                f"  worst {metric} = {w.loc[metric, 'worst']:.4g} "
                f"(sample {int(w.loc[metric, 'sample_id'])}, over {w.loc[metric, 'over']})"
            )
    lines.append(f"full summary: {out / 'summary.md'}")
    return "\n".join(lines)


# ---------------------------------------------------------------- the folder


def written_headline(out: str | Path) -> str:
    """The headline of the summary a sweep has written (its `summary.parquet` and the
    status counts of its `meta.json`), read back without verifying the parts again."""
    store = Store(out)
    worst = pd.read_parquet(store.out / "summary.parquet")
    counts = store.read_meta()["status_counts"]
    return headline(counts, sum(counts.values()), worst, store.out)


def _verified(store: Store, plan: SweepPlan) -> int:
    """Refuse a folder whose parts do not prove their contents; returns the rows on disk."""
    checks = store.check_parts(list(plan.parts()), plan.fingerprint)
    bad = [c for c in checks if c.problem]
    if bad:
        resume = shell_line(["iblf", "sweep", store.config_path, "--resume", "--out", store.out])
        named = "; ".join(f"{c.path.name}: {c.problem}" for c in bad[:4])
        raise IblfError(
            f"{store.out}: {len(bad)} part(s) do not hold what they claim ({named}"
            f"{'; ...' if len(bad) > 4 else ''}); `{resume}` runs them again"
        )
    return sum(c.proof.rows for c in checks)


def _figure_rows(store: Store, cfg: Config, n_rows: int) -> pd.DataFrame:
    """The rows the figures plot: all, or every k-th sample_id beyond FIGURE_ROWS."""
    step = max(1, -(-n_rows // FIGURE_ROWS))
    cols = ["sample_id", "status", "fail_var", "margin_rel_min", "z1_tail_max", *cfg.sweep.vary]
    frames = [p[p["sample_id"] % step == 0] for p in store.iter_parts(list(dict.fromkeys(cols)))]
    return pd.concat(frames, ignore_index=True).sort_values("sample_id").reset_index(drop=True)


def summarize(out: str | Path, figures: bool = True, store: Store | None = None) -> Summary:
    """Worst-case tables (and figures) of the sweep in `out`; works on a partial sweep.

    Takes the folder's owner lock while it writes (pass `store` when already holding it),
    and refuses a folder with a part that does not prove its contents.
    """
    store = store or Store(out)
    out = store.out
    if not out.is_dir():
        raise IblfError(f"result folder {str(out)!r} does not exist or is not a folder")
    if (other := store.other_command()) is not None:
        raise IblfError(f"{out} is an `iblf {other}` result folder, not a sweep's: its "
                        f"report is {'probability.md' if other == 'probability' else 'worst.md'}, "
                        "written by that command")  # fmt: skip
    if not store.config_path.is_file():
        raise IblfError(f"{out}: not a sweep folder (no config.toml)")
    cfg, text = store.read_config()
    if cfg.sweep is None:
        raise IblfError(f"{store.config_path}: no [sweep] table: not a sweep folder")
    plan = SweepPlan.of(cfg, text)  # the parts carry the fingerprint of the text on disk
    with store.lock("write its summary"):
        edit = store.config_edit(plan.fingerprint)
        if edit is not None:  # not "every part written by a different config"
            raise IblfError(edit.describe())
        n_rows = _verified(store, plan)
        _warn_meta(store)
        return write_summary(store, plan, n_rows, figures)


def _warn_meta(store: Store) -> None:
    """One line on stderr when `meta.json` is damaged, missing, or does not list an
    invocation that wrote a part on disk (it is left as it is)."""
    problem = store.meta_problem()
    if problem is not None:
        what = f"is damaged ({problem})"
    elif not store.meta_path.is_file():
        what = "is missing"
    else:
        listed = {i["id"] for i in store.read_meta().get("invocations", [])}
        lost = set(store.invocation_records()) - listed
        if not lost:
            return
        what = f"does not list {len(lost)} invocation(s) that wrote parts on disk"
    resume = shell_line(["iblf", "sweep", store.config_path, "--resume", "--out", store.out])
    print(f"iblf summarize: warning: {store.meta_path} {what}; `{resume}` rebuilds its "
          "record of invocations from the parts' proofs (keeping a damaged file aside)",
          file=sys.stderr)  # fmt: skip


def write_summary(store: Store, plan: SweepPlan, n_rows: int, figures: bool = True) -> Summary:
    """`summarize` of a folder whose `n_rows` rows the caller holds the lock of and has
    verified against `plan` (`run_sweep` at its end)."""
    cfg, out = plan.cfg, store.out
    if n_rows == 0:
        raise IblfError(f"{out}: no result parts under {store.samples}")
    metrics = tuple(mt.metric_names(cfg.plant_model, cfg.spec().controller))
    worst_acc = WorstCases(metrics, tuple(cfg.sweep.vary))
    bin_acc = BinStats(dict(cfg.sweep.vary))
    counts: dict = {}
    fails: Counter = Counter()
    for part in store.iter_parts():
        worst_acc.add(part)
        bin_acc.add(part)
        for k, v in part["status"].value_counts().items():
            counts[k] = counts.get(k, 0) + int(v)
        fails.update(part.loc[part["status"] != OK_LABEL, "fail_var"].tolist())
    counts["_fail_vars"] = dict(fails)
    worst, bins = worst_acc.table(), bin_acc.table()
    audit = store.read_meta().get("audit")  # only a complete sweep has one
    text_md = markdown(counts, n_rows, plan, worst, bins, out, audit)
    write_text_atomic(out / "summary.md", text_md)
    write_atomic(out / "summary.parquet", lambda f: worst.to_parquet(f, index=False))
    write_atomic(out / "summary_bins.parquet", lambda f: bins.to_parquet(f, index=False))
    rows = _figure_rows(store, cfg, n_rows)
    if figures:
        from iblf_jax.sweep.figures import sweep_figures

        for problem in sweep_figures(rows, bins, cfg, store.figures):
            print(f"figure skipped: {problem}", file=sys.stderr)
    return Summary(text_md, worst, bins, rows, headline(counts, n_rows, worst, out))
