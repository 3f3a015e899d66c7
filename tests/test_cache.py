"""The user's persistent compilation cache (`iblf_jax/cache.py`).

A second run of the same command reads every program from the cache (JAX's compile log
says "cache hit" for each program it would compile) and writes the same trajectory, bit
for bit, as the first run, which compiled them; the folder is private, a folder others
can write or another user owns is refused in one line, and a user's own
`JAX_COMPILATION_CACHE_DIR` wins. The test session's own cache (tests/conftest.py) is not
the one under test: each process here is given its own.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from pandas.testing import assert_frame_equal

from iblf_jax import cache

REPO = Path(__file__).resolve().parents[1]
SHORT = ["--set", "simulation.t_final=0.3", "--set", "simulation.settle_time=0.1"]
BAD = 'name = "bad"\nplant = "case1"\n[params]\nkk1 = 0.4\n'


def iblf(args, env: dict, cwd: Path, timeout=600) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("iblf")
    command = [str(exe) if exe.exists() else shutil.which("iblf"), *args]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def own_cache_env(root: Path, **extra: str) -> dict:
    """The environment with this test's cache and none of the session's."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    return {**env, cache.ENV: str(root), **extra}


def compiles(log: str) -> tuple[list[str], list[str]]:
    """The programs JAX compiled (or would have) and those it read from the cache."""
    wanted = re.findall(r"^Compiling (\S+?) with global shapes", log, re.M)
    hits = re.findall(r"^Persistent compilation cache hit for '(\S+?)'", log, re.M)
    return [w.replace("(", "_").rstrip(")") for w in wanted], hits


@pytest.mark.slow
def test_a_second_run_compiles_nothing_and_writes_the_same_trajectory(tmp_path):
    """The first run compiles its programs (the recorded run under its entry's name,
    `iblf_jax/executables.py`); the second reads the small ones from JAX's cache and
    loads the run's whole executable: it neither traces nor compiles it. Both write the
    trajectory of a run without any cache (`off`), bit for bit."""
    root = tmp_path / "cache"
    runs = {}
    for name, where in (("cold", root), ("warm", root), ("off", "off")):
        out = tmp_path / name
        done = iblf(["simulate", str(REPO / "configs/smoke.toml"), "--out", str(out), *SHORT],
                    own_cache_env(where, JAX_LOG_COMPILES="1"), tmp_path)  # fmt: skip
        assert done.returncode == 0, done.stderr
        runs[name] = (out, *compiles(done.stderr))
    (cold, cold_wanted, cold_hits), (warm, warm_wanted, warm_hits) = runs["cold"], runs["warm"]
    recorded = [w for w in cold_wanted if w.startswith("jit_simulate_recorded_")]
    assert len(recorded) == 1 and cold_hits == [] and "jit_simulate_recorded" in runs["off"][1]
    assert sorted(warm_hits) == sorted(warm_wanted) == sorted(set(cold_wanted) - set(recorded))
    for out in (cold, warm):
        assert_frame_equal(pd.read_parquet(out / "trajectory.parquet"),
                           pd.read_parquet(runs["off"][0] / "trajectory.parquet"),
                           check_exact=True)  # fmt: skip
    metrics = [
        json.loads((out / "metrics.json").read_text()) for out in (cold, warm, runs["off"][0])
    ]
    assert metrics[0]["metrics"] == metrics[1]["metrics"] == metrics[2]["metrics"]
    env = own_cache_env(root)
    (machine,) = root.iterdir()  # one machine's folder, all private
    assert machine.name == cache.machine_folder(env)
    for folder in (root, machine, machine / "executables"):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert any(p.name.startswith("jit_simulate_recorded") for p in machine.iterdir())
    (entry,) = (machine / "executables").iterdir()
    assert entry.name.startswith("simulate_recorded-")


@pytest.mark.slow
def test_a_second_sweep_neither_traces_nor_compiles_its_batches(tmp_path):
    """The first sweep compiles its batch program under its entry's name; the second
    loads it whole (no `jit_batched_rollout` to compile, nothing read from JAX's cache
    for it) and writes the same rows, bit for bit. That a loaded batch gives the traced
    program's columns: `tests/test_executables.py`."""
    root = tmp_path / "cache"
    runs = {}
    for name in ("cold", "warm"):
        out = tmp_path / name
        args = ["sweep", str(REPO / "configs/smoke.toml"), "--out", str(out), "--quiet", *SHORT,
                "--set", "sweep.samples=16", "--set", "simulation.audit=0"]  # fmt: skip
        done = iblf(args, own_cache_env(root, JAX_LOG_COMPILES="1"), tmp_path)
        assert done.returncode == 0, done.stderr
        runs[name] = (out, *compiles(done.stderr))
    (cold, cold_wanted, _), (warm, warm_wanted, warm_hits) = runs["cold"], runs["warm"]
    batched = [w for w in cold_wanted if w.startswith("jit_batched_rollout_")]
    assert len(batched) == 1 and not any(w.startswith("jit_batched") for w in warm_wanted)
    assert sorted(warm_hits) == sorted(warm_wanted) == sorted(set(cold_wanted) - set(batched))
    rows = [pd.read_parquet(out / "samples") for out in (cold, warm)]
    assert len(rows[0]) == 16
    assert_frame_equal(rows[0], rows[1], check_exact=True)
    (machine,) = root.iterdir()
    assert [p.name.split("-")[0] for p in (machine / "executables").iterdir()] == [
        "batched_rollout"
    ]


