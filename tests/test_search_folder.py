"""A search, simulate and reproduce folder can be trusted as a sweep's: one owner, nothing
lost, nothing half-written, nothing deleted that the command did not write.

Concurrency, SIGKILL and Ctrl-C are exercised with real processes (the `iblf` console
script, as `tests/test_result_folder.py` launches it); the test hook file
(`IBLF_TEST_HOOKS`, read by the wrappers of `tests/faults.py`) makes each process pause
after a trial (`trial_pause`) or before its simulation (`simulate_pause`), so that the
test meets it mid-run. Ground truth is an uninterrupted in-process search of the same config,
compared bit for bit (its wall times aside).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal

from iblf_jax import cli
from iblf_jax.config import parse_config, to_toml
from iblf_jax.search import run as sr
from iblf_jax.search.run import search
from iblf_jax.sweep.store import Store

SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64"}  # as other folder tests
VARY = {"x1_0": {"low": 0.0, "high": 0.78}, "k1": {"low": 0.5, "high": 2.0}}
TRIALS = 4  # 2 methods x 2 trials
LAUNCH = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    f"sys.path.insert(0, {str(Path(__file__).parent)!r}); import faults; faults.install_cli(); "
    "sys.argv = ['iblf', *sys.argv[1:]]; import iblf_jax.cli; sys.exit(iblf_jax.cli.main())"
)


def raw(params=None, **search):
    table = {"objective": "robustness", "methods": ["random", "sobol"], "budget": 16,
             "trials": 2, "batch": 8, **search}  # fmt: skip
    out = {"name": "sf", "plant": "case1", "params": params or {}, "simulation": SIM,
           "sweep": {"samples": 8, "method": "random", "vary": VARY}, "search": table}  # fmt: skip
    return out


def write(path: Path, cfg) -> Path:
    path.write_text(to_toml(cfg))
    return path


def start(args, hooks: dict, tmp: Path, cache: Path | None = None) -> subprocess.Popen:
    """`iblf ARGS` with the test hooks; `cache`: a JAX compilation cache that processes
    running the same search share (the second one skips the compile)."""
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "hooks.json").write_text(json.dumps(hooks))
    env = {**os.environ, "IBLF_TEST_HOOKS": str(tmp / "hooks.json")}
    if cache is not None:
        env.update(
            JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0"
        )
    return subprocess.Popen([sys.executable, "-c", LAUNCH, *map(str, args)], env=env, cwd=tmp,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def wait_until(ready, proc: subprocess.Popen, timeout=180.0) -> None:
    t0 = time.time()
    while not ready():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, "the process did not get there in time"
        time.sleep(0.05)


def trial_files(out: Path) -> list[str]:
    folder = out / "trials"
    return sorted(p.name for p in folder.glob("*.parquet")) if folder.is_dir() else []


def run_cli(args, capsys) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def assert_same_search(out: Path, ref: Path) -> None:
    """The files of an uninterrupted search, bit for bit (wall times and paths aside)."""
    for name in ("history.parquet", "table.parquet"):
        a, b = pd.read_parquet(out / name), pd.read_parquet(ref / name)
        wall = ["wall_s_mean"] if "wall_s_mean" in a else []
        assert_frame_equal(a.drop(columns=wall), b.drop(columns=wall), check_exact=True)
    wa, wb = (json.loads((d / "worst.json").read_text()) for d in (out, ref))
    assert wa.pop("command").split("--set")[1:] == wb.pop("command").split("--set")[1:]
    assert wa == wb
    assert (out / "config.toml").read_text() == (ref / "config.toml").read_text()


@pytest.fixture
def counted(monkeypatch):
    """The trials a search actually runs (method objects' trials, in order)."""
    calls = []
    real = sr.run_trial

    def run_trial(method, seed, *args):
        calls.append((type(method).__name__.lower(), seed))
        return real(method, seed, *args)

    monkeypatch.setattr(sr, "run_trial", run_trial)
    return calls


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    """The processes the tests below meet mid-run, started before the in-process
    reference search so that their start-up overlaps it: a search that pauses after
    each trial (until killed) and a simulation that pauses holding its folder."""
    tmp = tmp_path_factory.mktemp("running")
    write(tmp / "c.toml", parse_config(raw()))
    write(tmp / "k2.toml", parse_config(raw(params={"k2": 2.5})))
    never = str(tmp / "never")
    procs = {
        "killed": start(["search", tmp / "c.toml", "--out", tmp / "killed" / "D", "--quiet"],
                        {"trial_pause": never}, tmp / "killed", tmp / "cache"),
        "simulate": start(["simulate", tmp / "k2.toml", "--out", tmp / "simulate" / "S"],
                          {"simulate_pause": never}, tmp / "simulate"),
    }  # fmt: skip
    yield tmp, procs
    for p in procs.values():
        if p.poll() is None:
            p.kill()
        p.communicate()


@pytest.fixture(scope="module")
def reference(running, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "search"
    search(parse_config(raw()), out, quiet=True)
    return out


# ---------------------------------------------------------------- one owner, nothing lost


@pytest.mark.slow
def test_a_second_search_is_refused_and_a_killed_one_resumes_to_the_same_result(
    running, reference, tmp_path, capsys, counted
):
    tmp, procs = running
    first, cfg_path, out = procs["killed"], tmp / "c.toml", tmp / "killed" / "D"
    other = write(tmp_path / "other.toml", parse_config(raw(params={"k2": 5.0})))
    wait_until(lambda: len(trial_files(out)) >= 1, first)
    for args in (["search", other, "--out", out, "--overwrite", "--quiet"],
                 ["search", cfg_path, "--out", out, "--resume", "--quiet"],
                 ["simulate", other, "--out", out]):  # fmt: skip
        code, _, err = run_cli(args, capsys)
        assert code == 2, args
        assert f"pid {first.pid}" in err and "one writer at a time" in err, err
        assert len(err.strip().splitlines()) == 1
    first.send_signal(signal.SIGKILL)  # mid-search, no cleanup at all: its lock goes with it
    first.communicate()
    kept = trial_files(out)
    assert 1 <= len(kept) < TRIALS
    assert (out / "config.toml").read_text() == to_toml(parse_config(raw()))  # not the other's
    code, _, err = run_cli(["search", cfg_path, "--out", out, "--resume", "--quiet"], capsys)
    assert code == 0, err
    assert len(counted) == TRIALS - len(kept)  # only the missing trials ran
    assert_same_search(out, reference)


@pytest.mark.slow
def test_ctrl_c_keeps_the_finished_trials_and_says_how_to_resume(
    running, reference, capsys, counted
):
    tmp, _ = running
    out = tmp / "interrupted" / "D"
    args = ["search", tmp / "c.toml", "--out", out, "--quiet"]
    proc = start(args, {"trial_pause": str(tmp / "never")}, tmp / "interrupted", tmp / "cache")
    try:
        wait_until(lambda: len(trial_files(out)) >= 1, proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    m = re.fullmatch(rf"iblf: interrupted; (\d) of {TRIALS} trials kept in (\S+); iblf search "
                     r"CONFIG --out (\S+) --resume completes it", line)  # fmt: skip
    assert m, err
    assert int(m.group(1)) == len(trial_files(out)) >= 1
    assert Path(m.group(2)) == Path(m.group(3)) == out
    code, _, err = run_cli(["search", tmp / "c.toml", "--out", out, "--resume", "--quiet"], capsys)
    assert code == 0, err
    assert len(counted) == TRIALS - int(m.group(1))
    assert_same_search(out, reference)


def test_a_second_simulate_is_refused_and_writes_nothing(running, tmp_path, capsys):
    tmp, procs = running
    first, out = procs["simulate"], tmp / "simulate" / "S"
    other = write(tmp_path / "other.toml", parse_config(raw(params={"k2": 5.0})))
    wait_until(lambda: f"pid {first.pid}" in Store(out).owner(), first)
    for args in (["simulate", other, "--out", out, "--overwrite"],
                 ["simulate", other, "--out", out]):  # fmt: skip
        code, _, err = run_cli(args, capsys)
        assert code == 2 and f"pid {first.pid}" in err and "one writer at a time" in err, err
        assert len(err.strip().splitlines()) == 1
    assert os.listdir(out) == [".lock"]  # the refused runs wrote nothing
    first.send_signal(signal.SIGKILL)
    first.communicate()
    with Store(out).lock("write after a killed owner"):  # its lock went with it
        pass


def test_reproduce_is_refused_while_its_folder_is_owned(tmp_path, capsys, monkeypatch):
    from iblf_jax import reproduce as rp

    ran = []
    monkeypatch.setattr(rp, "simulate_into", lambda *a, **k: ran.append(a))
    out = tmp_path / "R"
    owner = Store(out)
    owner.acquire("hold the folder")
    try:
        for extra in ([], ["--overwrite"]):
            code, _, err = run_cli(["reproduce", "--out", out, *extra], capsys)
            assert code == 2 and f"pid {os.getpid()}" in err and "one writer at a time" in err
    finally:
        owner.release()
    assert ran == [] and os.listdir(out) == [".lock"]


# ---------------------------------------------------------------- resume: only what is valid


def test_resume_with_another_config_is_refused_in_one_line(tmp_path, reference, capsys):
    out = tmp_path / "D"
    shutil.copytree(reference, out)
    cfg_path = write(tmp_path / "c.toml", parse_config(raw()))
    files = lambda: {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.name != ".lock"}  # noqa: E731
    before = files()
    code, _, err = run_cli(["search", cfg_path, "--out", out, "--resume", "--quiet",
                            "--set", "search.seed=1"], capsys)  # fmt: skip
    assert code == 2 and "config differs" in err and "seed" in err, err
    assert len(err.strip().splitlines()) == 1
    assert files() == before
    with pytest.raises(ValueError, match="holds no search"):
        search(parse_config(raw()), tmp_path / "empty", resume=True)
    with pytest.raises(ValueError, match="exclude each other"):
        search(parse_config(raw()), out, resume=True, overwrite=True)
    assert not (tmp_path / "empty").exists() and files() == before


def test_a_hand_edited_config_toml_is_named_and_resume_puts_it_back(
    tmp_path, reference, capsys, counted
):
    """Every trial proves the config that wrote it; a `config.toml` edited since is not
    a reason to run every trial again: `--resume` with it is refused in one line saying
    so, and `--resume` with the config the search was run with puts it back and keeps
    every trial (none is run)."""
    out = tmp_path / "D"
    shutil.copytree(reference, out)
    original = (out / "config.toml").read_text()
    edited = original.replace("k1 = 0.5\n", "k1 = 0.6\n")
    assert edited != original
    (out / "config.toml").write_text(edited)
    code, _, err = run_cli(["search", out / "config.toml", "--out", out, "--resume",
                            "--quiet"], capsys)  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "config.toml was changed after its trials were written" in err
    assert (out / "config.toml").read_text() == edited and counted == []
    cfg_path = write(tmp_path / "c.toml", parse_config(raw()))
    code, _, err = run_cli(["search", cfg_path, "--out", out, "--resume", "--quiet"], capsys)
    assert code == 0 and "is put back" in err, err
    assert (out / "config.toml").read_text() == original and counted == []
    assert_same_search(out, reference)


def test_resume_reruns_an_edited_trial(tmp_path, reference, capsys, counted):
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = tmp_path / "D"
    shutil.copytree(reference, out)
    part = out / "trials" / "random-1.parquet"
    table = pq.read_table(part)
    values = table.column("objective").to_numpy().copy()
    values[3] -= 5.0  # a worse worst case, the proof kept
    table = table.set_column(1, "objective", pa.array(values))
    pq.write_table(table.replace_schema_metadata(pq.read_schema(part).metadata), part)
    stale = out / "trials" / ".random-0.parquet.k3j9x_ab.tmp"  # a write killed mid-way
    stale.write_bytes(b"PAR1")
    search(parse_config(raw()), out, resume=True)
    err = capsys.readouterr().err
    assert "random-1.parquet: its objective values do not match their checksum" in err
    assert not stale.exists()
    assert counted == [("random", 1)]
    assert_same_search(out, reference)


# ---------------------------------------------------------------- --overwrite, the worst line


def test_the_worst_line_writes_beside_the_folder_and_overwrite_keeps_user_files(
    tmp_path, reference, capsys
):
    command = json.loads((reference / "worst.json").read_text())["command"].split()
    rerun = Path(command[command.index("--out") + 1])
    assert rerun == reference.with_name("search-worst")
    out = tmp_path / "D"
    shutil.copytree(reference, out)
    cfg_path = write(tmp_path / "c.toml", parse_config(raw()))
    for notes in ("worst/notes.txt", "notes.txt"):
        (out / notes).parent.mkdir(exist_ok=True)
        (out / notes).write_text("mine")
        code, _, err = run_cli(["search", cfg_path, "--out", out, "--overwrite", "--quiet"], capsys)
        assert code == 2 and "notes.txt" in err and "nothing was deleted" in err, err
        assert (out / notes).read_text() == "mine" and len(trial_files(out)) == TRIALS
        (out / notes).unlink()
    (out / "worst").rmdir()
    search(parse_config(raw()), out, overwrite=True, quiet=True)
    assert_same_search(out, reference)


# ---------------------------------------------------------------- refused before anything


def test_a_search_too_large_for_memory_is_refused_leaving_nothing(tmp_path, monkeypatch):
    def computed(*a, **k):
        raise AssertionError("the search started computing")

    monkeypatch.setattr(sr, "run_methods", computed)
    out = tmp_path / "D"
    cfg = parse_config(raw(budget=1_000_000_000))
    match = (r"search\.budget = 1000000000: .* GiB of host memory.* GiB available; "
             r"allowed here: search\.budget <= \d+")  # fmt: skip
    with pytest.raises(ValueError, match=match) as err:
        search(cfg, out, quiet=True)
    assert "\n" not in str(err.value)
    assert not out.exists()


def test_execution_is_said_to_be_ignored(tmp_path, capsys):
    cfg_path = write(tmp_path / "c.toml", parse_config(raw()))
    with cfg_path.open("a") as f:  # to_toml leaves [execution] out: it is no part of results
        f.write('\n[execution]\nscheduler = "local:2"\n')
    (tmp_path / "D").mkdir()
    (tmp_path / "D" / "notes.txt").write_text("mine")
    code, _, err = run_cli(["search", cfg_path, "--out", tmp_path / "D"], capsys)
    assert code == 2  # not empty: refused, after the warning
    assert "warning: [execution] is ignored" in err.splitlines()[0]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"budgit": 3}, r"unknown key search\.budgit; allowed: objective, methods, budget"),
        ({"objective": "metric"},
         r"search\.objective = 'metric' needs search\.metric, one of .*margin_rel_min"),
        ({"objective": "metric", "metric": "z1_max", "stop_at_threshold": True},
         r"search\.stop_at_threshold = True: .*set search\.threshold"),
        ({"methods": ["gradient"], "starts": 4, "sobol_starts": 8, "budget": 12},
         r"search\.budget = 12: .*no gradient step: use a budget > 12"),
    ],
)  # fmt: skip
def test_search_settings_are_refused_at_load(change, match):
    with pytest.raises(ValueError, match=match):
        parse_config(raw(**change))


def test_the_settings_next_to_those_refused_load():
    parse_config(raw(methods=["gradient"], starts=4, sobol_starts=8, budget=13))
    parse_config(raw(objective="metric", metric="z1_max", stop_at_threshold=True, threshold=0.1))
    parse_config(raw(stop_at_threshold=True))  # robustness stops at its default threshold 0
    assert np.isclose(parse_config(raw(stop_at_threshold=True)).search.target, 0.0)
