"""`[expect]` rules, `iblf check` and `iblf compare` on constructed result folders.

The folders are real sweep folders (the smoke config's `config.toml`, parts with their
proofs, written through the store) whose rows are made up here, so every verdict has a
ground truth computed independently in the test: numpy order statistics, the closed form
of the exact interval with no failure, scipy's exact binomial interval, the binomial
sum of the McNemar test, the baselines study's own sample-by-sample count. Nothing here
simulates.
"""

from __future__ import annotations

import importlib.util
import math
import os
import shlex
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from iblf_jax import cli
from iblf_jax import metrics as mt
from iblf_jax.config import load_config, parse_config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.gate import check, compare
from iblf_jax.gate.compare import mcnemar_exact
from iblf_jax.gate.measure import quantile_interval
from iblf_jax.plants import get_plant
from iblf_jax.schema.expect import parse_expect
from iblf_jax.sweep.plan import SweepPlan
from iblf_jax.sweep.store import PartProof, Store

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "smoke.toml"
METRICS = mt.metric_names(get_plant("case1"), "iblf")


def smoke_raw(samples: int, **sweep) -> dict:
    raw = tomllib.loads(SMOKE.read_text())
    raw["sweep"] |= {"samples": samples, "chunk_size": 8, **sweep}
    return raw


def make_rows(n: int, seed: int = 0, ok_fraction: float = 0.7) -> pd.DataFrame:
    """Made-up rows of the smoke design: varied values, statuses, every metric."""
    rng = np.random.default_rng(seed)
    rows = pd.DataFrame({"sample_id": np.arange(n, dtype=np.int64)})
    for p in ("k1", "tau1", "x1_0"):
        rows[p] = rng.uniform(0.05, 1.0, n)
    rows["d_amp"] = rng.choice([-0.2, 0.0, 0.2], n)
    ok = rng.random(n) < ok_fraction
    rows["status"] = np.where(ok, "ok", rng.choice(["input_violation", "infeasible"], n))
    rows["fail_var"] = np.where(ok, "", "u")
    for m in METRICS:
        rows[m] = rng.uniform(0.0, 1.0, n)
    return rows


def write_folder(out: Path, rows: pd.DataFrame, raw: dict | None = None) -> Path:
    """A complete sweep folder holding `rows`, as the runner leaves it."""
    cfg = parse_config(raw or smoke_raw(len(rows)))
    plan = SweepPlan.of(cfg)
    store = Store(out)
    out.mkdir(parents=True)
    store.write_config(plan.text)
    for i, a, b in plan.parts():
        part = rows.iloc[a:b].reset_index(drop=True)
        store.write_part(part, PartProof(i, a, b, plan.fingerprint))
    return out


def rules_file(path: Path, **rules: str) -> Path:
    path.write_text("[expect]\n" + "".join(f'{k} = "{v}"\n' for k, v in rules.items()))
    return path


def verdicts(folder, **rules):
    return {v.rule.name: v for v in check(folder, parse_expect(rules, METRICS)).verdicts}


# ---------------------------------------------------------------- what a rule measures


def test_worst_and_quantiles_are_the_order_statistics(tmp_path):
    rows = make_rows(40)
    rows.loc[3, "status"] = "infeasible"  # failed before settle_time: no tail value
    rows.loc[3, "z1_tail_max"] = np.nan
    rows.loc[5, "status"] = "infeasible"
    rows.loc[5, "z1_tail_max"] = 99.0  # a failed sample's error is not an ok sample's worst
    folder = write_folder(tmp_path / "f", rows)
    v = verdicts(folder, m="margin_rel_min >= 0", t="z1_tail_max <= 10",
                 ta="z1_tail_max.all <= 100", q="z1_tail_max.q95 <= 10",
                 q5="margin_rel_min.q05 >= 0", med="u_abs_max.median <= 10")  # fmt: skip
    ok = rows[rows.status == "ok"]

    def order_stat(values, q):  # the inverted empirical CDF: x_(ceil(q n))
        x = np.sort(values[~np.isnan(values)])
        return x[math.ceil(q * len(x)) - 1]

    assert v["m"].sample == rows.margin_rel_min.idxmin()
    assert v["m"].measured.startswith(f"{rows.margin_rel_min.min():.4g} (worst over all")
    assert v["t"].sample == ok.z1_tail_max.idxmax() != 5
    assert v["ta"].sample == 3  # over all samples: the one without a value, worse than 99
    assert not v["ta"].passed and "no value" in v["ta"].measured
    tail = ok.z1_tail_max.to_numpy()
    assert f"{order_stat(tail, 0.95):.4g}" in v["q"].measured
    assert rows.z1_tail_max[v["q"].sample] == order_stat(tail, 0.95)
    assert rows.margin_rel_min[v["q5"].sample] == order_stat(rows.margin_rel_min.to_numpy(), 0.05)
    assert rows.u_abs_max[v["med"].sample] == order_stat(ok.u_abs_max.to_numpy(), 0.5)
    assert all(x.passed for k, x in v.items() if k != "ta")


