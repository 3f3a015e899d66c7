"""`iblf check DIR`: judge a finished result folder by its `[expect]` rules.

One verdict per rule: the rule, the measured value with its interval, PASS or FAIL and,
for a failing rule, the sample that decides it with the `iblf simulate` line that re-runs
it alone. A sweep folder judges the metric, fraction and count rules
(`iblf_jax.gate.measure`), an `iblf probability` folder `failure_probability`, an
`iblf search` folder `falsified`. A rule the folder cannot judge, a partial or damaged
folder, a bad rule: an `IblfError` (exit 2) before anything is judged.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from iblf_jax.errors import IblfError
from iblf_jax.gate.folders import Folder, folder_expect, open_folder, rerun_line, sweep_rows
from iblf_jax.gate.measure import Measure, failed_mask, measure
from iblf_jax.intervals import clopper_pearson
from iblf_jax.schema.expect import LEVEL, Expect, Rule, check_judgeable
from iblf_jax.status import OK_LABEL

MAX_LISTED = 10  # failing samples listed in a JUnit failure text


@dataclass(frozen=True)
class Verdict:
    """One rule judged: `passed`, what was measured, the deciding sample and its re-run."""

    rule: Rule
    passed: bool
    measured: str  # the value with its interval, in words
    sample: int | None = None  # the sample_id that decides it
    rerun: str = ""  # the `iblf simulate` line of that sample (or the search's worst case)
    failing: tuple[tuple[int, str], ...] = ()  # (sample_id, re-run) of failing samples

    def line(self) -> str:
        """`PASS margin: margin_rel_min >= 0.02: measured ...`, and for a failing rule a
        second line with the deciding sample's re-run command."""
        verdict = "PASS" if self.passed else "FAIL"
        head = f"{verdict} {self.rule.name}: {self.rule.text}: {self.measured}"
        if self.passed or not self.rerun:
            return head
        who = f"sample {self.sample}" if self.sample is not None else "the worst case"
        return f"{head}\n  re-run {who}: {self.rerun}"


@dataclass(frozen=True)
class CheckResult:
    """The verdicts on a folder, in the order of the rules."""

    out: Path
    verdicts: tuple[Verdict, ...] = field(default_factory=tuple)

    @property
    def passed(self) -> bool:
        return all(v.passed for v in self.verdicts)

    @property
    def failed(self) -> int:
        return sum(not v.passed for v in self.verdicts)

    def text(self) -> str:
        lines = [v.line() for v in self.verdicts]
        n = len(self.verdicts)
        lines.append(f"{self.out}: {n - self.failed} of {n} expectations pass"
                     + ("" if self.passed else f", {self.failed} fail"))  # fmt: skip
        return "\n".join(lines)


def _fmt(v: float) -> str:
    if isinstance(v, float) and math.isinf(v):
        return "-inf" if v < 0 else "inf"
    return f"{v:.4g}"


def describe(rule: Rule, m: Measure, reference: float | None = None) -> str:
    """The measured value in words: `0.771 (95 % interval 0.62 .. 0.88; 37 of 48, judged
    on the lower end)`, `0.0341 (worst over all samples, sample 12)`."""
    if math.isnan(m.value) and m.sample is not None:  # a sample without a value decides it
        return f"no value ({m.note}; sample {m.sample} failed before it had one)"
    if math.isnan(m.value):
        return f"not measured ({m.note})"
    what = f"{int(m.value)}" if rule.kind == "count" else _fmt(m.value)
    bits = []
    if m.has_interval:
        bits.append(f"{100 * LEVEL:g} % interval {_fmt(m.low)} .. {_fmt(m.high)}")
    bits.append(m.note)
    if m.sample is not None:
        bits.append(f"sample {m.sample}")
    if reference is not None:
        bits.append(f"A: {_fmt(reference)}, so the bound is {_fmt(reference + rule.value)}")
    return f"{what} ({'; '.join(b for b in bits if b)})"


def _failing_samples(rule: Rule, rows: pd.DataFrame, m: Measure, folder: Folder,
                     bound: float) -> list[tuple[int, str]]:  # fmt: skip
    """The samples on the wrong side of a failing rule (for the JUnit text), worst first."""
    if rule.kind in ("feasible", "failed"):
        bad = rows[rows["status"] != OK_LABEL]
    elif rule.kind == "count":
        bad = rows[failed_mask(rows, rule.status)] if rule.status != OK_LABEL else rows.iloc[:0]
    else:
        from iblf_jax.gate.measure import pool

        sel = pool(rows, rule)
        v = sel[rule.metric]
        wrong = v < bound if rule.op in (">=", ">") else v > bound
        if rule.op in (">", "<"):
            wrong = wrong | (v == bound)
        bad = sel[wrong | v.isna()]  # a sample without a value is the worst (measure.py)
        bad = bad.sort_values(rule.metric, ascending=rule.op in (">=", ">"), kind="stable",
                              na_position="first")  # fmt: skip
    return [
        (int(r["sample_id"]), rerun_line(folder, r)) for _, r in bad.head(MAX_LISTED).iterrows()
    ]


