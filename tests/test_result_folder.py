"""The result folder can be trusted: one owner, verified parts, nothing mixed or lost.

Concurrency, kills and Ctrl-C are exercised with real processes (`python -m iblf_jax.cli`);
a test hook file (`IBLF_TEST_HOOKS`, read by the task wrapper of `tests/faults.py`) slows
chunks down so that a second process meets the first one mid-sweep. Ground truth is an uninterrupted
in-process sweep of the same config, compared bit for bit.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import faults
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal

from iblf_jax import cli
from iblf_jax.config import load_config, parse_config, to_toml
from iblf_jax.sweep import runner
from iblf_jax.sweep.runner import read_rows, run_sweep
from iblf_jax.sweep.store import Store
from iblf_jax.sweep.summary import summarize

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "smoke.toml"
SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64", "audit": 0}
VARY = {"k1": {"low": 0.2, "high": 2.0}, "x1_0": {"low": -0.4, "high": 0.4}}


def raw_config(samples=12, chunk=4, vary=None, name="t", **params):
    sweep = {"samples": samples, "method": "sobol", "seed": 0, "chunk_size": chunk,
             "vary": vary or VARY}  # fmt: skip
    return {"name": name, "plant": "case1", "params": params, "simulation": SIM, "sweep": sweep}


def config(**kw):
    return parse_config(raw_config(**kw))


def write_config(path: Path, cfg) -> Path:
    path.write_text(to_toml(cfg))
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref"
    run_sweep(config(), out, quiet=True, report=False)
    return read_rows(out)


# The `iblf` console script, with SIGINT as a terminal delivers it: a parent (a shell
# running us in the background) may have started the test run with SIGINT ignored.
# Its chunk tasks (and its Dask workers') carry the faults of the hook file (tests/faults.py).
LAUNCH = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    f"sys.path.insert(0, {str(Path(__file__).parent)!r}); import faults; faults.install_cli(); "
    "sys.argv = ['iblf', *sys.argv[1:]]; import iblf_jax.cli; sys.exit(iblf_jax.cli.main())"
)


def cli_proc(args, hooks: dict | None, tmp: Path, started: Path | None = None, **kw):
    """`iblf ARGS` in a process with the test hooks; `started`: a file created once the
    command reads its arguments (tests/faults.py)."""
    env = {k: v for k, v in os.environ.items() if k not in ("IBLF_TEST_HOOKS", "IBLF_TEST_STARTED")}
    if started is not None:
        env["IBLF_TEST_STARTED"] = str(started)
    if hooks is not None:
        (tmp / "hooks.json").write_text(json.dumps(hooks))
        env["IBLF_TEST_HOOKS"] = str(tmp / "hooks.json")
        env.update(faults.worker_preload_env())
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    return subprocess.Popen([sys.executable, "-c", LAUNCH, *args], env=env, cwd=tmp, **pipes, **kw)


def wait_for_file(path: Path, proc: subprocess.Popen, timeout=600.0) -> None:
    """Wait until `path` exists (the timeout only stops a hung test)."""
    t0 = time.time()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, f"{path.name} never appeared"
        time.sleep(0.02)


def wait_for_parts(out: Path, count: int, proc: subprocess.Popen, timeout=600.0) -> None:
    """Wait for `count` parts (the timeout only stops a hung test: a loaded machine needs
    minutes to start a process that imports JAX and compiles)."""
    t0 = time.time()
    while len(Store(out).part_files()) < count:
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, "the sweep wrote no part in time"
        time.sleep(0.1)


def run_cli(args, capsys) -> tuple[int, str, str]:
    code = cli.main(args)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


# ---------------------------------------------------------------- 1. one owner at a time


@pytest.mark.slow
def test_a_second_writer_is_refused_and_a_dead_owner_does_not_block(tmp_path, reference, capsys):
    cfg_path = write_config(tmp_path / "c.toml", config())
    out = tmp_path / "D"
    hold = tmp_path / "hold"  # parts 1 and 2 wait while it exists: the owner cannot finish
    hold.touch()
    first = cli_proc(["sweep", str(cfg_path), "--out", str(out), "--quiet"],
                     {"hold_at": [1, 2], "hold": str(hold)}, tmp_path)  # fmt: skip
    wait_for_parts(out, 1, first)
    other = write_config(tmp_path / "other.toml", config(samples=32, k2=5.0))
    for args in (["sweep", str(other), "--out", str(out), "--overwrite", "--quiet"],
                 ["sweep", str(cfg_path), "--out", str(out), "--resume", "--quiet"],
                 ["summarize", str(out)]):  # fmt: skip
        code, _, err = run_cli(args, capsys)
        assert code == 2, args
        assert f"pid {first.pid}" in err and "one writer at a time" in err
        assert len(err.strip().splitlines()) == 1
    # the owner is killed (no cleanup at all): its lock goes with it
    first.send_signal(signal.SIGKILL)
    first.communicate()
    hold.unlink()
    assert Store(out).config_path.read_text() == to_toml(config())  # not the second sweep's
    code, _, err = run_cli(["sweep", str(cfg_path), "--out", str(out), "--resume", "--quiet"],
                           capsys)  # fmt: skip
    assert code == 0, err
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    meta = json.loads((out / "meta.json").read_text())
    killed = [i for i in meta["invocations"] if i["state"] == "killed"]
    # 2. the killed invocation is not forgotten: its samples come from its parts' proofs
    assert len(killed) == 1 and killed[0]["pid"] == first.pid and killed[0]["samples_run"] == 4
    assert sum(i["samples_run"] for i in meta["invocations"]) == 12
    assert meta["samples_run"] == 12 and meta["complete"] is True


@pytest.mark.slow
def test_two_resumes_at_once_do_not_both_work(tmp_path, reference):
    cfg_path = write_config(tmp_path / "c.toml", config())
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False, max_parts=1)
    hold = tmp_path / "hold"  # part 1 waits while it exists: the owner cannot finish
    hold.touch()  # before the other process has tried (and been refused)
    procs = [cli_proc(["sweep", str(cfg_path), "--out", str(out), "--resume", "--quiet"],
                      {"hold_at": [1], "hold": str(hold)}, tmp_path) for _ in range(2)]  # fmt: skip
    t0 = time.time()
    while all(p.poll() is None for p in procs):
        assert time.time() - t0 < 600, "neither process was refused"
        time.sleep(0.1)
    hold.unlink()
    results = [(*p.communicate(timeout=600), p.returncode) for p in procs]
    codes = sorted(r[2] for r in results)
    assert codes == [0, 2], results
    refused = next(r for r in results if r[2] == 2)
    assert "one writer at a time" in refused[1]
    assert_frame_equal(read_rows(out), reference, check_exact=True)


# ---------------------------------------------------------------- 2. parts prove their contents


def test_a_copied_part_is_named_refused_by_summarize_and_rerun_by_resume(tmp_path, reference):
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False)
    parts = out / "samples"
    shutil.copy(parts / "part-00001.parquet", parts / "part-00002.parquet")
    with pytest.raises(ValueError, match=r"part-00002\.parquet: claims part 1, samples 4\.\.7"):
        summarize(out, figures=False)
    assert len(pd.read_parquet(parts)) == 12  # the row count alone would pass
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    summarize(out, figures=False)


@pytest.mark.parametrize(
    "damage", ["truncate", "foreign_config", "drop_rows", "no_proof", "edit_value"]
)
def test_a_damaged_part_is_named_and_rerun(tmp_path, reference, capsys, damage):
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False)
    part = out / "samples" / "part-00001.parquet"
    if damage == "truncate":
        part.write_bytes(part.read_bytes()[:300])
    elif damage == "foreign_config":  # a valid part of a sweep with other params
        other = tmp_path / "other"
        run_sweep(config(k2=5.0), other, quiet=True, report=False)
        shutil.copy(other / "samples" / "part-00001.parquet", part)
    elif damage == "drop_rows":  # proof kept, one row gone
        import pyarrow.parquet as pq

        table = pq.read_table(part)
        pq.write_table(table.slice(0, 3), part)
    elif damage == "edit_value":  # one metric changed, every id and the proof kept
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pq.read_table(part)
        i = table.column_names.index("margin_rel_min")
        values = table.column(i).to_numpy().copy()
        values[2] = -5.0
        edited = table.set_column(i, "margin_rel_min", pa.array(values))
        pq.write_table(edited.replace_schema_metadata(table.schema.metadata), part)
        assert pq.read_schema(part).metadata == table.schema.metadata
    else:  # rewritten by hand, without the proof
        pd.read_parquet(part).to_parquet(part, index=False)
    with pytest.raises(ValueError, match=r"part-00001\.parquet"):
        summarize(out, figures=False)
    capsys.readouterr()
    run_sweep(config(), out, resume=True, report=False)
    assert "part-00001.parquet" in capsys.readouterr().err
    assert_frame_equal(read_rows(out), reference, check_exact=True)


def test_stray_files_in_samples_are_ignored_and_temporaries_cleaned(tmp_path, reference):
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False, max_parts=2)
    (out / "samples" / "notes.txt").write_text("not a part")
    stale = out / "samples" / ".part-00002.parquet.k3j9x_ab.tmp"
    stale.write_bytes(b"PAR1 killed mid-write")
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    assert not stale.exists()
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    assert summarize(out, figures=False).headline.startswith("12 samples")


# ---------------------------------------------------------------- 3. every simulated value


@pytest.mark.parametrize("override", ["tau1=-1.0", "k1=-5", "tau1=0", "x1_0=5.0"])
def test_simulate_validates_parameters_that_a_sweep_varies(tmp_path, capsys, override):
    sweep_cfg = write_config(tmp_path / "config.toml", config(vary={
        "k1": {"low": 0.2, "high": 2.0}, "tau1": {"low": 0.01, "high": 0.1},
        "x1_0": {"low": -0.4, "high": 0.4}}))  # fmt: skip
    for path in (SMOKE, sweep_cfg):
        code, _, err = run_cli(["simulate", str(path), "--set", override,
                                "--out", str(tmp_path / "run")], capsys)  # fmt: skip
        assert code == 2 and override.split("=")[0] in err, (path, err)
        assert not (tmp_path / "run").exists()


def test_a_sweep_refuses_an_invalid_base_value_of_a_varied_parameter():
    with pytest.raises(ValueError, match=r"params\.tau1 = 0\.0"):
        parse_config(raw_config(vary={"tau1": {"low": 0.01, "high": 0.1}}, tau1=0.0))


# ---------------------------------------------------------------- 4. simulate's folder


@pytest.mark.slow
def test_simulate_refuses_a_non_empty_folder_and_the_summary_hint_works(tmp_path, capsys):
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False)
    code, _, err = run_cli(["simulate", str(out / "config.toml"), "--out", str(out)], capsys)
    assert code == 2 and "not empty" in err and "--overwrite" in err
    summary = summarize(out, figures=False)
    hint = summary.markdown.split("```\n")[1].strip()
    args = shlex.split(hint)
    assert args[0] == "iblf"
    code, _, err = run_cli(args[1:], capsys)
    assert code == 0, err
    worst = summary.worst.set_index("metric").loc["margin_rel_min"]
    rerun = json.loads((Path(args[args.index("--out") + 1]) / "metrics.json").read_text())
    assert rerun["metrics"]["margin_rel_min"] == pytest.approx(worst["worst"], rel=1e-9)
    # the sweep folder is untouched, so its own --overwrite still works
    run_sweep(config(), out, quiet=True, report=False, overwrite=True)
    # a second simulate into the same folder needs --overwrite, which replaces it
    again = args[1:]
    assert run_cli(again, capsys)[0] == 2
    assert run_cli([*again, "--overwrite"], capsys)[0] == 0


def test_simulate_overwrite_keeps_foreign_files(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    args = ["simulate", str(SMOKE), "--set", "simulation.t_final=0.5",
            "--set", "simulation.settle_time=0.2", "--out", str(out), "--overwrite"]  # fmt: skip
    code, _, err = run_cli(args, capsys)
    assert code == 2 and "notes.txt" in err and "nothing was deleted" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


# ---------------------------------------------------------------- 5. --overwrite deletes only ours


@pytest.fixture(scope="module")
def reported(tmp_path_factory) -> Path:
    """A finished sweep with its summary and figures, for the tests to copy."""
    out = tmp_path_factory.mktemp("reported") / "D"
    run_sweep(config(), out, quiet=True, report=True)
    return out


@pytest.mark.parametrize("where", ["samples/notes.txt", "figures/notes.txt", "notes.txt"])
def test_overwrite_refuses_foreign_files_inside_the_sweep_folders(tmp_path, reported, where):
    out = shutil.copytree(reported, tmp_path / "D")
    (out / where).write_text("mine")
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    with pytest.raises(ValueError, match=r"did not write.*notes\.txt.*nothing was deleted"):
        run_sweep(config(), out, quiet=True, report=False, overwrite=True)
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before


@pytest.mark.parametrize("name", ["meta.json", "config.toml", "summary.md"])
def test_overwrite_refuses_a_folder_where_a_file_of_ours_belongs(tmp_path, reported, name):
    """`meta.json/` (or another of the sweep's files) as a folder: refused before
    anything is deleted, not half-way through the deleting, and no lock file is left."""
    out = shutil.copytree(reported, tmp_path / "D")
    (out / name).unlink()
    (out / name).mkdir()
    (out / name / "notes.txt").write_text("mine")
    (out / ".lock").unlink()
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    with pytest.raises(ValueError, match=rf"did not write: \['{re.escape(name)}/'\]; nothing"):
        run_sweep(config(), out, quiet=True, report=False, overwrite=True)
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before


# ---------------------------------------------------------------- 6. degenerate summaries


@pytest.mark.parametrize(
    ("case", "samples", "params", "vary"),
    [
        ("all fail at t = 0, log-scale axis", 8, {"uc": 0.05},
         {"tau1": {"low": 0.01, "high": 0.3, "scale": "log"}, "k1": {"low": 0.2, "high": 2.0}}),
        ("all ok", 8, {}, VARY),
        ("one sample", 1, {}, {"tau2": {"low": 0.01, "high": 0.3, "scale": "log"}}),
        ("constant column", 4, {}, {"k1": {"values": [1.0]}, "tau1": {"values": [0.05]}}),
    ],
)  # fmt: skip
def test_a_summary_never_fails_on_a_degenerate_sweep(tmp_path, capsys, case, samples, params, vary):
    cfg = config(samples=samples, vary=vary, **params)
    out = run_sweep(cfg, tmp_path / "D", quiet=True, report=True)
    assert (out / "summary.md").is_file(), case
    again = summarize(out, figures=False)  # run_sweep's report drew them
    rows = read_rows(out)
    assert again.headline.startswith(f"{samples} samples")
    if case.startswith("all fail"):
        assert (rows["status"] != "ok").all() and rows["t_fail"].eq(0).all()
        assert again.worst.set_index("metric").loc["z1_tail_max", "worst"] != again.worst.set_index(
            "metric").loc["z1_tail_max", "worst"]  # NaN: no ok sample to take it from  # fmt: skip
    assert "Traceback" not in capsys.readouterr().err


# ---------------------------------------------------------------- 7. filesystem errors


def test_filesystem_errors_are_one_line_and_exit_2(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    cfg_path = write_config(tmp_path / "c.toml", config())
    bad_utf8 = tmp_path / "latin1.toml"
    bad_utf8.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    cases = [
        (["sweep", str(cfg_path), "--out", str(a_file)], "is a file"),
        (["sweep", str(cfg_path), "--out", str(a_file / "sub")], "is a file"),
        (["simulate", str(cfg_path), "--out", str(a_file / "sub")], "is a file"),
        (["reproduce", "--out", str(a_file)], "is a file"),
        (["sweep", str(tmp_path), "--out", str(tmp_path / "o")], "is a folder, not a TOML file"),
        (["sweep", str(bad_utf8)], f"{bad_utf8}"),
        (["summarize", str(tmp_path / "missing")], "does not exist"),
    ]
    for args, words in cases:
        code, _, err = run_cli(args, capsys)
        assert code == 2, args
        assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "UTF-8" in run_cli(["sweep", str(bad_utf8)], capsys)[2]


def test_reproduce_checks_its_folder_before_any_compute(tmp_path, capsys, monkeypatch):
    from iblf_jax import reproduce as rp

    ran = []
    monkeypatch.setattr(rp, "simulate_into", lambda *a, **k: ran.append(a))
    out = tmp_path / "r"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert run_cli(["reproduce", "--out", str(out)], capsys)[0] == 2
    assert run_cli(["reproduce", "--out", str(out), "--overwrite"], capsys)[0] == 2
    assert ran == [] and (out / "notes.txt").read_text() == "mine"


# ---------------------------------------------------------------- 8. size guard


def test_size_guard_refuses_before_allocating(tmp_path, capsys, monkeypatch):
    cfg_path = write_config(tmp_path / "c.toml", config())
    # --yes: past the run-time estimate's confirmation, to the size guard
    args = ["sweep", str(cfg_path), "--out", str(tmp_path / "o"), "--samples", "1000000000",
            "--yes", "--set", "sweep.method=lhs"]  # fmt: skip
    from iblf_jax.designs import sampling

    def never(*a, **k):  # no design row is drawn, no executor made: refused before both
        raise AssertionError("the sweep went past its size guard")

    monkeypatch.setattr(sampling, "_lhs_whole", never)
    monkeypatch.setattr(runner, "make_executor", never)
    code, _, err = run_cli(args, capsys)
    assert code == 2 and "GiB of host memory" in err and "available" in err
    assert not (tmp_path / "o").exists()
    # a design that never holds its rows is still bounded by what the machine has
    monkeypatch.setattr(runner, "_mem_available", lambda: 64 * 2**20)
    code, _, err = run_cli(args[:-2], capsys)
    assert code == 2 and "GiB of host memory" in err and not (tmp_path / "o").exists()


# ---------------------------------------------------------------- 9. Ctrl-C at any moment


@pytest.mark.parametrize("after", [0.3, 2.5, "first part"])
def test_ctrl_c_exits_130_cleanly_and_leaves_a_resumable_folder(tmp_path, reference, after):
    cfg_path = write_config(tmp_path / "c.toml", config())
    out = tmp_path / "D"
    started = tmp_path / "started"
    proc = cli_proc(["sweep", str(cfg_path), "--out", str(out), "--quiet"],
                    {"delay_s": 1.0}, tmp_path, started=started)  # fmt: skip
    if after == "first part":
        wait_for_parts(out, 1, proc)
    else:  # `after` seconds into the command's start-up (importing JAX), however loaded
        wait_for_file(started, proc)
        time.sleep(after)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Segmentation" not in err
    if Store(out).exists():
        run_sweep(config(), out, quiet=True, report=False, resume=True)
        assert_frame_equal(read_rows(out), reference, check_exact=True)


def test_sigterm_ends_like_ctrl_c_and_the_record_says_interrupted(tmp_path, reference):
    """A batch scheduler's SIGTERM: the lines of a Ctrl-C, saying so, exit code 143
    (128 + 15), the invocation recorded `interrupted` (not left `running`), and the
    folder resumes to the rows."""
    cfg_path = write_config(tmp_path / "c.toml", config())
    out = tmp_path / "D"
    proc = cli_proc(["sweep", str(cfg_path), "--out", str(out), "--quiet"],
                    {"delay_s": 1.0}, tmp_path)  # fmt: skip
    wait_for_parts(out, 1, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 143, err
    assert err.splitlines()[-1] == "iblf: interrupted (SIGTERM)" and "Traceback" not in err, err
    (invocation,) = json.loads((out / "meta.json").read_text())["invocations"]
    assert invocation["state"] == "interrupted" and invocation["pid"] == proc.pid
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)


# ---------------------------------------------------------------- 10. permissions follow the umask


def test_files_follow_the_umask(tmp_path):
    code = (
        "import os, sys; os.umask(0o022);"
        "from iblf_jax.files import write_text_atomic;"
        "write_text_atomic(sys.argv[1], 'x')"
    )
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "f.txt")], check=True)
    assert (tmp_path / "f.txt").stat().st_mode & 0o777 == 0o644
    code = code.replace("0o022", "0o027")
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "g.txt")], check=True)
    assert (tmp_path / "g.txt").stat().st_mode & 0o777 == 0o640


# ---------------------------------------------------------------- 12. record_dt


def test_record_dt_rules():
    base = {"name": "r", "plant": "case1"}
    with pytest.raises(ValueError, match=r"record_dt = 2\.0: must be <= t_final"):
        parse_config({**base, "simulation": {"t_final": 1.0, "settle_time": 0.5,
                                             "record_dt": 2.0}})  # fmt: skip
    # a sweep with dt > 0.01 is fine: record_dt defaults to max(0.01, dt)
    sweep = {"samples": 2, "vary": {"k1": {"low": 0.1, "high": 1.0}}}
    sim = {"t_final": 1.0, "dt": 0.02, "settle_time": 0.5}
    cfg = parse_config({**base, "simulation": sim, "sweep": sweep})
    assert cfg.simulation.record_dt == 0.02 and cfg.record_every == 1
    assert load_config(SMOKE).simulation.record_dt == 0.01


# ---------------------------------------------------------------- 13. any folder name


def shell_words(line: str, cwd: Path) -> list[str]:
    """The words bash makes of a pasted command line (its `iblf` a shell function that
    prints them, NUL-separated)."""
    script = "iblf() { printf '%s\\0' iblf \"$@\"; }; " + line
    done = subprocess.run(["bash", "-c", script], cwd=cwd, capture_output=True, check=True)
    return done.stdout.decode().split("\0")[:-1]


def test_dot_dotdot_and_a_path_with_a_space_work_as_any_folder(
    tmp_path, reference, capsys, monkeypatch
):
    """`iblf sweep --out .` and `iblf summarize ..` in a folder whose name has a space and
    a non-ASCII letter: the rows are the reference's, and the re-run line of
    `summary.md`, pasted into bash, re-runs its sample beside the folder."""
    home = tmp_path / "my résults"
    home.mkdir()
    cfg_path = write_config(tmp_path / "c.toml", config())
    monkeypatch.chdir(home)
    code, _, err = run_cli(["sweep", str(cfg_path), "--out", ".", "--quiet"], capsys)
    assert code == 0, err
    assert_frame_equal(read_rows(home), reference, check_exact=True)
    md = (home / "summary.md").read_text()
    line = md.split("```\n")[1].strip()
    words = shell_words(line, home)
    assert words == shlex.split(line)
    sid = int(re.search(r"sample (\d+)\):", md).group(1))
    assert words[:5] == ["iblf", "simulate", "config.toml", "--out",
                         str(tmp_path / f"my résults-sample{sid}")]  # fmt: skip
    (home / "summary.md").unlink()
    (home / "sub").mkdir()
    monkeypatch.chdir(home / "sub")
    code, _, err = run_cli(["summarize", ".."], capsys)
    assert code == 0, err
    line = (home / "summary.md").read_text().split("```\n")[1].strip()
    words = shell_words(line, home / "sub")
    assert words[2] == "../config.toml"
    code, _, err = run_cli(words[1:], capsys)  # the pasted line, run
    assert code == 0, err
    rerun = json.loads((tmp_path / f"my résults-sample{sid}" / "metrics.json").read_text())
    row = reference.set_index("sample_id").loc[sid]
    assert rerun["metrics"]["margin_x1"] == pytest.approx(row["margin_x1"], rel=1e-9)
    assert rerun["params"]["k1"] == row["k1"] and rerun["params"]["x1_0"] == row["x1_0"]


def test_the_other_commands_default_folders_are_ignored_by_a_sweep(
    tmp_path, reference, monkeypatch
):
    """`results/NAME/probability`, `/search`, `/sensitivity` (and their re-run folders)
    beside a sweep in `results/NAME`: a plain sweep, `--resume` and `--overwrite` all
    work, and none of their files is touched; any other folder is still refused."""
    monkeypatch.chdir(tmp_path)
    out = Path("results") / "t"
    theirs = {"probability/config.toml": "p", "probability/meta.json": "{}",
              "search/trials/random-0.parquet": "s", "search-worst/metrics.json": "w",
              "sensitivity/samples/part-00000.parquet": "x",
              "probability-failure3/metrics.json": "f"}  # fmt: skip
    for name, text in theirs.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)
    run_sweep(config(), None, quiet=True, report=False, max_parts=1)
    run_sweep(config(), None, quiet=True, report=False, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    run_sweep(config(), None, quiet=True, report=True, overwrite=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    assert {name: (out / name).read_text() for name in theirs} == theirs
    (out / "notes").mkdir()
    with pytest.raises(ValueError, match=r"did not write: \['notes/'\]; nothing was deleted"):
        run_sweep(config(), None, quiet=True, report=False, overwrite=True)
    with pytest.raises(ValueError, match="is not empty"):
        run_sweep(config(), None, quiet=True, report=False)


@pytest.mark.parametrize(("command", "marks"), [
    ("probability", ("progress.npz",)), ("probability", ("levels.parquet", "probability.md")),
    ("search", ("trials/",)), ("search", ("worst.json", "history.parquet")),
])  # fmt: skip
def test_another_commands_folder_is_never_resumed_or_summarized_as_a_sweep(
    tmp_path, capsys, command, marks
):
    """A probability or search folder (its config.toml and a file only that command
    writes) is refused by `iblf sweep --resume`, `--overwrite` and `iblf summarize` in
    one line naming the command that wrote it, and nothing in it changes."""
    smoke = str(SMOKE)
    out = tmp_path / "their folder"
    out.mkdir()
    (out / "config.toml").write_text(to_toml(load_config(smoke)))
    for m in marks:
        (out / m).mkdir() if m.endswith("/") else (out / m).write_text("")
    before = sorted(p.name for p in out.rglob("*"))
    for argv in (["sweep", smoke, "--out", str(out), "--resume", "--quiet"],
                 ["sweep", smoke, "--out", str(out), "--overwrite", "--quiet"],
                 ["summarize", str(out)]):  # fmt: skip
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"is an `iblf {command}` result folder" in err, err
    assert sorted(p.name for p in out.rglob("*")) == before
    assert cli.main(["summarize", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
