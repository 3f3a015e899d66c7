"""Shared helpers for the numerics tests.

The test process is set up as the `iblf` command sets up its own (`iblf_jax.setup()`,
before JAX starts: one XLA CPU device per core, float64 on), as diffrax's tests enable
x64 in their conftest; importing the package itself changes nothing
(`tests/test_process.py`). float32 runs ask for it through `Spec.dtype`. Horizons are
short by default.

The suite has two tiers. The quick tier, the plain `pytest` of the README, holds every
test that compiles no large rollout program of its own, plus one representative of each
of the main numerics checks on Case 1 (the smoke sweep and `iblf simulate` through the
command line, the frozen rollout against scipy's DOP853, the projection against the
numpy reference, a batch against single runs, a user's controller). The full tier,
marked `slow`, holds the rest: the located, graded and tsit5 steps, other dtypes, Case 2,
the baselines' sweeps, the order studies, Dask and the segmented and pooled rollouts,
each of which compiles programs no quick test needs. `pytest --full` runs both;
`pytest -m slow` the full tier alone; a run that names a file or a test runs all of it;
`.ci/run` runs the quick tier, then the full. A test goes in the full tier when its own
programs take more than a few seconds to compile and another quick test already covers
its command or its concept.

Each test process (each xdist worker), and every process its tests start, shares one JAX
persistent compilation cache in a fresh temporary folder (`pytest_configure`): many tests
compile the same rollout (the CLI tests each start a process that runs the small
config's sweep), and an executable read from the cache is the one XLA would have
compiled, so no result changes. The folder is new for every session, so a run never
depends on an earlier one. The workers do not share one: JAX writes an entry in place,
and a worker could read another's half-written file.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from typing import NamedTuple

import iblf_jax as ib

ib.setup(compilation_cache=False)  # before the first JAX computation; the cache: below

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


def pytest_configure(config):
    """One compilation cache for this process and the processes its tests start."""
    folder = tempfile.mkdtemp(prefix="iblf-jax-test-cache-")
    config._iblf_cache = folder
    os.environ.update({"JAX_COMPILATION_CACHE_DIR": folder,
                       "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"})  # fmt: skip
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


# The files that take longest (most of it XLA compiling their rollouts), longest first:
# the two workers take files in collection order (`--dist loadfile`), so these start
# first and the short files fill in at the end, instead of a long file starting last
# while the other worker idles. Only the order matters; a file not named keeps its place
# after these.
LONGEST_FIRST = (
    "test_graded.py", "test_located.py", "test_tsit5.py", "test_rollout.py", "test_baselines.py",
    "test_search.py", "test_projection.py", "test_result_folder.py", "test_gate_ci.py",
    "test_dask.py",
    "test_sweep.py", "test_cache.py", "test_audit.py", "test_segments.py", "test_probability.py",
    "test_fast.py", "test_integrator.py", "test_order3.py", "test_objective.py",
    "test_user_models.py", "test_search_folder.py", "test_docs.py", "test_sensitivity.py",
    "test_search_units.py", "test_rbf.py", "test_process.py", "test_batching.py",
)  # fmt: skip


# Files that compile the same rollout programs (the same spec and batch, measured by
# hashing every program the suite compiles): each group runs in one worker, one file
# after the other, so the second file finds the programs in the process's own caches
# instead of compiling them again at the same time on the other worker (the persistent
# cache only helps a program compiled before). Worth about 60 s of the two workers' time.
SHARED_PROGRAMS = (
    ("test_located.py", "test_tsit5.py"),
    ("test_fast.py", "test_projection.py"),
    ("test_graded.py", "test_rollout.py"),
    ("test_search.py", "test_dask.py"),
    ("test_sweep.py", "test_result_folder.py", "test_summary_tables.py"),
)


def _work_unit(nodeid: str) -> str:
    """The file of a test, or the first file of its `SHARED_PROGRAMS` group."""
    path = nodeid.split("::", 1)[0]
    name = path.rsplit("/", 1)[-1]
    for group in SHARED_PROGRAMS:
        if name in group:
            return path[: len(path) - len(name)] + group[0]
    return path


def pytest_xdist_make_scheduler(config, log):
    """`--dist loadfile` with the files of a `SHARED_PROGRAMS` group as one unit (any
    other `--dist`: xdist's own)."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class SharedProgramScheduling(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return _work_unit(nodeid)

    return SharedProgramScheduling(config, log)


def pytest_addoption(parser):
    parser.addoption("--full", action="store_true",
                     help="run the full tier too: the tests marked slow (see README)")  # fmt: skip


def _names_its_tests(config) -> bool:
    """Whether the command line names files or tests (not the `testpaths` default). An
    xdist worker is told by the controller (`pytest_configure_node`): its own arguments
    are always explicit."""
    worker = getattr(config, "workerinput", None)
    if worker is not None:
        return worker.get("iblf_names_its_tests", False)
    return config.args_source != pytest.Config.ArgsSource.TESTPATHS


@pytest.hookimpl(optionalhook=True)
def pytest_configure_node(node):
    node.workerinput["iblf_names_its_tests"] = _names_its_tests(node.config)


def _is_quick(config) -> bool:
    return not (config.getoption("full") or config.getoption("markexpr")
                or _names_its_tests(config))  # fmt: skip


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Say so when the full tier was left out (xdist's summary does not count the tests
    its workers deselect)."""
    if _is_quick(config) and not hasattr(config, "workerinput"):
        terminalreporter.write_line(
            "quick tier: the tests marked slow were left out (--full adds them, -m slow runs them)"
        )


def _quick_tier(config, items):
    """A plain run (no files or tests named, no `--full`, no `-m` of its own) leaves out
    the tests marked `slow`: the full tier, which `.ci/run` runs after the quick one. A
    run that names a file or a test runs every test it names."""
    if not _is_quick(config):
        return items
    kept, slow = [], []
    for item in items:
        (slow if item.get_closest_marker("slow") else kept).append(item)
    if slow:
        config.hook.pytest_deselected(items=slow)
    return kept


def pytest_collection_modifyitems(session, config, items):
    """The quick tier unless asked for more (`_quick_tier`); the longest files first
    (`LONGEST_FIRST`), each file's tests in their own order."""
    items[:] = _quick_tier(config, items)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    group = {name: g[0] for g in SHARED_PROGRAMS for name in g}
    order = {name: (rank.get(group.get(name, name), len(rank)), rank.get(name, len(rank)))
             for name in {item.path.name for item in items}}  # fmt: skip
    items.sort(key=lambda item: order[item.path.name])


def pytest_unconfigure(config):
    folder = getattr(config, "_iblf_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


class Run(NamedTuple):
    """One rollout: its spec, the parameter values used, metrics and the record."""

    spec: ib.Spec
    values: dict[str, float]
    metrics: dict[str, np.ndarray]  # numpy scalars, dtype kept
    rec: object  # `Record` with numpy leaves (None when not recorded)


def run_case(
    plant,
    *,
    t_final: float,
    dt: float = 1e-3,
    settle_time: float = 0.0,
    record_every: int | None = None,
    projection: str = "frozen",
    dtype: str = "float64",
    **overrides: float,
) -> Run:
    """Roll out `plant` with its default parameters updated by `overrides`.

    Uses the cached, jitted `compiled_simulate`, so tests that share a spec compile once.
    """
    spec = ib.Spec.from_times(plant, t_final, dt, settle_time, projection=projection, dtype=dtype)
    values = ib.default_params(plant)
    unknown = set(overrides) - set(values)
    assert not unknown, f"unknown parameter names {unknown}"
    values.update(overrides)
    p = ib.as_params(values, spec)
    if record_every is None:
        metrics, rec = ib.compiled_simulate(spec)(p), None
    else:
        metrics, rec = ib.compiled_simulate(spec, record_every=record_every)(p)
        rec = jax.tree.map(np.asarray, rec)
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    return Run(spec, values, metrics, rec)


@pytest.fixture(scope="session")
def simulate_case():
    """The `run_case` helper as a fixture."""
    return run_case
