"""The sweep runner, its files and the command line (docs/design.md §3-6).

Ground truth here is a loop of single runs (`compiled_simulate`) and pandas recomputation,
never a number the runner printed. Almost every test shares one tiny spec (Case 1,
t_final = 0.5 s, dt = 2e-3, float64) and one chunk size, so the batched rollout compiles
once for the file.
"""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal

import iblf_jax.batching as batching
import iblf_jax.sweep.chunks as chunks
import iblf_jax.sweep.store as store_mod
from iblf_jax import cli, files, integrate
from iblf_jax import metrics as mt
from iblf_jax.config import load_config, parse_config
from iblf_jax.integrate import compiled_simulate
from iblf_jax.params import as_params, param_names
from iblf_jax.plants import CASE1
from iblf_jax.sweep import figures
from iblf_jax.sweep.runner import read_rows, run_chunk, run_sweep, sample_table
from iblf_jax.sweep.summary import summarize

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "smoke.toml"

SIM = {
    "t_final": 0.5,
    "dt": 2e-3,
    "settle_time": 0.25,
    "dtype": "float64",
    "record_dt": 0.01,
    "audit": 0,
}  # the step-size audit has its own tests (tests/test_audit.py)
CHUNK = 4
# Wide enough that some samples stay ok, some fail at t = 0 (kc1 is varied with x1_0, so
# |x1_0| >= kc1 or an infeasible alpha_1(0) happens) and some fail mid-run (small tau1).
MIXED = {
    "k1": {"low": 0.1, "high": 8.0},
    "x1_0": {"low": -0.78, "high": 0.78},
    "kc1": {"low": 0.55, "high": 1.0},
    "tau1": {"low": 0.001, "high": 0.3, "scale": "log"},
    "uc": {"low": 2.0, "high": 10.0},
}
GOOD = {"k1": {"low": 0.2, "high": 2.0}, "x1_0": {"low": -0.4, "high": 0.4}}


def config(vary=None, samples=12, *, method="sobol", seed=0, params=None, chunk=CHUNK, name="t"):
    sweep = {"method": method, "seed": seed, "chunk_size": chunk, "vary": vary or MIXED}
    if samples is not None:
        sweep["samples"] = samples
    raw = {"name": name, "plant": "case1", "params": params or {}, "simulation": SIM}
    return parse_config({**raw, "sweep": sweep})


def sweep(cfg, out, **kw):
    kw.setdefault("quiet", True)
    kw.setdefault("report", False)
    return run_sweep(cfg, out, **kw)


def single(spec, row: pd.Series) -> dict:
    """One sample run alone (the jitted single rollout), decoded to a result row."""
    values = {n: float(row[n]) for n in param_names(spec.plant)}
    cols = jax.device_get(compiled_simulate(spec)(as_params(values, spec)))
    return mt.decode(cols, spec.plant)