def test_a_sample_without_a_value_is_the_worst(tmp_path):
    # Samples 2 and 7 failed at t = 0: no margin at all (NaN), their real margin below
    # any number. A worst-case rule over all samples fails on them, whatever its
    # threshold; a quantile ranks them lowest; the ok pool does not hold them.
    rows = make_rows(16, seed=4)
    for i in (2, 7):
        rows.loc[i, ["status", "margin_rel_min", "z1_tail_max"]] = ["infeasible", np.nan, np.nan]
    folder = write_folder(tmp_path / "f", rows)
    v = verdicts(folder, m="margin_rel_min >= -100", q="margin_rel_min.q05 >= -100",
                 med="margin_rel_min.median >= -100", ok="margin_rel_min.ok >= -100",
                 t="z1_tail_max.all <= 100")  # fmt: skip
    assert not v["m"].passed and v["m"].sample == 2 and "no value" in v["m"].measured
    assert [s for s, _ in v["m"].failing][:2] == [2, 7]  # listed first, worst first
    assert not v["q"].passed and v["q"].sample in (2, 7)  # x_(1) of 16
    ranked = np.sort(np.where(rows.margin_rel_min.isna(), -np.inf, rows.margin_rel_min))
    assert rows.margin_rel_min[v["med"].sample] == ranked[7] and v["med"].passed
    assert v["ok"].passed and not v["t"].passed and v["t"].sample == 2


def test_quantile_interval_covers_at_least_95_percent():
    # Ground truth: the true 0.9 quantile of U(0, 1) is 0.9; over 2000 batches of 40 the
    # interval must hold it in at least 95 % of them (less a sampling allowance).
    rng = np.random.default_rng(1)
    hits = sum(lo <= 0.9 <= hi for lo, hi in
               (quantile_interval(np.sort(rng.random(40)), 0.9) for _ in range(2000)))  # fmt: skip
    assert hits / 2000 >= 0.95 - 3 * math.sqrt(0.05 * 0.95 / 2000)


@pytest.mark.parametrize(("n", "passes"), [(10, False), (20, True)])
def test_a_small_batch_cannot_pass_a_feasible_rule_by_luck(tmp_path, n, passes):
    # Every sample ok: the point fraction is 1 > 0.75, but the exact 95 % interval's lower
    # end is (0.025)^(1/n): 0.69 for 10 samples (fails), 0.83 for 20 (passes).
    rows = make_rows(n)
    rows["status"] = "ok"
    v = verdicts(write_folder(tmp_path / "f", rows), feasible="feasible >= 0.75")["feasible"]
    low = 0.025 ** (1 / n)
    assert v.passed is passes
    assert f"interval {low:.4g} .. 1" in v.measured


