"""The documentation cannot rot: the site builds strictly, and every example runs.

The Python on the pages and in the README lives in files under examples/, included by
the pages (`--8<--` snippets) and run here on short horizons; each example is loaded by
its path (importlib), so nothing is added to sys.path. The build runs `mkdocs build
--strict` into a temporary folder: a broken link, a missing snippet file or an API
reference to a name that no longer exists fails it.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SNIPPET = re.compile(r'--8<-- "(examples/[^":]+)(?::[\w:-]+)?"')
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
# The examples the tests run (the order-3 plant in tests/test_order3.py, on the horizon
# of its own compiles); a new example must be added here (test below).
RUN_HERE = {"examples/quickstart.py", "examples/reading_results.py", "examples/slurm.py"}
RUN_ELSEWHERE = {
    "examples/order3/plant.py": "tests/test_order3.py",
    "examples/order3/controller.py": "tests/test_user_models.py",
}


def load_example(relpath: str):
    """A file under examples/, loaded by its path (no sys.path change)."""
    path = ROOT / relpath
    name = "example_" + relpath.removesuffix(".py").replace("/", "_")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md"))


def included_examples() -> set[str]:
    return {m for p in pages() for m in SNIPPET.findall(p.read_text())}


# ---------------------------------------------------------------- the site


@pytest.mark.slow
def test_mkdocs_build_is_strict_and_passes(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    cmd = [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path)]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "index.html").is_file()
    assert (tmp_path / "api" / "commands" / "index.html").is_file()
    # the API pages were generated from docstrings, not left as `:::` lines
    html = (tmp_path / "api" / "commands" / "index.html").read_text()
    assert "iblf_jax.sweep.runner.run_sweep" in html and ":::" not in html


def test_every_api_reference_has_a_docstring():
    """The API pages render docstrings: a referenced name without one would be a bare
    signature (the strict build passes on it, so this checks it)."""
    griffe = pytest.importorskip("griffe")
    refs = [r for p in pages() for r in re.findall(r"^::: ([\w.]+)", p.read_text(), re.M)]
    assert len(refs) > 20
    package = griffe.GriffeLoader(search_paths=[str(ROOT)]).load("iblf_jax")
    missing = [r for r in refs if not package[r.removeprefix("iblf_jax.")].docstring]
    assert not missing


def test_every_example_is_on_a_page_and_run_here():
    files = {str(p.relative_to(ROOT)) for p in (ROOT / "examples").rglob("*.py")}
    files -= {f for f in files if f.endswith("__init__.py")}
    assert files == RUN_HERE | set(RUN_ELSEWHERE), "an example no test runs (add it to RUN_HERE)"
    assert included_examples() >= files, "an example is on no page"
    for example, test in RUN_ELSEWHERE.items():
        assert example in (ROOT / test).read_text()


def test_pages_hold_no_python_but_included_examples():
    """Python on a page comes from examples/ (run below), never typed into the page."""
    for page in pages():
        for block in FENCE.findall(page.read_text()):
            assert block.strip().startswith("--8<--"), f"{page.name}: inline Python"


def test_the_readme_python_is_an_example_verbatim():
    sources = "\n".join(p.read_text() for p in (ROOT / "examples").rglob("*.py"))
    blocks = FENCE.findall((ROOT / "README.md").read_text())
    assert blocks, "the README has a Python example"
    for block in blocks:
        assert block in sources, f"README block not in examples/: {block[:60]!r}"


PATH = re.compile(
    r"(?<![\w/.-])((?:configs|experiments|examples|benchmarks|iblf_jax|tests)/[\w/.-]+\.(?:toml|py))"
)


def test_every_file_the_pages_name_exists():
    """A moved config, script or module breaks this, not a reader's command."""
    texts = {p: p.read_text() for p in [*pages(), ROOT / "README.md"]}
    missing = {
        f"{p.name}: {m}"
        for p, t in texts.items()
        for m in PATH.findall(t)
        if not (ROOT / m).exists()
    }
    assert not missing


def test_every_study_page_names_the_command_that_reproduces_it():
    for page in sorted((DOCS / "studies").glob("*.md")):
        if page.name == "index.md":
            continue
        text = page.read_text()
        assert "\n## Reproduce\n\n```bash\n" in text, page.name
        block = text.split("## Reproduce\n\n```bash\n", 1)[1].split("```", 1)[0]
        assert re.search(r"\b(iblf|python) ", block), page.name