def listing(folder: Path) -> list[str]:
    """Every file under `folder`, hidden ones included, relative and sorted."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def is_png(path: Path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- (d) no recompile


def test_one_trace_per_spec_and_chunk_size(tmp_path):
    batching._batched.cache_clear()
    before = batching.TRACE_COUNT
    cfg = config(samples=14)  # 4 chunks, the last one padded
    sweep(cfg, tmp_path / "a")
    assert len(read_rows(tmp_path / "a")) == 14
    assert batching.TRACE_COUNT - before == 1
    # new values of the varied parameters, other varied names, new fixed values: no trace
    sweep(config(samples=14, seed=5), tmp_path / "b")
    sweep(config(GOOD, samples=10, params={"k2": 3.0, "d_amp": 0.1}), tmp_path / "c")
    assert batching.TRACE_COUNT - before == 1
    assert not read_rows(tmp_path / "a")["k1"].equals(read_rows(tmp_path / "b")["k1"])
    # another settle_time: no trace either (`params.program_key`), and the tail follows it:
    # from t = 0 the tail is every step end (tail max = max), from 0.25 s it is not
    sweep_table = {"method": "sobol", "seed": 0, "chunk_size": CHUNK, "vary": MIXED, "samples": 14}
    sim0 = {**SIM, "settle_time": 0.0}
    sweep(parse_config({"name": "t", "plant": "case1", "simulation": sim0, "sweep": sweep_table}),
          tmp_path / "d")  # fmt: skip
    assert batching.TRACE_COUNT - before == 1
    rows, rows0 = read_rows(tmp_path / "a"), read_rows(tmp_path / "d")
    np.testing.assert_array_equal(rows["k1"], rows0["k1"])  # the same samples
    ok = ((rows["status"] == "ok") & (rows0["status"] == "ok")).to_numpy()
    assert ok.sum() >= 3
    np.testing.assert_array_equal(rows0["z1_tail_max"][ok], rows0["z1_max"][ok])
    assert (rows["z1_tail_max"].to_numpy()[ok] < rows["z1_max"].to_numpy()[ok]).any()


@pytest.mark.slow
def test_another_horizon_is_the_same_program_and_runs_to_its_own_end(tmp_path):
    """`t_final` is a traced loop bound (`params.program_key`): a sweep to 0.3 s after one
    to 0.5 s traces nothing new, and its rows are those of a rollout compiled for 0.3 s
    alone (`jax.jit` of `simulate_batch` on the spec itself: a scan of static length),
    bit for bit, so the bound is the one asked for, not the first program's."""
    batching._batched.cache_clear()
    before = batching.TRACE_COUNT
    table = {"method": "sobol", "seed": 0, "chunk_size": CHUNK, "vary": MIXED, "samples": 8}
    for t_final, out in ((0.5, "long"), (0.3, "short")):
        sim = {**SIM, "t_final": t_final, "settle_time": 0.1}
        cfg = parse_config({"name": "h", "plant": "case1", "sweep": table, "simulation": sim})
        sweep(cfg, tmp_path / out)
    assert batching.TRACE_COUNT - before == 1
    short = read_rows(tmp_path / "short")
    spec = cfg.spec()
    values = {n: short[n].to_numpy() for n in spec.param_names}
    alone = jax.jit(lambda q: integrate.simulate_batch(q, spec))(values)
    alone = mt.decode({k: np.asarray(v) for k, v in alone.items()}, spec.plant)
    for name in ("status", "t_fail", *mt.metric_names(spec.plant, "iblf")):
        np.testing.assert_array_equal(short[name].to_numpy(), alone[name], err_msg=name)
    assert not np.array_equal(short["z1_iae"], read_rows(tmp_path / "long")["z1_iae"])


# ---------------------------------------------------------------- (a) batched == single runs


def test_batched_equals_a_loop_of_single_runs(tmp_path):
    cfg = config(samples=14)  # not a multiple of CHUNK: the padded chunk is checked too
    spec = cfg.spec()
    rows = read_rows(sweep(cfg, tmp_path))
    statuses = set(rows["status"])
    assert "ok" in statuses and statuses - {"ok"}, statuses
    assert (rows["t_fail"] == 0).any(), "want a sample that fails at t = 0"
    assert (rows["t_fail"] > 0).any(), "want a sample that fails mid-run"
    names = mt.metric_names(spec.plant, "iblf")
    for _, row in rows.iterrows():
        alone = single(spec, row)
        got = row[list(names)].to_numpy(dtype=np.float64)
        want = np.array([alone[n] for n in names], dtype=np.float64)
        np.testing.assert_allclose(
            got, want, rtol=1e-12, atol=1e-15, equal_nan=True, err_msg=f"sample {row['sample_id']}"
        )
        assert row["status"] == alone["status"]
        assert row["fail_var"] == alone["fail_var"]
        np.testing.assert_array_equal(row["t_fail"], alone["t_fail"])


# ---------------------------------------------------------------- (b) failures stay local


def _row(**kw) -> dict:
    values = dict(config().params)
    values.update(kw)
    return values