def test_a_folder_others_can_write_is_refused_in_one_line(tmp_path):
    # A config refused after the process set-up: a user's plant (a config of the built-in
    # ones is refused before it), here Case 1's under another name, with a bad parameter.
    (tmp_path / "own_plant.py").write_text(
        "from dataclasses import replace\n\nfrom iblf_jax.plants.case1 import CASE1\n\n"
        "PLANT = replace(CASE1, name='own')\n"
    )
    (tmp_path / "bad.toml").write_text(BAD.replace('"case1"', '"own_plant:PLANT"'))
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    done = iblf(["sweep", "bad.toml"], own_cache_env(shared), tmp_path, timeout=300)
    lines = done.stderr.splitlines()
    assert done.returncode == 2 and len(lines) == 2, done.stderr
    assert lines[0] == (
        f"iblf: warning: the compilation cache {shared} can be written by others (mode 777); "
        f"a cached program runs as you; running without it (set {cache.ENV}=off to turn it off)"
    )
    assert lines[1].startswith("iblf sweep: error: params.kk1") and list(shared.iterdir()) == []


PROBE = r"""
import json, sys
import jax
from iblf_jax.cache import use_compilation_cache
ours, theirs = sys.argv[1:]
seen = []
for environ in ({"IBLF_CACHE_DIR": ours, "JAX_COMPILATION_CACHE_DIR": theirs},
                {"IBLF_CACHE_DIR": "off"}, {"IBLF_CACHE_DIR": ""}, {"IBLF_CACHE_DIR": ours}):
    seen.append([use_compilation_cache(environ), jax.config.jax_compilation_cache_dir,
                 jax.config.jax_persistent_cache_min_compile_time_secs])
print(json.dumps(seen))
"""


def test_a_users_own_jax_cache_wins_and_off_turns_it_off(tmp_path):
    """In a fresh process: `JAX_COMPILATION_CACHE_DIR`, `off` and empty leave JAX's
    settings as they are and create nothing; then the cache is ours, every program in it."""
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    done = subprocess.run([sys.executable, "-P", "-c", PROBE, str(ours), str(theirs)], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert seen[:3] == [[None, None, 1.0]] * 3  # JAX's defaults, untouched
    (machine,) = ours.iterdir()
    assert seen[3] == [None, str(machine), 0.0] and not theirs.exists()


def test_the_trust_rule(tmp_path, monkeypatch):
    new = tmp_path / "a" / "b"
    old_umask = os.umask(0)  # even with nothing masked, a new folder is private
    try:
        assert cache.private_folder(new) is None
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE(new.stat().st_mode) == 0o700
    new.chmod(0o770)
    assert "can be written by others (mode 770)" in cache.private_folder(new)
    new.chmod(0o755)  # others may read: a cached program is no secret
    assert cache.private_folder(new) is None
    monkeypatch.setattr(os, "getuid", lambda: new.stat().st_uid + 1)
    assert cache.private_folder(new) == (
        f"the compilation cache {new} belongs to another user (uid {new.stat().st_uid})"
    )
    monkeypatch.undo()
    monkeypatch.setattr(os, "access", lambda path, mode: False)  # as a read-only mount says
    assert cache.private_folder(new) == f"the compilation cache {new} cannot be written"
    monkeypatch.undo()
    (tmp_path / "file").write_text("")
    assert cache.private_folder(tmp_path / "file").endswith("(File exists)")


@pytest.mark.parametrize(
    ("environ", "expected"),
    [
        ({}, Path.home() / ".cache" / "iblf-jax"),
        ({"XDG_CACHE_HOME": "/x/cache"}, Path("/x/cache/iblf-jax")),
        ({"XDG_CACHE_HOME": "relative"}, Path.home() / ".cache" / "iblf-jax"),  # XDG: ignored
        ({"IBLF_CACHE_DIR": "/y", "XDG_CACHE_HOME": "/x"}, Path("/y")),
        ({"IBLF_CACHE_DIR": "off"}, None),
        ({"IBLF_CACHE_DIR": "OFF"}, None),
        ({"IBLF_CACHE_DIR": ""}, None),
    ],
)
def test_where_the_cache_lives(environ, expected):
    assert cache.cache_root(environ) == expected


def test_each_machine_has_its_own_folder(monkeypatch):
    here = cache.machine_folder({})
    assert here == cache.machine_folder({})  # the same machine: the same folder
    assert cache.machine_folder({"JAX_PLATFORMS": "cuda"}) != here
    monkeypatch.setattr(cache, "host_cpu", lambda: "flags : fpu sse sse2")  # another CPU
    assert cache.machine_folder({}) != here