def judge_rows(rule: Rule, rows: pd.DataFrame, folder: Folder,
               reference: Measure | None = None) -> Verdict:  # fmt: skip
    """One sweep rule on `rows` (of `folder`); `reference`: folder A's measure of a
    relative rule (judged on point values: A and B hold the same samples)."""
    m = measure(rule, rows)
    if rule.relative:
        if reference is None:
            raise IblfError(f"expect.{rule.name} = {rule.text!r}: a rule against A needs "
                            "`iblf compare A B`")  # fmt: skip
        judged, ref = m.value, reference.value
        passed = rule.passes(judged, ref)
        if rule.kind in ("feasible", "failed"):  # not an interval's end: A holds the same samples
            m = dataclasses.replace(m, note=m.note.split(", judged")[0] + ", point values")
        bound = ref + rule.value
    else:
        passed, ref, bound = rule.passes(m.judged), None, rule.value
    text = describe(rule, m, ref)
    if passed:
        return Verdict(rule, True, text, m.sample)
    failing = tuple(_failing_samples(rule, rows, m, folder, bound))
    sample = m.sample if m.sample is not None else (failing[0][0] if failing else None)
    if sample is None:
        return Verdict(rule, False, text, None, "", failing)
    row = rows.loc[rows["sample_id"] == sample].iloc[0]
    return Verdict(rule, False, text, sample, rerun_line(folder, row), failing)


# ---------------------------------------------------------------- probability and search


def _probability(rule: Rule, folder: Folder) -> Verdict:
    """`failure_probability <= x` on the folder's upper 95 % bound: for plain Monte Carlo
    the exact (Clopper-Pearson) one from its counts, whatever interval its config asked
    for; for an estimator that found no failure the one-sided bound of its first level;
    else `P (1 + 1.96 c.o.v.)` (the normal approximation the c.o.v. gives: a subset or
    importance-sampling estimate has no exact interval)."""
    meta = _probability_record(folder)
    estimate = meta["estimate"]
    if "failed" in meta:
        k, n = int(meta["failed"]), int(meta["simulations"])
        upper = clopper_pearson(k, n, LEVEL).high
        how = f"exact (Clopper-Pearson) upper {100 * LEVEL:g} % bound, {k} of {n} failed"
    elif estimate == 0 and "upper_bound_95" in meta:
        upper = meta["upper_bound_95"]
        how = "one-sided 95 % bound of its first level: no failure found"
    else:
        cov = meta["cov"]
        upper = estimate * (1 + 1.96 * cov)
        how = f"upper bound P (1 + 1.96 c.o.v.), c.o.v. {cov:.3g}"
    passed = rule.passes(upper)
    text = f"{_fmt(upper)} ({how}; estimate {_fmt(estimate)})"
    return Verdict(rule, passed, text, rerun="" if passed else _first_failure(folder))