def test_a_failing_sample_does_not_change_its_neighbours():
    spec = config().spec()
    a = _row(k1=0.5)
    b = _row(k1=1.5, x1_0=-0.2)
    c = _row(k1=2.4, x1_0=-0.52, kc1=0.76, tau1=0.0024, uc=9.0)  # fails mid-run
    at_zero = _row(x1_0=0.9, kc1=0.8)  # outside its barrier: fails at t = 0
    frame = pd.DataFrame([a, at_zero, b, c])
    frame.insert(0, "sample_id", np.arange(4))
    with_fail = run_chunk(spec, frame, CHUNK)
    assert list(with_fail["status"]) == ["ok", "state_violation", "ok", "infeasible"]
    assert with_fail.loc[1, "t_fail"] == 0.0 and with_fail.loc[1, "fail_var"] == "x1"
    assert with_fail.loc[3, "t_fail"] > 0.0
    assert with_fail.loc[1, mt.metric_names(CASE1, "iblf")].isna().all()  # no step end to report
    assert np.isfinite(with_fail.loc[[0, 2], list(mt.metric_names(CASE1, "iblf"))].to_numpy()).all()
    margins = [m for m in mt.metric_names(CASE1, "iblf") if m.startswith("margin_")]
    assert np.isfinite(with_fail.loc[3, margins].to_numpy(dtype=float)).all()  # up to t_fail

    # Same slots, the failing sample swapped for an ok one: the others are bitwise equal.
    swapped = frame.copy()
    swapped.loc[1, list(a)] = list(a.values())
    healed = run_chunk(spec, swapped, CHUNK)
    assert healed.loc[1, "status"] == "ok"
    assert_frame_equal(healed.iloc[[0, 2, 3]], with_fail.iloc[[0, 2, 3]], check_exact=True)
    # Other slots (the failing sample dropped, moved, twice): equal to rounding. XLA may
    # round a sample differently in another lane of the vector loops, by an ulp or so.
    keep = [0, 2, 3]
    without = run_chunk(spec, frame.iloc[keep], CHUNK)  # padded with a repeat of c
    assert_frame_equal(without, with_fail.iloc[keep].reset_index(drop=True), rtol=1e-12)
    moved = run_chunk(spec, frame.iloc[[1, 0, 2, 1]].reset_index(drop=True), CHUNK)
    assert_frame_equal(
        moved.iloc[[1, 2]].reset_index(drop=True),
        with_fail.iloc[[0, 2]].reset_index(drop=True),
        rtol=1e-12,
    )
    assert_frame_equal(moved.iloc[[0]], moved.iloc[[3]].set_axis([0]), rtol=1e-12)


# ---------------------------------------------------------------- (c) padding


def test_padding_writes_exactly_n_rows(tmp_path):
    cfg = config(samples=10)
    out = sweep(cfg, tmp_path)
    parts = sorted((out / "samples").glob("*.parquet"))
    assert [len(pd.read_parquet(p)) for p in parts] == [4, 4, 2]
    raw = pd.read_parquet(out / "samples")
    assert len(raw) == 10
    assert sorted(raw["sample_id"]) == list(range(10))
    assert not raw["sample_id"].duplicated().any()
    rows = read_rows(out)
    expected = sample_table(cfg)
    assert_frame_equal(rows[expected.columns], expected, check_exact=True)


def test_chunk_larger_than_the_sweep(tmp_path):
    out = sweep(config(samples=4, chunk=64), tmp_path)  # runs as one chunk of 4
    assert len(list((out / "samples").glob("*.parquet"))) == 1
    assert list(read_rows(out)["sample_id"]) == [0, 1, 2, 3]


# ---------------------------------------------------------------- (e) resume


@pytest.fixture
def reference(tmp_path):
    """An uninterrupted sweep of `config()` and its table."""
    out = sweep(config(), tmp_path / "reference")
    return read_rows(out)


