"""Where the test suite's time goes: a pytest plugin, and the table it makes.

    PYTHONPATH=benchmarks .venv/bin/python -m pytest -q -p suite_profile
    .venv/bin/python benchmarks/suite_profile.py [DIR]

As a plugin (`-p suite_profile`, in every xdist worker) it records for each test its
wall time and JAX's backend compiles (`jax.monitoring`'s compile events: their count
and seconds, and each program's name and seconds), and writes them to
`DIR/suite-profile-<worker>.json` (`DIR`: `$IBLF_SUITE_PROFILE`, else the system's
temporary folder). Run as a script it reads those files and prints the totals, the
files by time and the programs that took longest. Nothing here asserts anything: the
figures move with the machine's load, the counts do not.
"""

from __future__ import annotations

import collections
import json
import os
import sys
import tempfile
import time
from pathlib import Path

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


def _folder() -> Path:
    return Path(os.environ.get("IBLF_SUITE_PROFILE") or tempfile.gettempdir())


# ---------------------------------------------------------------- the plugin

_rows: list[dict] = []
_now: dict = {}


def _on_duration(event: str, secs: float, **kw) -> None:
    if event == COMPILE_EVENT and _now:
        _now["compile_s"] += secs
        _now["programs"].append((str(kw.get("fun_name", "?")), secs))


def pytest_configure(config) -> None:
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def pytest_runtest_protocol(item, nextitem):
    _now.clear()
    _now.update(test=item.nodeid, compile_s=0.0, programs=[], start=time.perf_counter())


def pytest_runtest_logfinish(nodeid, location) -> None:
    if _now.get("test") == nodeid:
        row = dict(_now, wall_s=time.perf_counter() - _now["start"])
        row.pop("start")
        _rows.append(row)
        _now.clear()


def pytest_sessionfinish(session) -> None:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    if worker == "main" and not _rows:
        return  # the xdist controller runs no tests
    path = _folder() / f"suite-profile-{worker}.json"
    path.write_text(json.dumps(_rows))


# ---------------------------------------------------------------- the table


def report(folder: Path) -> None:
    paths = sorted(folder.glob("suite-profile-*.json"))
    rows = [r for p in paths for r in json.loads(p.read_text())]
    if not rows:
        sys.exit(f"no suite-profile-*.json in {folder}")
    wall = sum(r["wall_s"] for r in rows)
    comp = sum(r["compile_s"] for r in rows)
    programs = [(r["test"], name, s) for r in rows for name, s in r["programs"]]
    print(f"{len(rows)} tests, {wall:.0f} s of the workers' time, {comp:.0f} s "
          f"({comp / wall:.0%}) compiling {len(programs)} programs")  # fmt: skip
    files = collections.defaultdict(lambda: [0.0, 0.0, 0, 0])
    for r in rows:
        f = files[r["test"].split("::", 1)[0]]
        f[0] += r["wall_s"]
        f[1] += r["compile_s"]
        f[2] += len(r["programs"])
        f[3] += 1
    print(f"\n{'file':40s} {'wall s':>8s} {'compile s':>10s} {'programs':>9s} {'tests':>6s}")
    for name, (w, c, n, t) in sorted(files.items(), key=lambda kv: -kv[1][0])[:25]:
        print(f"{name:40s} {w:8.1f} {c:10.1f} {n:9d} {t:6d}")
    print(f"\n{'compile s':>9s}  program  test")
    for test, name, s in sorted(programs, key=lambda x: -x[2])[:25]:
        print(f"{s:9.1f}  {name}  {test}")


if __name__ == "__main__":
    report(Path(sys.argv[1]) if len(sys.argv) > 1 else _folder())