def _probability_record(folder: Folder) -> dict:
    """What `_probability` reads of a probability folder's `meta.json`, checked: numbers
    where numbers belong, or one line saying the folder is not a finished one."""
    path = folder.out / "meta.json"
    bad = IblfError(f"{path}: unreadable, damaged or without the estimate: not a finished "
                    "`iblf probability` folder")  # fmt: skip
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        raise bad from None
    if not isinstance(meta, dict):
        raise bad
    out = {}
    for key in ("estimate", "cov", "failed", "simulations", "upper_bound_95"):
        if key not in meta:
            continue
        value = meta[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
            raise bad
        out[key] = value
    counts = ("failed", "simulations")
    if "estimate" not in out or ("failed" in out) != ("simulations" in out):
        raise bad
    if "failed" in out and not all(float(out[c]).is_integer() and out[c] >= 0 for c in counts):
        raise bad
    if "failed" in out and out["failed"] > out["simulations"]:
        raise bad
    if "failed" not in out and "cov" not in out:
        raise bad
    return out


def _first_failure(folder: Folder) -> str:
    path = folder.out / "failures.parquet"
    try:
        fails = pd.read_parquet(path)
    except (OSError, ValueError):
        return ""
    return str(fails["command"].iloc[0]) if "command" in fails and len(fails) else ""


def _search(rule: Rule, folder: Folder) -> Verdict:
    """`falsified == false`: did any trial of any method reach the search's threshold?"""
    reached, best, command = _search_record(folder)
    falsified = any(v > 0 for v in reached.values())
    per = ", ".join(f"{k} {v:.0%} of trials" for k, v in reached.items())
    text = (f"{'falsified' if falsified else 'not falsified'} (threshold reached by {per}; "
            f"best value {_fmt(best)})")  # fmt: skip
    passed = rule.passes(falsified)
    return Verdict(rule, passed, text, rerun="" if passed else command)


def _search_record(folder: Folder) -> tuple[dict[str, float], float, str]:
    """`(method -> fraction of trials that reached the threshold, best value, its re-run
    line)` of a search folder's `table.parquet` and `worst.json`, checked, or one line
    saying the folder is not a finished one."""
    bad = IblfError(f"{folder.out}: table.parquet or worst.json unreadable or damaged: not a "
                    "finished `iblf search` folder")  # fmt: skip
    try:
        table = pd.read_parquet(folder.out / "table.parquet")
        worst = json.loads((folder.out / "worst.json").read_text())
    except (OSError, ValueError):
        raise bad from None
    if not isinstance(worst, dict) or not {"method", "reached"} <= set(table.columns):
        raise bad
    try:
        reached = {str(m): float(r) for m, r in zip(table["method"], table["reached"], strict=True)}
        best = float(worst.get("value", math.nan))
    except (TypeError, ValueError):
        raise bad from None
    if not reached or any(not 0 <= v <= 1 for v in reached.values()):
        raise bad
    command = worst.get("command", "")
    return reached, best, command if isinstance(command, str) else ""


# ---------------------------------------------------------------- the folder


def judge(folder: Folder, expect: Expect) -> CheckResult:
    """The verdicts of `expect` on an opened folder (the rules checked judgeable first)."""
    check_judgeable(expect, folder.kind, "iblf check")
    if folder.kind == "probability":
        return CheckResult(folder.out, tuple(_probability(r, folder) for r in expect.rules))
    if folder.kind == "search":
        return CheckResult(folder.out, tuple(_search(r, folder) for r in expect.rules))
    used = [r.metric for r in expect.rules if r.kind == "metric"]  # bounded memory: the
    columns = dict.fromkeys(["sample_id", "status", "fail_var", *folder.varied, *used])  # rest
    rows = sweep_rows(folder, list(columns))  # of the columns stays on disk
    return CheckResult(folder.out, tuple(judge_rows(r, rows, folder) for r in expect.rules))


def check(out: str | Path, expect: str | Path | Expect | None = None,
          junit: str | Path | None = None) -> CheckResult:  # fmt: skip
    """`iblf check DIR`: judge the finished folder `out` by `expect` (a TOML file with an
    `[expect]` table, an `Expect`, or by default the folder's own `expect.toml`).

    Returns the verdicts (`CheckResult.passed`: every rule passed); `junit` also writes
    them as a JUnit XML report (`iblf_jax.gate.junit`). Raises `IblfError` for a bad
    rule, a rule the folder cannot judge, or a partial, damaged or missing folder.
    """
    if junit is not None:
        report_path(junit)
    folder = open_folder(out)
    result = judge(folder, folder_expect(folder, expect))
    if junit is not None:
        from iblf_jax.gate.junit import write_junit

        write_junit(junit, f"iblf check {folder.out}", result.verdicts)
    return result


def report_path(path: str | Path) -> Path:
    """A JUnit report's path, refused now if it cannot be written there later."""
    path = Path(path)
    if path.is_dir():
        raise IblfError(f"--junit {path}: a folder; give the report's file name")
    if path.exists() and not path.is_file():  # a device or a pipe: never replaced by a file
        raise IblfError(f"--junit {path}: not a regular file; give the report's file name")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise IblfError(f"--junit {path}: {parent} is a file, not a folder")
            break
    return path


def sweep_rules(cfg, check: bool, junit, command: str = "sweep") -> Expect:
    """The rules `iblf COMMAND --check` judges at its end (`sweep`, `probability`,
    `search`), refused before anything runs: `--junit` without `--check`, a config
    without `[expect]`, a rule that command's folder cannot judge."""
    if junit and not check:
        raise IblfError("--junit reports the verdicts of --check: give both")
    if junit is not None:
        report_path(junit)
    if cfg.expect is None:
        raise IblfError("--check: the config has no [expect] table (e.g. [expect] "
                        'margin = "margin_rel_min >= 0.02")')  # fmt: skip
    check_judgeable(cfg.expect, command, f"iblf {command} --check")
    return cfg.expect
