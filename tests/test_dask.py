"""Sweeps on Dask: the same table as in-process, bit for bit, through worker deaths,
failing chunks and a killed client (CPU only, short horizons, one LocalCluster shared by
the module: two single-threaded worker processes).

Faults are injected with the test hook file (`IBLF_TEST_HOOKS`), which every worker
reads before each chunk through the task wrapper it preloads (`tests/faults.py`).
"""

from __future__ import annotations

import json
import logging
import signal
from pathlib import Path

import faults
import jax
import numpy as np
import pytest
from pandas.testing import assert_frame_equal

from iblf_jax import cli
from iblf_jax.config import parse_config, to_toml
from iblf_jax.sweep.chunks import chunk_table, run_chunk, sample_table
from iblf_jax.sweep.executors import DaskExecutor, worker_environment
from iblf_jax.sweep.runner import IncompleteSweep, read_rows, run_sweep
from iblf_jax.sweep.store import Store

distributed = pytest.importorskip("distributed")

SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64", "audit": 0}
VARY = {"k1": {"low": 0.2, "high": 2.0}, "x1_0": {"low": -0.6, "high": 0.6},
        "tau1": {"low": 0.005, "high": 0.2, "scale": "log"}}  # fmt: skip


def config(samples=22, chunk=4, method="sobol", **params):
    sweep = {"samples": samples, "method": method, "seed": 3, "chunk_size": chunk, "vary": VARY}
    return parse_config({"name": "d", "plant": "case1", "params": params, "simulation": SIM,
                         "sweep": sweep})  # fmt: skip


@pytest.fixture(scope="module")
def hooks(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("hooks") / "hooks.json"
    path.write_text("{}")
    return path


@pytest.fixture(scope="module")
def cluster(hooks):
    env = {**worker_environment(1), "IBLF_TEST_HOOKS": str(hooks)}
    kw = {"dashboard_address": None, "silence_logs": logging.ERROR}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, env=env,
                                  preload=[str(faults.PATH)], **kw) as c:  # fmt: skip
        yield c


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref"
    run_sweep(config(), out, quiet=True, report=False)
    return read_rows(out)


def set_hooks(path: Path, **hooks) -> None:
    path.write_text(json.dumps(hooks))


@pytest.mark.slow
def test_two_workers_give_the_in_process_table_bit_for_bit(tmp_path, cluster, hooks, reference):
    set_hooks(hooks)
    out = run_sweep(config(), tmp_path / "d", quiet=True, report=False,
                    scheduler=cluster.scheduler_address)  # fmt: skip
    rows = read_rows(out)
    assert_frame_equal(rows, reference, check_exact=True)
    assert set(rows["status"]) - {"ok"}, "the config should make some samples fail"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] and meta["invocations"][-1]["executor"].startswith("tcp://")


@pytest.mark.slow
def test_a_dask_sweeps_audit_runs_on_a_worker(tmp_path, cluster, hooks, monkeypatch):
    """The step-size audit of a Dask sweep runs where the chunks run: with this process's
    rollout broken, the audit still completes, and it re-ran the samples an in-process
    audit picks, to the same differences (rounding aside)."""
    import dataclasses

    from iblf_jax.sweep import chunks

    set_hooks(hooks)
    cfg = config()
    cfg = dataclasses.replace(cfg, simulation=dataclasses.replace(cfg.simulation, audit=4))
    local = run_sweep(cfg, tmp_path / "local", quiet=True, report=False)
    want = json.loads((local / "meta.json").read_text())["audit"]

    def not_here(*args, **kwargs):
        raise AssertionError("the client ran a rollout")

    monkeypatch.setattr(chunks, "run_padded", not_here)  # what run_chunk calls, here
    out = run_sweep(cfg, tmp_path / "d", quiet=True, report=False,
                    scheduler=cluster.scheduler_address)  # fmt: skip
    got = json.loads((out / "meta.json").read_text())["audit"]
    assert got["sample_ids"] == want["sample_ids"] and got["flagged"] == want["flagged"]
    for g, w in zip(got["metrics"], want["metrics"], strict=True):
        assert g["metric"] == w["metric"]
        if w["max_rel"] is not None:
            assert g["max_rel"] == pytest.approx(w["max_rel"], rel=1e-6, abs=1e-12), w["metric"]


@pytest.mark.slow
def test_more_parts_than_the_window_of_tasks_in_flight(tmp_path, cluster, hooks, reference):
    """11 parts on 2 workers: beyond the executor's first window of submitted tasks
    (`max(8, 4 * workers)`), each finished task lets the next one in, to the last part."""
    set_hooks(hooks)
    executor = DaskExecutor(cluster.scheduler_address)
    try:
        assert executor._in_flight() == 8 < 11
        out = run_sweep(config(chunk=2), tmp_path / "d", quiet=True, report=False,
                        executor=executor)  # fmt: skip
    finally:
        executor.close()
    assert sorted(Store(out).part_files()) == list(range(11))
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] and meta["invocations"][-1]["samples_run"] == 22


