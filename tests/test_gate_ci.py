"""The CI example's commands (`examples/ci/gate.sh`), run as a CI job runs them, on the
smoke config cut to a tiny batch: a passing `[expect]` exits 0 with a valid JUnit
report, a failing one exits 1 naming the deciding sample and its re-run line, and a
comparison with the baseline folder judges the regression rules. One sweep for the
module (`gate.sh` in a subprocess); everything else reads its folder.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pandas as pd
import pytest

from iblf_jax import cli
from iblf_jax import metrics as mt

ROOT = Path(__file__).resolve().parent.parent
CI = ROOT / "examples" / "ci"
TINY = {"t_final": 0.5, "settle_time": 0.25, "audit": 0}  # the smoke config, cut down
PASSING = {"margin": "margin_rel_min >= 0.0", "tail": "z1_tail_max.q95 <= 1.0",
           "feasible": "feasible >= 0.1", "finite": "count.nonfinite <= 0"}  # fmt: skip
FAILING = {"margin": "margin_rel_min >= 0.9", "feasible": "feasible >= 0.1"}


def config_text(expect: dict) -> str:
    """configs/smoke.toml with 16 samples over 0.5 s, and `expect` as its [expect] table."""
    text = (ROOT / "configs" / "smoke.toml").read_text()
    text = text.replace("samples = 48", "samples = 16").replace("t_final = 2.0", "t_final = 0.5")
    text = text.replace("settle_time = 1.0", "settle_time = 0.25\naudit = 0")
    raw = tomllib.loads(text)
    assert raw["simulation"] | TINY == raw["simulation"] and raw["sweep"]["samples"] == 16
    return text + "\n[expect]\n" + "".join(f'{k} = "{v}"\n' for k, v in expect.items())


@pytest.fixture(scope="module")
def gated(tmp_path_factory):
    """`gate.sh CONFIG OUT` (no baseline yet), as the CI job runs it."""
    base = tmp_path_factory.mktemp("ci job")  # a space in every path
    config = base / "robustness.toml"
    config.write_text(config_text(PASSING))
    out = base / "results" / "ci"
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    proc = subprocess.run([str(CI / "gate.sh"), str(config), str(out)], cwd=base, env=env,
                          capture_output=True, text=True, timeout=900)  # fmt: skip
    return base, config, out, proc


@pytest.mark.slow
def test_a_passing_expectation_exits_0_with_a_valid_junit_report(gated):
    xmlschema = pytest.importorskip("xmlschema")  # the `test` extra installs it
    import xml.etree.ElementTree as ET

    _, _, out, proc = gated
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if re.match(r"(PASS|FAIL) ", line)]
    assert [line.split(":")[0] for line in lines] == [f"PASS {k}" for k in PASSING]
    report = Path(f"{out}.check.xml")
    xmlschema.XMLSchema(str(ROOT / "tests" / "data" / "junit.xsd")).validate(str(report))
    names = [c.get("name") for c in ET.parse(report).getroot().iter("testcase")]
    assert names == list(PASSING)
    assert tomllib.loads((out / "expect.toml").read_text())["expect"] == PASSING


@pytest.mark.slow
def test_a_failing_expectation_exits_1_with_the_deciding_sample(gated, capsys):
    # The same sweep with a failing rule: `--resume` re-runs nothing (the rules are not
    # part of the fingerprint), `--check` judges the new rules and exits 1.
    base, _, out, _ = gated
    parts = {p.name: p.stat().st_mtime_ns for p in (out / "samples").iterdir()}
    failing = base / "failing.toml"
    failing.write_text(config_text(FAILING))
    junit = base / "failing.xml"
    code = cli.main(["sweep", str(failing), "--out", str(out), "--resume", "--quiet", "--check",
                     "--junit", str(junit)])  # fmt: skip
    assert code == 1
    assert {p.name: p.stat().st_mtime_ns for p in (out / "samples").iterdir()} == parts
    text = capsys.readouterr().out.splitlines()
    rows = pd.read_parquet(out / "samples").sort_values("sample_id")
    worst = int(rows.sample_id[rows.margin_rel_min.idxmin()])
    i = next(i for i, line in enumerate(text) if line.startswith("FAIL margin: "))
    assert f"sample {worst}" in text[i] and text[i + 1].startswith(f"  re-run sample {worst}: ")
    rerun = shlex.split(text[i + 1].split(": ", 1)[1])
    assert rerun[:3] == ["iblf", "simulate", str(out / "config.toml")]
    assert f"--set k1={rows.k1[rows.sample_id == worst].item()!r}" in text[i + 1]
    assert any(line.startswith("PASS feasible") for line in text)
    assert "<failure" in junit.read_text()
    # the folder's rules are the last config's: `iblf check DIR` alone judges them
    assert cli.main(["check", str(out)]) == 1


@pytest.mark.slow
def test_the_comparison_step_against_a_baseline(gated, capsys):
    base, _, out, _ = gated
    baseline = base / "baseline"
    if not baseline.exists():
        shutil.copytree(out, baseline)  # the folder a main-branch run keeps
    code = cli.main(["compare", str(baseline), str(out), "--out", str(base / "ci-vs-baseline"),
                     "--expect", str(CI / "regression.toml"),
                     "--junit", str(base / "compare.xml")])  # fmt: skip
    assert code == 0
    said = capsys.readouterr().out
    assert "status changed on 0" in said and "3 of 3 expectations pass" in said
    assert (base / "ci-vs-baseline" / "compare.md").is_file()


def test_the_ci_files_run_the_gate_on_files_that_exist():
    from iblf_jax.config import load_config
    from iblf_jax.gate.check import sweep_rules
    from iblf_jax.gate.folders import read_expect

    for job in ("github-actions.yml", "gitlab-ci.yml"):
        line = next(x for x in (CI / job).read_text().splitlines() if "gate.sh" in x)
        words = shlex.split(line.split(":", 1)[1] if line.lstrip().startswith("run") else
                            line.strip().lstrip("- "))  # fmt: skip
        script, config, _, _, rules = words
        assert (ROOT / script).is_file() and (ROOT / config).is_file() and (ROOT / rules).is_file()
    cfg = load_config(CI / "robustness.toml")
    assert sweep_rules(cfg, True, "x.xml") is cfg.expect  # a sweep can judge every rule
    names = mt.metric_names(cfg.plant_model, "iblf")
    assert all(r.relative for r in read_expect(CI / "regression.toml", names).rules)