def test_resumed_equals_uninterrupted(tmp_path, reference):
    cfg = config()
    out = tmp_path / "split"
    sweep(cfg, out, max_parts=1)
    assert listing(out / "samples") == ["part-00000.parquet"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is False
    sweep(cfg, out, resume=True, max_parts=1)
    assert len(listing(out / "samples")) == 2
    sweep(cfg, out, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is True and len(meta["invocations"]) == 3
    assert sum(meta["status_counts"].values()) == 12
    # resuming a complete sweep runs nothing and changes nothing
    sweep(cfg, out, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)


def test_crash_mid_chunk_leaves_whole_parts_and_resumes(tmp_path, reference, monkeypatch):
    cfg = config()
    out = tmp_path / "crash"
    real = chunks.run_chunk
    calls = []

    def flaky(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(chunks, "run_chunk", flaky)
    with pytest.raises(KeyboardInterrupt):
        sweep(cfg, out)
    monkeypatch.setattr(chunks, "run_chunk", real)
    assert listing(out / "samples") == ["part-00000.parquet"]
    assert list(pd.read_parquet(out / "samples")["sample_id"]) == [0, 1, 2, 3]
    assert json.loads((out / "meta.json").read_text())["complete"] is False
    assert not (out / "summary.md").exists()
    sweep(cfg, out, resume=True)
    rows = read_rows(out)
    assert list(rows["sample_id"]) == list(range(12))
    assert_frame_equal(rows, reference, check_exact=True)


def test_crash_while_writing_a_part_leaves_no_partial_file(tmp_path, reference, monkeypatch):
    cfg = config()
    out = tmp_path / "crash"
    real = store_mod.write_atomic
    calls = []

    def half_written(path, write):
        calls.append(path)
        if len(calls) == 2:

            def broken(f):
                f.write(b"PAR1 half a parquet file")
                raise KeyboardInterrupt

            return real(path, broken)
        return real(path, write)

    monkeypatch.setattr(store_mod, "write_atomic", half_written)
    with pytest.raises(KeyboardInterrupt):
        sweep(cfg, out)
    monkeypatch.setattr(store_mod, "write_atomic", real)
    assert listing(out / "samples") == ["part-00000.parquet"]
    assert len(pd.read_parquet(out / "samples")) == 4
    sweep(cfg, out, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)


def test_stale_temp_file_is_invisible_and_resume_completes(tmp_path, reference):
    """A process killed inside `write_atomic` (no cleanup) leaves a hidden temp file."""
    cfg = config()
    out = tmp_path / "killed"
    sweep(cfg, out, max_parts=1)
    stale = out / "samples" / ".part-00001.parquet.abc123.tmp"
    stale.write_bytes(b"PAR1 truncated")
    assert len(pd.read_parquet(out / "samples")) == 4  # pandas does not read it
    sweep(cfg, out, resume=True)
    assert_frame_equal(read_rows(out), reference, check_exact=True)


def test_write_atomic_removes_its_temp_file_on_error(tmp_path):
    target = tmp_path / "x.bin"

    def broken(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        files.write_atomic(target, broken)
    assert listing(tmp_path) == []
    files.write_atomic(target, lambda f: f.write(b"whole"))
    assert listing(tmp_path) == ["x.bin"] and target.read_bytes() == b"whole"


# ---------------------------------------------------------------- (f) determinism


def test_same_config_twice_gives_identical_tables(tmp_path, reference):
    again = read_rows(sweep(config(), tmp_path / "again"))
    assert_frame_equal(again, reference, check_exact=True)
    other = read_rows(sweep(config(seed=1), tmp_path / "other"))
    assert not other["k1"].equals(reference["k1"])


# ---------------------------------------------------------------- (g) folder rules


def test_resume_refuses_a_different_config(tmp_path):
    out = tmp_path / "s"
    sweep(config(), out, max_parts=1)
    # A refused resume takes the lock before it compares the configs, and the lock file
    # records when (to the second): every file but `.lock` must be untouched, byte for byte.
    before = {p: (out / p).read_bytes() for p in listing(out) if p != ".lock"}
    for changed in (config(seed=1), config(params={"k2": 3.0}), config(samples=16)):
        with pytest.raises(ValueError, match=r"config differs"):
            sweep(changed, out, resume=True)
    assert {p: (out / p).read_bytes() for p in listing(out) if p != ".lock"} == before
    assert ".lock" in listing(out)


def test_non_empty_dir_needs_resume_or_overwrite(tmp_path):
    out = tmp_path / "s"
    sweep(config(), out)
    before = {p: (out / p).read_bytes() for p in listing(out)}
    with pytest.raises(ValueError, match=r"not empty.*--resume.*--overwrite"):
        sweep(config(), out)
    with pytest.raises(ValueError, match=r"not empty"):
        sweep(config(seed=3), out)
    assert {p: (out / p).read_bytes() for p in listing(out)} == before

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"not empty"):
        sweep(config(), foreign)
    assert listing(foreign) == ["notes.txt"]


def test_overwrite_replaces_the_sweep(tmp_path):
    out = tmp_path / "s"
    sweep(config(), out)  # 12 samples, 3 parts
    new = config(GOOD, samples=6, seed=2)  # 2 parts: no part of the old sweep may survive
    sweep(new, out, overwrite=True)
    fresh = read_rows(sweep(new, tmp_path / "fresh"))
    assert_frame_equal(read_rows(out), fresh, check_exact=True)
    assert load_config(out / "config.toml") == new
    assert listing(out / "samples") == ["part-00000.parquet", "part-00001.parquet"]


def test_overwrite_refusal_leaves_the_folder_untouched(tmp_path):
    out = tmp_path / "s"
    sweep(config(), out)
    (out / "notes.txt").write_text("mine")
    before = listing(out)
    with pytest.raises(ValueError, match=r"notes\.txt"):
        sweep(config(seed=1), out, overwrite=True)
    assert listing(out) == before


def test_resume_without_a_sweep_is_an_error(tmp_path):
    with pytest.raises(ValueError, match=r"--resume.*no sweep"):
        sweep(config(), tmp_path, resume=True)
    assert listing(tmp_path) == []
    with pytest.raises(ValueError, match=r"--resume.*no sweep"):
        sweep(config(), tmp_path / "missing", resume=True)


def test_sweep_without_a_sweep_table_is_an_error(tmp_path):
    cfg = parse_config({"name": "t", "plant": "case1", "simulation": SIM})
    with pytest.raises(ValueError, match=r"no \[sweep\]"):
        run_sweep(cfg, tmp_path / "x", quiet=True)
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------- (h) files and columns


def test_every_file_and_column_is_there(tmp_path):
    cfg = config(samples=12)
    out = run_sweep(cfg, tmp_path / "full", quiet=True)
    raw = pd.read_parquet(out / "samples")
    expected = {
        "sample_id",
        *param_names(CASE1),
        *mt.metric_names(CASE1, "iblf"),
        "status",
        "t_fail",
        "fail_var",
    }
    assert set(raw.columns) == expected
    assert len(raw) == 12
    assert set(raw["status"]) <= set(mt.STATUSES)
    ok = raw["status"] == "ok"
    assert raw.loc[ok, "t_fail"].isna().all() and (raw.loc[ok, "fail_var"] == "").all()
    assert raw.loc[~ok, "t_fail"].notna().all()
    assert set(raw.loc[~ok, "fail_var"]) <= set(mt.fail_var_names(CASE1, "iblf"))

    assert load_config(out / "config.toml") == cfg
    meta = json.loads((out / "meta.json").read_text())
    assert {"jax", "numpy", "python"} <= set(meta["versions"]) and meta["versions"]["jax"]
    assert meta["devices"] and all(isinstance(d, str) for d in meta["devices"])
    assert meta["dtype"] == "float64" and meta["dt"] == SIM["dt"]
    start = datetime.fromisoformat(meta["start_time"])
    end = datetime.fromisoformat(meta["end_time"])
    assert start <= end
    assert meta["wall_time_s"] > 0
    assert meta["samples_per_second"] == pytest.approx(12 / meta["wall_time_s"])
    assert meta["status_counts"] == raw["status"].value_counts().to_dict()
    assert sum(meta["status_counts"].values()) == 12
    assert meta["complete"] is True

    for name in ("summary.md", "summary.parquet", "summary_bins.parquet"):
        assert (out / name).is_file(), name
    pngs = sorted((out / "figures").glob("*.png"))
    assert {p.name for p in pngs} >= {f"worst_vs_{n}.png" for n in MIXED}
    assert all(is_png(p) for p in pngs)

    rows = read_rows(out)
    worst = pd.read_parquet(out / "summary.parquet").set_index("metric")
    for metric in mt.metric_names(CASE1, "iblf"):
        if metric.startswith("margin_"):
            pool, want = rows, rows[metric].min()
        else:
            pool = rows[rows["status"] == "ok"]
            want = pool[metric].max()
        assert worst.loc[metric, "worst"] == want, metric
        pointed = rows[rows["sample_id"] == worst.loc[metric, "sample_id"]].iloc[0]
        assert pointed[metric] == want, metric
        for name in MIXED:
            assert worst.loc[metric, name] == pointed[name]
    bins = pd.read_parquet(out / "summary_bins.parquet")
    assert (bins.groupby("parameter")["samples"].sum() == 12).all()
    assert set(bins["parameter"]) == set(MIXED)
    text = (out / "summary.md").read_text()
    assert "Partial" not in text
    for status, count in raw["status"].value_counts().items():
        assert f"| {status} | {count} |" in text


def test_summarize_a_partial_sweep(tmp_path):
    out = sweep(config(samples=12), tmp_path / "partial", max_parts=1, report=True)
    assert not (out / "summary.md").exists()  # only a complete sweep reports by itself
    result = summarize(out, figures=False)
    assert len(result.rows) == 4
    assert "Partial sweep: 4 of 12 samples" in result.markdown
    assert (out / "summary.md").read_text() == result.markdown
    worst = pd.read_parquet(out / "summary.parquet").set_index("metric")
    first = pd.read_parquet(out / "samples")
    assert worst.loc["margin_rel_min", "worst"] == first["margin_rel_min"].min()


# ---------------------------------------------------------------- (i) grid


def test_grid_sweep_covers_every_combination(tmp_path):
    k1 = [0.5, 1.0, 2.0]
    tau1 = [0.02 * 10 ** (j / 3) for j in range(4)]  # log-spaced, 0.02 .. 0.2
    vary = {"k1": {"values": k1}, "tau1": {"low": 0.02, "high": 0.2, "count": 4, "scale": "log"}}
    out = run_sweep(config(vary, samples=None, method="grid"), tmp_path, quiet=True)
    rows = read_rows(out)
    assert len(rows) == len(k1) * len(tau1)
    got = sorted(zip(rows["k1"], rows["tau1"], strict=True))
    want = sorted(itertools.product(k1, tau1))
    assert len(set(got)) == len(got)
    for (gk, gt), (wk, wt) in zip(got, want, strict=True):
        assert gk == wk and math.isclose(gt, wt, rel_tol=1e-12)
    heat = out / "figures" / "heatmap_k1_tau1.png"
    assert heat.is_file() and is_png(heat)


def test_grid_heatmap_with_a_column_that_always_fails(tmp_path):
    """A grid column in which every sample fails has no tail metric at all (NaN): the
    heatmap must still cover every cell, and the failed ones are marked."""
    vary = {"kc1": {"values": [0.5, 0.8]}, "x1_0": {"values": [0.0, 0.2, 0.6]}}
    cfg = config(vary, samples=None, method="grid", params={"yd_amp": 0.2})
    out = run_sweep(cfg, tmp_path, quiet=True)
    rows = read_rows(out)
    doomed = rows[rows["x1_0"] == 0.6]
    assert (doomed["status"] != "ok").all() and doomed["z1_tail_max"].isna().all()
    assert (rows[rows["x1_0"] == 0.0]["status"] == "ok").all()
    heat = out / "figures" / "heatmap_kc1_x1_0.png"
    assert heat.is_file() and is_png(heat)


# ---------------------------------------------------------------- (j) command line, sweep


def test_smoke_sweep_through_the_command_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    out = tmp_path / "smoke"
    rel = str(SMOKE.relative_to(REPO))
    assert cli.main(["sweep", rel, "--out", str(out), "--quiet"]) == 0
    cfg = load_config(SMOKE)
    n = cfg.sweep.samples
    raw = pd.read_parquet(out / "samples")
    assert len(raw) == n and sorted(raw["sample_id"]) == list(range(n))
    assert {
        "sample_id",
        *param_names(CASE1),
        *mt.metric_names(CASE1, "iblf"),
        "status",
        "t_fail",
        "fail_var",
    } == set(raw.columns)
    for name in ("config.toml", "meta.json", "summary.md", "summary.parquet"):
        assert (out / name).is_file()
    assert list((out / "figures").glob("*.png"))
    assert load_config(out / "config.toml") == cfg
    capsys.readouterr()
    # `iblf summarize` rewrites the tables; its figures (drawn above) are skipped to save time
    drawn = []
    monkeypatch.setattr(figures, "sweep_figures",
                        lambda rows, bins, cfg, folder: drawn.append(folder) or [])  # fmt: skip
    (out / "summary.md").unlink()
    assert cli.main(["summarize", str(out)]) == 0
    printed = capsys.readouterr().out
    # a short headline: the status counts, the worst main metrics, where the summary is
    assert f"{n} samples:" in printed and "feasible fraction" in printed
    assert "worst margin_rel_min" in printed and str(out / "summary.md") in printed
    assert len(printed.splitlines()) <= 8 and "Partial" not in printed
    assert "worst cases" in (out / "summary.md").read_text()
    assert drawn == [out / "figures"]
    # a second run into the same folder is refused with exit code 2
    assert cli.main(["sweep", rel, "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "word"),
    [
        ("[params]\nkk1 = 0.4\n", "kk1"),
        ("[simulation]\nt_fnal = 1.0\n", "t_fnal"),
        ("[sweep]\nsamples = 4\n[sweep.vary]\nk1 = { low = 0.1, hgh = 1.0 }\n", "hgh"),
        ("[sweep]\nsamples = 4\n[sweep.vary]\nk1 = { low = 2.0, high = 1.0 }\n", "sweep.vary.k1"),
        ("[sweep]\nmethod = 'grid'\n[sweep.vary]\nk1 = { low = 0.1, high = 1.0 }\n", "count"),
    ],
)
def test_cli_config_error_exits_2_and_writes_nothing(tmp_path, capsys, text, word):
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\nplant = "case1"\n' + text)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert word in err and "error" in err
    assert not out.exists()


def test_cli_other_errors_exit_2(tmp_path, capsys):
    assert cli.main(["sweep", str(tmp_path / "nope.toml"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["summarize", str(tmp_path)]) == 2
    assert "not a sweep folder" in capsys.readouterr().err
    assert cli.main(["sweep", str(SMOKE), "--out", str(tmp_path), "--resume", "--quiet"]) == 2
    assert "no sweep" in capsys.readouterr().err


@pytest.mark.slow
def test_console_script_typo_exits_2(tmp_path):
    script = Path(sys.executable).parent / "iblf"
    assert script.is_file(), script
    path = tmp_path / "typo.toml"
    path.write_text(SMOKE.read_text().replace("chunk_size", "chunk_sise"))
    out = tmp_path / "out"
    proc = subprocess.run(
        [str(script), "sweep", str(path), "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,  # only stops a hung test: a loaded machine imports JAX slowly
        cwd=REPO,
    )
    assert proc.returncode == 2, proc.stderr
    assert "chunk_sise" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


# ---------------------------------------------------------------- (k) command line, simulate


def test_simulate_through_the_command_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    # the recorded program of tests/test_result_folder.py's re-run line: compiled once
    short = ["--set", "simulation.t_final=0.5", "--set", "simulation.settle_time=0.25",
             "--set", "simulation.dt=2e-3"]  # fmt: skip
    out = tmp_path / "sim"
    assert cli.main(["simulate", "configs/case1_paper.toml", "--out", str(out), *short]) == 0
    assert "status ok" in capsys.readouterr().out

    traj = pd.read_parquet(out / "trajectory.parquet")
    n = 2
    columns = ["t", *(f"x{i}" for i in range(1, n + 1)), "u", "yd"]
    columns += [f"z{i}" for i in range(1, n + 2)]
    columns += [c for i in range(1, n + 1) for c in (f"alpha{i}", f"alpha{i}d")]
    columns += [c for i in range(1, n + 1) for c in (f"f{i}", f"fhat{i}")]
    columns += [f"theta{i}_norm" for i in range(1, n + 1)]
    assert set(traj.columns) == set(columns)
    np.testing.assert_allclose(traj["t"], np.linspace(0.0, 0.5, 51), rtol=0, atol=1e-12)
    p = load_config(REPO / "configs" / "case1_paper.toml").params
    t, x1, x2 = traj["t"], traj["x1"], traj["x2"]
    assert (x1[0], x2[0], traj["u"][0]) == (p["x1_0"], p["x2_0"], p["u_0"])
    # docs/design.md §1-2, recomputed here: yd, the errors z_i and the true f_i of Case 1
    np.testing.assert_allclose(traj["yd"], 0.5 * np.sin(0.2 * t), rtol=0, atol=1e-14)
    np.testing.assert_allclose(traj["z1"], x1 - traj["yd"], rtol=0, atol=1e-14)
    np.testing.assert_allclose(traj["z2"], x2 - traj["alpha1d"], rtol=0, atol=1e-14)
    np.testing.assert_allclose(traj["z3"], p["b_hat"] * traj["u"] - traj["alpha2d"], atol=1e-13)
    np.testing.assert_allclose(traj["f1"], x1**2, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(traj["f2"], x1 * x2 + 2.0 * x1, rtol=1e-13, atol=1e-15)
    assert traj["theta1_norm"][0] == 0.0 and traj["theta2_norm"][0] == 0.0
    assert (traj["theta1_norm"] <= 0.3 * (1 + 1e-12)).all()
    assert (traj["theta2_norm"] <= 3.0 * (1 + 1e-12)).all()
    assert traj["alpha1"][0] == pytest.approx(traj["alpha1d"][0], abs=1e-14)  # filters start on

    meta = json.loads((out / "metrics.json").read_text())
    m = meta["metrics"]
    assert set(mt.metric_names(CASE1, "iblf")) | {"status", "t_fail", "fail_var"} <= set(m)
    assert m["status"] == "ok" and m["fail_var"] == "" and m["t_fail"] is None
    # the recorded samples are a subset of the step ends the metrics reduce over
    assert m["z1_max"] >= traj["z1"].abs().max() - 1e-15
    assert m["z1_max"] == pytest.approx(traj["z1"].abs().max(), rel=0.05)
    assert m["margin_x1"] <= 0.8 - x1.abs().max() + 1e-15
    assert m["u_abs_max"] >= traj["u"].abs().max() - 1e-15
    assert meta["params"] == p
    assert meta["t_final"] == 0.5 and meta["settle_time"] == 0.25 and meta["dt"] == 2e-3
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) >= 2 and all(is_png(f) for f in pngs)

    out2 = tmp_path / "sim_k1"
    argv = ["simulate", "configs/case1_paper.toml", "--out", str(out2), *short, "--set", "k1=0.4"]
    assert cli.main(argv) == 0
    meta2 = json.loads((out2 / "metrics.json").read_text())
    assert meta2["params"]["k1"] == 0.4 and meta["params"]["k1"] == 0.5
    assert {k: v for k, v in meta2["params"].items() if k != "k1"} == {
        k: v for k, v in p.items() if k != "k1"
    }
    assert meta2["metrics"]["z1_iae"] != m["z1_iae"]  # the gain reached the run
