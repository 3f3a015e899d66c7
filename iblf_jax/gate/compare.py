"""`iblf compare A B`: two sweep folders of the same design, sample by sample.

Same design: the same `[sweep.vary]` box, method, seed and sample count, checked, and
then the same varied values in every row (so two controllers, or two versions of one,
ran on the very same samples). Written to `--out` (default `B-vs-NAME_OF_A`, beside B,
never inside a sweep folder):

- `compare.md`: per metric the worst, median and 95 % quantile of each side and of the
  paired differences `B - A`; the failure fractions with an exact McNemar test (a
  two-sided binomial test on the discordant pairs); the samples whose status changed,
  with their parameters and re-run lines;
- `compare.parquet`: the per-metric table; `compare_changes.parquet`: the changed samples;
- `compare.png`: the paired scatter of `margin_rel_min`, status changes marked.

Each metric is taken over the summary's pool (`all` for a margin, the samples `ok` on
both sides for the others); the paired differences over the samples with a value on
both sides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax.errors import IblfError
from iblf_jax.files import check_writable_dir, write_atomic, write_text_atomic
from iblf_jax.gate.check import CheckResult, judge_rows
from iblf_jax.gate.folders import Folder, beside, folder_expect, open_folder, rerun_line, sweep_rows
from iblf_jax.gate.measure import measure
from iblf_jax.schema.expect import Expect, check_judgeable, is_margin
from iblf_jax.status import OK_LABEL

HEADLINE = "margin_rel_min"
OUTPUTS = ("compare.md", "compare.parquet", "compare_changes.parquet", "compare.png")


@dataclass(frozen=True)
class Comparison:
    """What `compare` found: the per-metric table, the changed samples, the paired test."""

    out: Path
    metrics: pd.DataFrame  # one row per metric: worst, median, q95 of A, B and B - A
    changes: pd.DataFrame  # samples whose status changed: sample_id, params, statuses, re-runs
    failed_a: int
    failed_b: int
    n: int
    p_value: float  # exact McNemar (two-sided binomial on the discordant pairs)
    check: CheckResult | None = None  # the `expect` verdicts (judged on B, A the reference)

    @property
    def a_ok_b_failed(self) -> int:
        return int((self.changes["status_a"] == OK_LABEL).sum())

    @property
    def b_ok_a_failed(self) -> int:
        return int((self.changes["status_b"] == OK_LABEL).sum())

    def headline(self) -> str:
        return (f"{self.n} paired samples: failed {self.failed_a} in A, {self.failed_b} in B; "
                f"status changed on {len(self.changes)} (ok in A only {self.a_ok_b_failed}, ok "
                f"in B only {self.b_ok_a_failed}; exact McNemar p = {self.p_value:.3g}); "
                f"wrote {self.out}/compare.md")  # fmt: skip


def mcnemar_exact(b: int, c: int) -> float:
    """The exact McNemar test of `b` against `c` discordant pairs: the two-sided binomial
    test of `b` successes in `b + c` trials at 1/2 (1.0 without discordant pairs)."""
    if b + c == 0:
        return 1.0
    from scipy.stats import binomtest

    return float(binomtest(b, b + c, 0.5).pvalue)


def same_design(a: Folder, b: Folder) -> None:
    """Refuse two folders that did not run the same samples, naming the first difference."""
    for f in (a, b):
        if f.kind != "sweep":
            raise IblfError(
                f"{f.out}: an `iblf {f.kind}` folder; iblf compare takes two sweep folders"
            )
    sa, sb = a.cfg.sweep, b.cfg.sweep
    if dict(sa.vary) != dict(sb.vary):
        names = sorted(set(sa.vary) ^ set(sb.vary)) or sorted(
            k for k in sa.vary if sa.vary[k] != sb.vary[k])  # fmt: skip
        raise IblfError(f"{a.out} and {b.out}: not the same box ([sweep.vary] differs in "
                        f"{', '.join(names[:4])}); compare folders of the same design")  # fmt: skip
    for key, va, vb in (("method", sa.method, sb.method), ("seed", sa.seed, sb.seed),
                        ("samples", sa.samples, sb.samples)):  # fmt: skip
        if va != vb:
            raise IblfError(f"{a.out} and {b.out}: not the same design (sweep.{key} = {va!r} "
                            f"against {vb!r}); compare folders of the same design")  # fmt: skip


def _paired(rows_a: pd.DataFrame, rows_b: pd.DataFrame, varied) -> None:
    if len(rows_a) != len(rows_b) or not np.array_equal(rows_a["sample_id"], rows_b["sample_id"]):
        raise IblfError("the two folders hold different sample ids: not the same design")
    for p in varied:
        if not np.array_equal(rows_a[p].to_numpy(), rows_b[p].to_numpy()):
            i = int(np.flatnonzero(rows_a[p].to_numpy() != rows_b[p].to_numpy())[0])
            raise IblfError(f"sample {int(rows_a['sample_id'].iloc[i])}: {p} = "
                            f"{rows_a[p].iloc[i]!r} in A, {rows_b[p].iloc[i]!r} in B: not the same "
                            "samples")  # fmt: skip


def _stats(values: np.ndarray, margin: bool) -> tuple[float, float, float]:
    """`(worst, median, q95)`; q95 is the bad tail: the 5 % quantile of a margin."""
    v = values[~np.isnan(values)]
    if not len(v):
        return math.nan, math.nan, math.nan
    worst = float(v.min() if margin else v.max())
    return worst, float(np.median(v)), float(np.quantile(v, 0.05 if margin else 0.95))


def metric_table(rows_a: pd.DataFrame, rows_b: pd.DataFrame, metrics) -> pd.DataFrame:
    """Per metric: worst, median and bad-tail quantile of A, of B, and of `B - A` paired."""
    both_ok = (rows_a["status"] == OK_LABEL).to_numpy() & (rows_b["status"] == OK_LABEL).to_numpy()
    out = []
    for metric in metrics:
        margin = is_margin(metric)
        sel = np.ones(len(rows_a), bool) if margin else both_ok
        va = rows_a[metric].to_numpy(dtype=float)
        vb = rows_b[metric].to_numpy(dtype=float)
        ok_a = rows_a["status"].to_numpy() == OK_LABEL
        ok_b = rows_b["status"].to_numpy() == OK_LABEL
        a = _stats(va if margin else va[ok_a], margin)
        b = _stats(vb if margin else vb[ok_b], margin)
        d = _stats((vb - va)[sel], margin)
        out.append({"metric": metric, "over": "all" if margin else "ok",
                    "worst_a": a[0], "median_a": a[1], "q95_a": a[2],
                    "worst_b": b[0], "median_b": b[1], "q95_b": b[2],
                    "worst_diff": d[0], "median_diff": d[1], "q95_diff": d[2],
                    "paired": int(np.sum(sel & ~np.isnan(vb - va)))})  # fmt: skip
    return pd.DataFrame(out)


def changes_table(rows_a, rows_b, a: Folder, b: Folder) -> pd.DataFrame:
    """The samples whose status changed (ok in one folder, not in the other)."""
    ok_a = (rows_a["status"] == OK_LABEL).to_numpy()
    ok_b = (rows_b["status"] == OK_LABEL).to_numpy()
    idx = np.flatnonzero(ok_a != ok_b)
    out = []
    for i in idx:
        ra, rb = rows_a.iloc[i], rows_b.iloc[i]
        out.append({"sample_id": int(ra["sample_id"]), **{p: float(ra[p]) for p in a.varied},
                    "status_a": ra["status"], "status_b": rb["status"],
                    "fail_var_a": ra["fail_var"], "fail_var_b": rb["fail_var"],
                    f"{HEADLINE}_a": float(ra[HEADLINE]), f"{HEADLINE}_b": float(rb[HEADLINE]),
                    "rerun_a": rerun_line(a, ra), "rerun_b": rerun_line(b, rb)})  # fmt: skip
    cols = ["sample_id", *a.varied, "status_a", "status_b", "fail_var_a", "fail_var_b",
            f"{HEADLINE}_a", f"{HEADLINE}_b", "rerun_a", "rerun_b"]  # fmt: skip
    return pd.DataFrame(out, columns=cols)


def _fmt(v) -> str:
    if isinstance(v, float | np.floating):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def markdown(cmp: Comparison, a: Folder, b: Folder, shown: int = 50) -> str:
    from iblf_jax.intervals import clopper_pearson, describe

    n = cmp.n
    lines = [f"# `{b.out}` against `{a.out}`", "",
             f"{n} samples of the same design (method `{a.cfg.sweep.method}`, seed "
             f"{a.cfg.sweep.seed}); A: controller `{a.cfg.simulation.controller}`, B: "
             f"`{b.cfg.simulation.controller}`.", "",
             f"- failed in A: {describe(clopper_pearson(cmp.failed_a, n), cmp.failed_a, n)}",
             f"- failed in B: {describe(clopper_pearson(cmp.failed_b, n), cmp.failed_b, n)}",
             f"- ok in A, failed in B: **{cmp.a_ok_b_failed}**; failed in A, ok in B: "
             f"**{cmp.b_ok_a_failed}**; exact McNemar test (two-sided) p = {cmp.p_value:.3g}",
             "", "## Metrics", "",
             "Worst, median and `q95` (the bad tail: the 5 % quantile of a margin, the 95 % "
             "of an error) of A, of B and of the paired differences `B - A`; margins over "
             "all samples, the rest over the `ok` ones (the differences over those `ok` in "
             "both).", ""]  # fmt: skip
    cols = list(cmp.metrics.columns)
    lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for _, r in cmp.metrics.iterrows()]
    lines += ["", f"## Samples whose status changed ({len(cmp.changes)})", ""]
    if len(cmp.changes):
        ch = cmp.changes.drop(columns=["rerun_a", "rerun_b"]).head(shown)
        cols = list(ch.columns)
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for _, r in ch.iterrows()]
        first = cmp.changes.iloc[0]
        lines += ["", f"Re-run sample {int(first['sample_id'])} in A and in B:", "", "```",
                  first["rerun_a"], first["rerun_b"], "```"]  # fmt: skip
        if len(cmp.changes) > shown:
            lines += ["", f"All {len(cmp.changes)}, with re-run lines: `compare_changes.parquet`."]
    if cmp.check is not None:
        lines += ["", "## Expectations", "", "```", cmp.check.text(), "```"]
    return "\n".join(lines) + "\n"


def figure(rows_a, rows_b, path: Path) -> None:
    from iblf_jax.report import save, subplots

    fig, ax = subplots(figsize=(5.5, 5))
    a = rows_a[HEADLINE].to_numpy(float)
    b = rows_b[HEADLINE].to_numpy(float)
    ok_a = (rows_a["status"] == OK_LABEL).to_numpy()
    ok_b = (rows_b["status"] == OK_LABEL).to_numpy()
    groups = [(ok_a & ok_b, "ok in both", "o", "#999999"),
              (~ok_a & ~ok_b, "failed in both", "o", "#377eb8"),
              (ok_a & ~ok_b, "ok in A only", "x", "#e41a1c"),
              (~ok_a & ok_b, "ok in B only", "+", "#4daf4a")]  # fmt: skip
    for sel, label, marker, colour in groups:
        if sel.any():
            hidden = int((sel & ~(np.isfinite(a) & np.isfinite(b))).sum())  # e.g. failed at t = 0
            count = f"{int(sel.sum())}" + (f", {hidden} not shown: no value" if hidden else "")
            ax.scatter(a[sel], b[sel], s=14 if marker == "o" else 40, marker=marker,
                       color=colour, label=f"{label} ({count})",
                       alpha=0.6 if marker == "o" else 1.0)  # fmt: skip
    finite = np.isfinite(a) & np.isfinite(b)
    if finite.any():
        lo, hi = min(a[finite].min(), b[finite].min()), max(a[finite].max(), b[finite].max())
        ax.plot([lo, hi], [lo, hi], "k:", linewidth=1)
    ax.set_xlabel(f"{HEADLINE}, A")
    ax.set_ylabel(f"{HEADLINE}, B")
    ax.set_title(f"{HEADLINE}, sample by sample (B above the line: larger margin)", fontsize=9)
    ax.legend(fontsize=8)
    save(fig, path)


def _check_out(out: Path, a: Folder, b: Folder) -> None:
    """`--out` must not be a sweep folder nor lie inside one (their stores own them)."""
    res = out.resolve()
    for f in (a, b):
        root = f.out.resolve()
        if res == root or root in res.parents:
            raise IblfError(f"--out {out}: inside the sweep folder {f.out}, whose store owns "
                            "it; write the comparison beside it (default B-vs-NAME)")  # fmt: skip
    if (out / "config.toml").exists():
        raise IblfError(f"--out {out}: a result folder (config.toml); choose another folder")
    if out.exists() and not out.is_dir():
        raise IblfError(f"--out {out}: a file, not a folder")


def compare(a: str | Path, b: str | Path, out: str | Path | None = None,
            expect: str | Path | Expect | None = None, figures: bool = True,
            junit: str | Path | None = None) -> Comparison:  # fmt: skip
    """`iblf compare A B`: the folders `a` and `b` (of the same design) sample by sample.

    Writes `compare.md`, `compare.parquet`, `compare_changes.parquet` and `compare.png`
    into `out` (default: beside B, `B-vs-NAME_OF_A`). `expect` (a TOML file with an
    `[expect]` table, or an `Expect`): rules judged on B, those written against `A`
    (`margin_rel_min >= A - 0.01`) against A's same quantity; `junit` writes their
    verdicts as JUnit XML; `figures=False` leaves out `compare.png`. Raises `IblfError`
    for folders of different designs, a partial or damaged folder, a bad rule (before
    anything is written).
    """
    if junit is not None:
        from iblf_jax.gate.check import report_path

        report_path(junit)
    fa, fb = open_folder(a), open_folder(b)
    same_design(fa, fb)
    rules = None if expect is None else folder_expect(fb, expect)
    if rules is not None:
        check_judgeable(rules, "sweep", "iblf compare", compare=True)
        missing = [r for r in rules.rules if r.kind == "metric" and r.metric not in fa.metric_names]
        if missing:
            r = missing[0]
            raise IblfError(f"expect.{r.name} = {r.text!r}: {r.metric} is not a metric of A")
    out = Path(out) if out is not None else beside(fb.out, f"vs-{fa.out.resolve().name}")
    _check_out(out, fa, fb)
    rows_a, rows_b = sweep_rows(fa), sweep_rows(fb)
    _paired(rows_a, rows_b, fa.varied)
    check_writable_dir(out)  # only now: a refused comparison leaves nothing behind
    common = [m for m in fb.metric_names if m in fa.metric_names]
    metrics = metric_table(rows_a, rows_b, common)
    changes = changes_table(rows_a, rows_b, fa, fb)
    ok_a = (rows_a["status"] == OK_LABEL).to_numpy()
    ok_b = (rows_b["status"] == OK_LABEL).to_numpy()
    p = mcnemar_exact(int((ok_a & ~ok_b).sum()), int((~ok_a & ok_b).sum()))
    check = None
    if rules is not None:
        verdicts = tuple(judge_rows(r, rows_b, fb, measure(r, rows_a) if r.relative else None)
                         for r in rules.rules)  # fmt: skip
        check = CheckResult(fb.out, verdicts)
    cmp = Comparison(out, metrics, changes, int((~ok_a).sum()), int((~ok_b).sum()),
                     len(rows_a), p, check)  # fmt: skip
    write_atomic(out / "compare.parquet", lambda f: metrics.to_parquet(f, index=False))
    write_atomic(out / "compare_changes.parquet", lambda f: changes.to_parquet(f, index=False))
    if figures:
        figure(rows_a, rows_b, out / "compare.png")
    write_text_atomic(out / "compare.md", markdown(cmp, fa, fb))
    if junit is not None and check is not None:
        from iblf_jax.gate.junit import write_junit

        write_junit(junit, f"iblf compare {fa.out} {fb.out}", check.verdicts)
    return cmp