@pytest.mark.parametrize(
    "path",
    sorted([*(ROOT / "experiments").rglob("*.toml"), *(ROOT / "examples").rglob("*.toml")]),
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_study_and_example_configs_load(path, monkeypatch):
    import tomllib

    from iblf_jax.config import load_config

    if set(tomllib.loads(path.read_text())) == {"expect"}:  # rules only (examples/ci/)
        from iblf_jax.gate.folders import read_expect
        from iblf_jax.metrics import metric_names
        from iblf_jax.plants import get_plant

        read_expect(path, metric_names(get_plant("case1"), "iblf"))
        return
    monkeypatch.syspath_prepend(str(ROOT))  # `examples.order3.plant:ORDER3`, as `iblf` finds it
    load_config(path).spec()


def test_the_readme_is_a_front_door():
    assert len((ROOT / "README.md").read_text().splitlines()) < 200


def test_ci_runs_the_readmes_test_command_first():
    """`.ci/run`'s first command is the README's test command (pip's `-q` aside), so a
    green CI means the README works; the full tier comes after it."""
    readme = [line for line in (ROOT / "README.md").read_text().splitlines()
              if line.startswith("python3 -m venv") and "pytest" in line]  # fmt: skip
    ci = [line.replace("pip install -q ", "pip install ")
          for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line and not line.startswith(("#", "set ", "cd "))]  # fmt: skip
    assert readme == ci[:1]
    assert ci[1:] == [".venv/bin/python -m pytest -q -m slow"]


# ---------------------------------------------------------------- the examples, short


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    out = tmp_path_factory.mktemp("quickstart")
    cwd = Path.cwd()
    os.chdir(ROOT)  # the examples name configs relative to the repository root
    try:
        folder = load_example("examples/quickstart.py").main(out=str(out), short=True)
    finally:
        os.chdir(cwd)
    return Path(folder)


@pytest.mark.slow
def test_quickstart_writes_a_run_and_a_sweep(quickstart):
    paper = quickstart.parent / "paper"
    assert (paper / "metrics.json").is_file() and (paper / "trajectory.parquet").is_file()
    import pandas as pd

    rows = pd.read_parquet(quickstart / "samples")
    assert len(rows) == 32 and rows.sample_id.tolist() == list(range(32))
    assert (quickstart / "summary.md").is_file()
    assert set(rows.status) <= {"ok", "state_violation", "input_violation", "infeasible"}


@pytest.mark.slow
def test_reading_results_reruns_a_row_alone_and_matches_it(quickstart, monkeypatch):
    monkeypatch.chdir(ROOT)
    mod = load_example("examples/reading_results.py")
    rows = mod.read(str(quickstart))
    ok = rows[rows.status == "ok"]
    sample = int(ok.sample_id.iloc[-1])
    row, alone = mod.rerun(str(quickstart), rows, sample)
    # the sweep's fast step against the single run's reference step, float64
    assert alone["status"] == "ok"
    assert alone["z1_tail_max"] == pytest.approx(row.z1_tail_max, rel=1e-9)
    assert alone["margin_rel_min"] == pytest.approx(row.margin_rel_min, rel=1e-9)


def test_slurm_example_makes_a_valid_sweep_call(monkeypatch):
    """Slurm is not here: the example's `sweep` is run up to the call of `run_sweep`, which
    must bind to the real signature, with the config and scheduler the page says."""
    import inspect

    from iblf_jax.sweep import runner

    calls = []

    def fake(*args, **kwargs):
        inspect.signature(real).bind(*args, **kwargs)
        calls.append((args, kwargs))
        return args[1]

    real = runner.run_sweep
    monkeypatch.setattr(runner, "run_sweep", fake)
    monkeypatch.chdir(ROOT)
    out = load_example("examples/slurm.py").sweep("tcp://scheduler:8786")
    (cfg, folder), kwargs = calls[0]
    assert cfg.name == "case1_robustness" and cfg.sweep.samples == 4194304
    assert kwargs == {"scheduler": "tcp://scheduler:8786"} and out == folder