def test_fractions_and_counts_judged_on_the_exact_interval(tmp_path):
    from scipy.stats import binomtest

    rows = make_rows(48, seed=3)
    folder = write_folder(tmp_path / "f", rows)
    k = int((rows.status == "ok").sum())
    ci = binomtest(k, 48).proportion_ci(0.95, method="exact")
    failed_hi = binomtest(48 - k, 48).proportion_ci(0.95, method="exact").high
    inputs = int((rows.status == "input_violation").sum())
    v = verdicts(folder, lo=f"feasible >= {ci.low - 1e-9}", lo2=f"feasible >= {ci.low + 1e-9}",
                 hi=f"failed <= {failed_hi + 1e-9}", hi2=f"failed <= {failed_hi - 1e-9}",
                 c=f"count.input_violation <= {inputs}", c2=f"count.input_violation < {inputs}",
                 okc=f"count.ok >= {k}")  # fmt: skip
    assert [v[x].passed for x in ("lo", "lo2", "hi", "hi2", "c", "c2", "okc")] == [
        True, False, True, False, True, False, True]  # fmt: skip


def test_a_rule_over_no_value_fails(tmp_path):
    rows = make_rows(16)
    rows["status"] = "infeasible"  # no ok sample: nothing to take the tail error over
    v = verdicts(write_folder(tmp_path / "f", rows), t="z1_tail_max <= 10")["t"]
    assert not v.passed and "not measured" in v.measured


# ---------------------------------------------------------------- the command


def test_check_exit_codes_deciding_sample_and_rerun(tmp_path, capsys):
    rows = make_rows(24)
    folder = write_folder(tmp_path / "a folder", rows)  # a space in the path
    good = rules_file(tmp_path / "good.toml", m="margin_rel_min >= 0", f="feasible >= 0.1")
    bad = rules_file(tmp_path / "bad.toml", m="margin_rel_min >= 0.5", f="feasible >= 0.1")
    assert cli.main(["check", str(folder), "--expect", str(good)]) == 0
    assert cli.main(["check", str(folder), "--expect", str(bad)]) == 1
    out = capsys.readouterr().out.splitlines()
    worst = int(rows.margin_rel_min.idxmin())
    fail = out.index(next(line for line in out if line.startswith("FAIL m: ")))
    assert f"sample {worst}" in out[fail]
    rerun = shlex.split(out[fail + 1].split(": ", 1)[1])  # the re-run line as a shell reads it
    assert rerun[:3] == ["iblf", "simulate", str(folder / "config.toml")]
    assert rerun[4] == str(tmp_path / f"a folder-sample{worst}")
    sets = dict(rerun[i + 1].split("=") for i, a in enumerate(rerun) if a == "--set")
    assert {k: float(v) for k, v in sets.items()} == {
        p: rows.loc[worst, p] for p in ("k1", "tau1", "x1_0", "d_amp")}  # fmt: skip
    again = load_config(rerun[2], [f"{k}={v}" for k, v in sets.items()])
    assert again.params["k1"] == rows.k1[worst]


BAD_RULES = [
    ("speed", "z1_speed <= 1", "unknown quantity 'z1_speed'"),
    ("m", "margin_rel_min <= 0.5", "good when large"),
    ("t", "z1_tail_max >= 0.5", "good when small"),
    ("r", "margin_rel_min about 0.5", "not a rule"),
    ("e", "margin_rel_min == 0.5", "== is for falsified only"),
    ("q", "z1_tail_max.q100 <= 0.5", "quantile"),
    ("s", "z1_tail_max.ok.mean <= 0.5", "a statistic"),
    ("f", "feasible >= 75", "[0, 1]"),
    ("c", "count.broken <= 1", "STATUS is one of"),
    ("n", "margin_rel_min >= 1e999", "finite"),
    ("v", "margin_rel_min >= lots", "not a number"),
    ("a", "margin_rel_min >= A - 0.01", "iblf compare"),
    ("p", "failure_probability <= 1e-3", "`iblf probability` result folder"),
    ("x", "falsified == maybe", "falsified == false"),
    ("c2", "count.failed <= 1.5", "whole number"),
    ("c3", "count.failed <= -1", "whole number"),
]