@pytest.mark.slow
def test_a_worker_killed_mid_chunk_loses_nothing(tmp_path, cluster, hooks, reference):
    marker = tmp_path / "died"
    set_hooks(hooks, exit_at=[1, 4], exit_marker=str(marker))
    out = run_sweep(config(), tmp_path / "d", quiet=True, report=False,
                    scheduler=cluster.scheduler_address)  # fmt: skip
    assert marker.exists(), "no worker died: the hook did not fire"
    rows = read_rows(out)
    assert list(rows["sample_id"]) == list(range(22))  # no duplicate, no missing id
    assert_frame_equal(rows, reference, check_exact=True)
    set_hooks(hooks)


@pytest.mark.slow
def test_a_chunk_that_always_raises_is_reported_and_the_rest_is_written(
    tmp_path, cluster, hooks, reference
):
    set_hooks(hooks, raise_at=[2])
    out = tmp_path / "d"
    with pytest.raises(IncompleteSweep, match=r"part 2 \(samples 8\.\.11\).*always raises"):
        run_sweep(config(), out, quiet=True, report=False, scheduler=cluster.scheduler_address)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is False
    assert [(f["part"], f["samples"]) for f in meta["failed_parts"]] == [(2, [8, 11])]
    assert sorted(Store(out).part_files()) == [0, 1, 3, 4, 5]
    set_hooks(hooks)
    run_sweep(config(), out, quiet=True, report=False, resume=True,
              scheduler=cluster.scheduler_address)  # fmt: skip
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    assert json.loads((out / "meta.json").read_text())["failed_parts"] == []


@pytest.mark.slow
def test_a_killed_client_resumes_locally(tmp_path, reference, capsys):
    """`iblf sweep --scheduler local:2` killed with SIGKILL; `--resume` in-process ends it."""
    from test_result_folder import cli_proc, wait_for_parts

    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(to_toml(config()))
    out = tmp_path / "d"
    hold = tmp_path / "hold"  # parts 2..5 wait while it exists: the client cannot finish
    hold.touch()
    args = ["sweep", str(cfg_path), "--out", str(out), "--quiet", "--scheduler", "local:2"]
    proc = cli_proc(args, {"hold_at": [2, 3, 4, 5], "hold": str(hold)}, tmp_path)
    wait_for_parts(out, 1, proc)
    # the Dask client owns the folder like any sweep
    assert cli.main(["sweep", str(cfg_path), "--out", str(out), "--resume", "--quiet"]) == 2
    assert f"pid {proc.pid}" in capsys.readouterr().err
    proc.send_signal(signal.SIGKILL)
    hold.unlink()  # a worker that outlived its client may finish a chunk: parts are atomic
    proc.communicate()
    assert len(Store(out).part_files()) < 6
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)


@pytest.mark.slow
def test_sharding_one_chunk_over_two_devices_gives_the_rows_of_one():
    devices = jax.local_devices()
    assert len(devices) >= 2, "the package asks XLA for one CPU device per core"
    cfg = config()
    table = chunk_table(cfg, 0, 8)
    one = run_chunk(cfg.spec(), table, 8, devices=devices[:1])
    two = run_chunk(cfg.spec(), table, 8, devices=devices[:2])
    assert_frame_equal(one, two, check_exact=True)


@pytest.mark.parametrize("method", ["sobol", "random", "lhs", "grid"])
@pytest.mark.parametrize("size", [1, 5, 7, 22])
def test_chunk_tables_equal_the_whole_table(method, size):
    if method == "grid":
        vary = {"k1": {"low": 0.2, "high": 2.0, "count": 4}, "x1_0": {"values": [-0.3, 0.1, 0.3]},
                "tau1": {"low": 0.01, "high": 0.2, "scale": "log", "count": 2}}  # fmt: skip
        sweep = {"method": "grid", "chunk_size": size, "vary": vary}
    else:
        sweep = {"samples": 22, "method": method, "seed": 5, "chunk_size": size, "vary": VARY}
    cfg = parse_config({"name": "c", "plant": "case1", "simulation": SIM, "sweep": sweep})
    whole = sample_table(cfg)
    n = len(whole)
    pieces = [chunk_table(cfg, a, min(n, a + size)) for a in range(0, n, size)]
    glued = np.concatenate([p.to_numpy() for p in pieces])
    assert np.array_equal(glued, whole.to_numpy())
    assert len(np.unique(whole[list(sweep["vary"])].to_numpy(), axis=0)) == n  # real draws


def test_a_bad_scheduler_is_one_line_before_anything_is_written(tmp_path, capsys, monkeypatch):
    from iblf_jax.sweep import executors

    monkeypatch.setattr(executors, "CONNECT_TIMEOUT", "2s")  # nobody listens: no need for 20
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text(to_toml(config()))
    for value in ("local:0", "nonsense", "tcp://127.0.0.1:1"):  # the last: nobody listens
        code = cli.main(
            ["sweep", str(cfg_path), "--out", str(tmp_path / "o"), "--scheduler", value]
        )
        err = capsys.readouterr().err
        assert code == 2 and "--scheduler" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