@pytest.mark.parametrize(("name", "rule", "why"), BAD_RULES)
def test_every_bad_rule_is_one_line_and_exit_2(tmp_path, capsys, name, rule, why):
    folder = write_folder(tmp_path / "f", make_rows(8))
    bad = rules_file(tmp_path / "bad.toml", **{name: rule})
    assert cli.main(["check", str(folder), "--expect", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"iblf check: error: expect.{name} = ")
    assert why in err


def test_bad_tables_and_folders_are_one_line_and_exit_2(tmp_path, capsys):
    folder = write_folder(tmp_path / "f", make_rows(8))
    (tmp_path / "dotted.toml").write_text('[expect]\ntail.q95 = "z1_tail_max.q95 <= 1"\n')
    (tmp_path / "empty.toml").write_text("[expect]\n")
    partial = write_folder(tmp_path / "p", make_rows(16))
    Store(partial).remove_part(1)
    cases = [
        (["check", str(folder), "--expect", str(tmp_path / "dotted.toml")], "expect.tail = {"),
        (["check", str(folder), "--expect", str(tmp_path / "empty.toml")], "[expect] is empty"),
        (["check", str(folder), "--expect", str(tmp_path / "none.toml")], "does not exist"),
        (["check", str(folder)], "no expect.toml"),
        (["check", str(tmp_path / "nowhere")], "does not exist"),
        (["check", str(partial), "--expect", str(tmp_path / "dotted.toml")], "expect.tail"),
    ]
    rules_file(tmp_path / "ok.toml", m="margin_rel_min >= 0")
    cases.append((["check", str(partial), "--expect", str(tmp_path / "ok.toml")],
                  "a partial sweep (8 of 16 samples"))  # fmt: skip
    for argv, why in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and why in err, (argv, err)


@pytest.mark.parametrize("name", ["", " m", "a\nb", "a\u0001"])
def test_a_rules_name_is_printable_text(name):
    # The name is the verdict's line and the JUnit test case: a newline would split the
    # line, a control character makes XML that does not parse.
    with pytest.raises(IblfError, match="must be printable text"):
        parse_expect({name: "margin_rel_min >= 0"}, METRICS)


def test_a_config_refuses_a_bad_rule_at_load():
    raw = smoke_raw(8) | {"expect": {"m": "margin_rel_min <= 0.5"}}
    with pytest.raises(IblfError, match=r"^expect\.m = 'margin_rel_min <= 0.5': .*good when large"):
        parse_config(raw)


def test_expectations_are_outside_the_fingerprint():
    plain = parse_config(smoke_raw(8))
    judged = parse_config(smoke_raw(8) | {"expect": {"m": "margin_rel_min >= 0.02"}})
    assert judged.expect is not None and to_toml(judged) == to_toml(plain)
    assert SweepPlan.of(judged).fingerprint == SweepPlan.of(plain).fingerprint


def test_junit_report_validates_and_names_each_expectation(tmp_path):
    xmlschema = pytest.importorskip("xmlschema")  # the `test` extra installs it
    import xml.etree.ElementTree as ET

    rows = make_rows(24)
    folder = write_folder(tmp_path / "f", rows)
    rules = rules_file(tmp_path / "r.toml", margin="margin_rel_min >= 0.5",
                       feasible="feasible >= 0.1", tail="z1_tail_max.q95 <= 2")  # fmt: skip
    report = tmp_path / "reports" / "check.xml"
    check(folder, rules, junit=report)
    xmlschema.XMLSchema(str(ROOT / "tests" / "data" / "junit.xsd")).validate(str(report))
    suite = ET.parse(report).getroot().find("testsuite")
    cases = {c.get("name"): c for c in suite.findall("testcase")}
    assert list(cases) == ["margin", "feasible", "tail"]
    assert (suite.get("tests"), suite.get("failures")) == ("3", "1")
    failure = cases["margin"].find("failure")
    below = rows[rows.margin_rel_min < 0.5].sort_values("margin_rel_min").sample_id
    assert failure is not None and cases["feasible"].find("failure") is None
    listed = [int(s.split()[1].rstrip(":")) for s in failure.text.splitlines()
              if s.startswith("  sample ")]  # fmt: skip
    assert listed == below.head(10).tolist()


# ---------------------------------------------------------------- compare


def flipped(rows: pd.DataFrame, seed: int, flips: int) -> pd.DataFrame:
    """`rows` with `flips` statuses turned over and every metric moved a little."""
    rng = np.random.default_rng(seed)
    b = rows.copy()
    idx = rng.choice(len(b), flips, replace=False)
    b.loc[idx, "status"] = np.where(b.status[idx] == "ok", "state_violation", "ok")
    # failed in both, another way: no change of status in the study's sense
    other = b.index[(b.status != "ok") & ~b.index.isin(idx)][:5]
    b.loc[other, "status"] = "nonfinite"
    for m in METRICS:
        b[m] = b[m] + rng.normal(0, 0.05, len(b))
    return b


def test_compare_counts_changes_as_the_baselines_study_does(tmp_path):
    spec = importlib.util.spec_from_file_location("study", ROOT / "experiments/baselines/run.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    a_rows = make_rows(64, seed=5)
    b_rows = flipped(a_rows, 6, 20)
    a = write_folder(tmp_path / "iblf", a_rows)
    b = write_folder(tmp_path / "blf", b_rows)
    cmp = compare(a, b)
    table = study.overlap_table({"iblf": a_rows, "blf": b_rows})  # the study's own count
    only = {line.split("|")[1].strip(): int(line.split("|")[2]) for line in table.splitlines()[2:]}
    assert cmp.a_ok_b_failed == only["`iblf` ok, `blf` not"]
    assert cmp.b_ok_a_failed == only["`blf` ok, `iblf` not"]
    assert cmp.a_ok_b_failed + cmp.b_ok_a_failed == 20
    assert cmp.out == tmp_path / "blf-vs-iblf"
    assert (cmp.out / "compare.md").is_file() and (cmp.out / "compare.png").is_file()
    changes = pd.read_parquet(cmp.out / "compare_changes.parquet")
    turned = a_rows.status.eq("ok") != b_rows.status.eq("ok")  # ok in one, failed in the other
    assert changes.sample_id.tolist() == np.flatnonzero(turned).tolist() and len(changes) == 20
    # the paired differences, over all samples for a margin
    d = (b_rows.margin_rel_min - a_rows.margin_rel_min).to_numpy()
    row = cmp.metrics.set_index("metric").loc["margin_rel_min"]
    assert row.worst_diff == d.min() and row.median_diff == np.median(d)
    assert row.q95_diff == pytest.approx(np.quantile(d, 0.05))
    assert sorted(p.name for p in b.iterdir()) == ["config.toml", "samples"]  # B untouched


def test_mcnemar_is_the_two_sided_binomial_sum():
    for b, c in [(2, 236), (7, 3), (5, 5), (0, 4)]:
        n, k = b + c, min(b, c)
        p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
        assert mcnemar_exact(b, c) == pytest.approx(p, rel=1e-9)
    assert mcnemar_exact(0, 0) == 1.0


def test_compare_rules_against_a(tmp_path, capsys):
    a_rows = make_rows(32, seed=8)
    b_rows = a_rows.copy()
    b_rows["margin_rel_min"] -= 0.02  # B's worst margin 0.02 below A's, sample by sample
    a = write_folder(tmp_path / "a", a_rows)
    b = write_folder(tmp_path / "b", b_rows)
    rules = rules_file(tmp_path / "r.toml", loose="margin_rel_min >= A - 0.03",
                       tight="margin_rel_min >= A - 0.01", same="feasible >= A")  # fmt: skip
    cmp = compare(a, b, tmp_path / "cmp", expect=rules, figures=False)
    assert {v.rule.name: v.passed for v in cmp.check.verdicts} == {
        "loose": True, "tight": False, "same": True}  # fmt: skip
    tight = next(v for v in cmp.check.verdicts if v.rule.name == "tight")
    bound = a_rows.margin_rel_min.min() - 0.01  # A's worst less the allowance
    assert f"so the bound is {bound:.4g}" in tight.measured
    assert f"sample {int((b_rows.margin_rel_min).idxmin())}" in tight.line()
    assert cli.main(["compare", str(a), str(b), "--out", str(tmp_path / "c2"),
                     "--expect", str(rules)]) == 1  # fmt: skip
    assert "FAIL tight" in capsys.readouterr().out


@pytest.mark.parametrize(("change", "why"), [
    ({"seed": 1}, "sweep.seed = 0 against 1"),
    ({"samples": 24}, "sweep.samples = 16 against 24"),
    ({"method": "random"}, "sweep.method = 'sobol' against 'random'"),
    ({"vary": {"k1": {"low": 0.2, "high": 2.0}}}, "not the same box"),
])  # fmt: skip
def test_compare_refuses_another_design_in_one_line(tmp_path, capsys, change, why):
    a = write_folder(tmp_path / "a", make_rows(16))
    raw = smoke_raw(16)
    raw["sweep"] |= change
    n = change.get("samples", 16)
    b = write_folder(tmp_path / "b", make_rows(n), raw)
    assert cli.main(["compare", str(a), str(b)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and why in err
    assert not (tmp_path / "b-vs-a").exists()


def test_compare_refuses_other_samples_and_an_out_inside_a_folder(tmp_path, capsys):
    a_rows = make_rows(16)
    b_rows = a_rows.copy()
    b_rows.loc[4, "k1"] += 1e-3  # the same design on paper, not the same samples
    a, b = write_folder(tmp_path / "a", a_rows), write_folder(tmp_path / "b", b_rows)
    assert cli.main(["compare", str(a), str(b)]) == 2
    assert "sample 4: k1 = " in capsys.readouterr().err
    assert cli.main(["compare", str(a), str(a), "--out", str(a / "cmp")]) == 2
    assert "inside the sweep folder" in capsys.readouterr().err


# ---------------------------------------------------------------- probability and search


def other_folder(out: Path, files: dict) -> Path:
    """A finished `iblf probability` or `iblf search` folder: its config and `files`."""
    out.mkdir()
    cfg = load_config(ROOT / "configs" / "case1_falsify.toml")
    (out / "config.toml").write_text(to_toml(cfg))
    for name, content in files.items():
        if isinstance(content, pd.DataFrame):
            content.to_parquet(out / name)
        else:
            (out / name).write_text(content)
    return out


def test_failure_probability_is_judged_on_its_upper_bound(tmp_path):
    import json

    subset = other_folder(tmp_path / "subset", {"meta.json": json.dumps(
        {"command": "iblf probability", "estimate": 1e-3, "cov": 0.25})})  # fmt: skip
    # plain Monte Carlo, 17 of 64 failed, its config's interval at level 0.5 (which the
    # rule must not take for the 95 % bound)
    mc = other_folder(tmp_path / "mc", {"meta.json": json.dumps(
        {"command": "iblf probability", "estimator": "montecarlo", "estimate": 17 / 64,
         "cov": 0.2, "failed": 17, "simulations": 64, "interval": [0.22, 0.31],
         "level": 0.5})})  # fmt: skip
    # subset: upper = 1e-3 (1 + 1.96 * 0.25) = 1.49e-3; plain Monte Carlo: scipy's exact 95 %
    v = verdicts(subset, a="failure_probability <= 1.5e-3", b="failure_probability <= 1.48e-3")
    assert (v["a"].passed, v["b"].passed) == (True, False)
    from scipy.stats import binomtest

    high = binomtest(17, 64).proportion_ci(0.95, method="exact").high  # 0.391
    v = verdicts(mc, a=f"failure_probability <= {high + 1e-4}", b="failure_probability <= 0.35",
                 c=f"failure_probability <= {high - 1e-4}")  # fmt: skip
    assert (v["a"].passed, v["b"].passed, v["c"].passed) == (True, False, False)
    assert "17 of 64 failed" in v["a"].measured
    # a subset-type run that found no failure: its first level's one-sided 95 % bound
    none = other_folder(tmp_path / "none", {"meta.json": json.dumps(
        {"command": "iblf probability", "estimate": 0.0, "cov": math.inf,
         "upper_bound_95": 0.139})})  # fmt: skip
    v = verdicts(none, a="failure_probability <= 0.5", b="failure_probability <= 0.1")
    assert (v["a"].passed, v["b"].passed) == (True, False)
    with pytest.raises(IblfError, match="needs an `iblf sweep` result folder"):
        verdicts(mc, m="margin_rel_min >= 0")


def test_a_search_verdict(tmp_path):
    worst = '{"value": -0.01, "command": "iblf simulate X --out Y --set k1=0.5"}'
    table = pd.DataFrame({"method": ["random", "cmaes"], "reached": [0.0, 0.25]})
    found = other_folder(tmp_path / "found", {"table.parquet": table, "worst.json": worst})
    table["reached"] = 0.0
    none = other_folder(tmp_path / "none", {"table.parquet": table, "worst.json": worst})
    assert not verdicts(found, f="falsified == false")["f"].passed
    assert verdicts(found, f="falsified == false")["f"].rerun.endswith("--set k1=0.5")
    assert verdicts(none, f="falsified == false")["f"].passed
    assert verdicts(found, f="falsified == true")["f"].passed


def test_damaged_probability_and_search_folders_are_one_line_and_exit_2(tmp_path, capsys):
    import json

    base = {"command": "iblf probability", "estimate": 0.1, "cov": 0.2}
    metas = [[1, 2], base | {"cov": "x"}, base | {"failed": "x", "simulations": 10},
             base | {"failed": 11, "simulations": 10}, base | {"failed": 3},
             {"command": "iblf probability", "cov": 0.2}, base | {"estimate": None}]  # fmt: skip
    table = pd.DataFrame({"method": ["random"], "reached": [0.5]})
    searches = [({"value": "abc"}, table), ([1, 2], table),
                ({"value": 0.1}, table.drop(columns="reached")),
                ({"value": 0.1}, table.assign(reached=["lots"]))]  # fmt: skip
    probability = rules_file(tmp_path / "p.toml", p="failure_probability <= 0.5")
    search = rules_file(tmp_path / "s.toml", f="falsified == false")
    cases = [(other_folder(tmp_path / f"p{i}", {"meta.json": json.dumps(m)}), probability)
             for i, m in enumerate(metas)]  # fmt: skip
    cases += [(other_folder(tmp_path / f"s{i}", {"worst.json": json.dumps(w), "table.parquet": t}),
               search) for i, (w, t) in enumerate(searches)]  # fmt: skip
    for folder, rules in cases:
        assert cli.main(["check", str(folder), "--expect", str(rules)]) == 2, folder
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "not a finished" in err, (folder, err)
        assert "iblf sweep" not in err  # never taken for a partial sweep
    assert cli.main(["check", str(cases[-1][0])]) == 2  # no --expect: it keeps no rules
    assert "keeps no expect.toml" in capsys.readouterr().err


def test_a_junit_path_that_cannot_be_written_is_refused_first(tmp_path, capsys):
    folder = write_folder(tmp_path / "f", make_rows(8))
    rules = rules_file(tmp_path / "r.toml", m="margin_rel_min >= 0")
    (tmp_path / "file").write_text("")
    os.mkfifo(tmp_path / "pipe")  # not a regular file: never replaced by the report
    for where in (tmp_path, tmp_path / "file" / "x.xml", tmp_path / "pipe"):
        assert cli.main(["check", str(folder), "--expect", str(rules), "--junit", str(where)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--junit" in err


def test_sweep_check_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "never"
    cases = [
        (["--check"], "--check: the config has no [expect] table"),
        (["--junit", str(tmp_path / "r.xml")], "--junit reports the verdicts of --check"),
        (["--check", "--set", 'expect.a="margin_rel_min >= A"'], "judged by `iblf compare A B`"),
        (["--check", "--set", 'expect.f="falsified == false"'], "`iblf search` result folder"),
    ]
    falsify = str(ROOT / "configs" / "case1_falsify.toml")
    margin = ["--check", "--set", 'expect.m="margin_rel_min >= 0"']
    for command, config in (("probability", falsify), ("search", falsify)):
        cases.append(([command, config, *margin], "needs an `iblf sweep` result folder"))
    for extra, why in cases:
        argv = extra if extra[0] in ("probability", "search") else ["sweep", str(SMOKE), *extra]
        assert cli.main([*argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and why in err, err
        assert not out.exists()


def test_a_refused_comparison_leaves_nothing_behind(tmp_path, capsys):
    a = write_folder(tmp_path / "a", make_rows(16))
    b = write_folder(tmp_path / "b", make_rows(16))
    Store(b).remove_part(0)  # a partial B
    assert cli.main(["compare", str(a), str(b)]) == 2
    assert "a partial sweep" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]
