"""The step-size audit of every sweep (`iblf_jax.sweep.audit`).

Ground truths: RK4's stability interval (a filter `tau2 = 0.005` has `lambda dt = -4` at
`dt = 0.02`, outside RK4's real interval `(-2.785, 0)`, and `-2` at `dt / 2`, inside), the
smoke sweep at its own `dt` (RK4 error far below 1e-3), and planted differences in
synthetic rows.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from iblf_jax import cli
from iblf_jax import metrics as mt
from iblf_jax.config import load_config, parse_config
from iblf_jax.plants import CASE1
from iblf_jax.sweep.audit import audit_ids, compare, verdict
from iblf_jax.sweep.runner import run_sweep
from iblf_jax.sweep.summary import summarize

STIFF = {
    "name": "stiff",
    "plant": "case1",
    "simulation": {"t_final": 2.0, "dt": 0.02, "settle_time": 1.0, "audit": 8},
    "sweep": {"method": "grid", "chunk_size": 6,
              "vary": {"tau2": {"values": [0.005, 0.1]},
                       "x1_0": {"low": -0.3, "high": 0.3, "count": 3}}},
}  # fmt: skip


def _toml(raw: dict) -> str:
    from iblf_jax.config import to_toml

    return to_toml(parse_config(raw))


@pytest.mark.slow
def test_audit_passes_on_the_smoke_sweep_at_its_dt(tmp_path):
    cfg = load_config("configs/smoke.toml")
    out = run_sweep(cfg, tmp_path / "smoke", quiet=True, report=False)
    summarize(out, figures=False)
    audit = json.loads((out / "meta.json").read_text())["audit"]
    assert audit["samples"] == cfg.simulation.audit == 32
    assert audit["dt_ref"] == cfg.simulation.dt / 2 and audit["dtype_ref"] == "float64"
    assert not audit["flagged"] and audit["status_changed"] == 0.0
    checked = [m for m in audit["metrics"] if m["checked"]]
    assert {m["metric"] for m in checked} >= {"margin_rel_min", "margin_x1", "z1_tail_max"}
    assert max(m["max_rel"] for m in checked) < cfg.simulation.audit_tol
    summary = (out / "summary.md").read_text()
    head = summary.split("## Worst value")[0]
    assert "## Step-size audit" in head and "passed" in head
    run_sweep(cfg, out, quiet=True, report=False, resume=True)  # complete: no second audit
    assert json.loads((out / "meta.json").read_text())["audit"] == audit


@pytest.mark.slow
def test_audit_flags_a_dt_too_large_for_a_stiff_sample(tmp_path, capsys):
    path = tmp_path / "stiff.toml"
    path.write_text(_toml(STIFF))
    code = cli.main(["sweep", str(path), "--out", str(tmp_path / "s"), "--quiet"])
    assert code == 0
    err = capsys.readouterr().err.strip().splitlines()
    warning = [line for line in err if "audit" in line]
    assert len(warning) == 1 and "FLAGGED" in warning[0]
    audit = json.loads((tmp_path / "s" / "meta.json").read_text())["audit"]
    rows = pd.read_parquet(tmp_path / "s" / "samples")
    stiff = set(rows.loc[rows["tau2"] == 0.005, "sample_id"])
    assert audit["flagged"]
    assert set(audit["changed_ids"]) == stiff  # exactly the samples RK4 cannot hold at dt
    assert stiff <= set(audit["flagged_ids"])
    assert (rows.loc[rows["tau2"] == 0.005, "status"] != "ok").all()
    assert audit["status_changed"] == pytest.approx(len(stiff) / len(rows))
    assert "FLAGGED" in (tmp_path / "s" / "summary.md").read_text().split("## Worst value")[0]


@pytest.mark.slow
def test_audit_off(tmp_path):
    raw = {**STIFF, "simulation": {**STIFF["simulation"], "audit": 0}}
    out = run_sweep(parse_config(raw), tmp_path / "off", quiet=True, report=False)
    summarize(out, figures=False)
    assert "audit" not in json.loads((out / "meta.json").read_text())
    assert "Step-size audit" not in (out / "summary.md").read_text()


def _rows(n: int = 20) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    cols = {"sample_id": np.arange(n), "kc1": 0.8, "kc2": 2.5, "uc": 10.0}
    cols.update({m: rng.uniform(0.1, 1.0, n) for m in mt.metric_names(CASE1, "iblf")})
    cols.update(status="ok", fail_var="", t_fail=np.nan)
    return pd.DataFrame(cols)


def test_compare_finds_planted_differences():
    cfg = parse_config(STIFF)
    rows = _rows()
    ref = rows.copy()
    ref.loc[3, ["status", "fail_var", "t_fail"]] = ["state_violation", "x1", 0.4]  # changed
    ref.loc[3, ["margin_x1", "margin_rel_min"]] = 0.0  # its metrics end at the failure
    ref.loc[7, "margin_x1"] += 0.8 * 2e-3  # 2e-3 of its bound kc1 = 0.8: beyond 1e-3
    ref.loc[9, "margin_u"] += 10.0 * 5e-4  # 5e-4 of uc = 10: within
    ref.loc[11, "z1_tail_max"] *= 1.01  # 1 %: beyond
    ref.loc[13, "udot_abs_max"] *= 2.0  # reported, does not flag
    got = compare(rows, ref, cfg, 1e-3)
    assert got["flagged_ids"] == (3, 7, 11)
    assert got["changed_ids"] == (3,) and got["status_changed"] == pytest.approx(1 / 20)
    by = {m.metric: m for m in got["metrics"]}
    assert by["margin_x1"].max_rel == pytest.approx(2e-3) and by["margin_x1"].sample_id == 7
    assert by["margin_x1"].max_abs == pytest.approx(1.6e-3)
    assert by["margin_u"].max_rel == pytest.approx(5e-4)
    assert by["z1_tail_max"].max_rel == pytest.approx(0.01 / 1.01)
    assert by["udot_abs_max"].max_rel == pytest.approx(0.5) and not by["udot_abs_max"].checked
    assert by["margin_x2"].max_abs == 0.0


def test_audit_picks_the_worst_samples_and_a_seeded_rest():
    rows = _rows(200)
    rows.loc[17, "status"] = "input_violation"
    rows.loc[17, ["margin_rel_min", "z1_tail_max"]] = [0.0, 5.0]  # worst, but failed
    rows.loc[42, "margin_rel_min"] = 0.01  # smallest among ok
    rows.loc[77, "z1_tail_max"] = 3.0  # largest among ok
    rows.loc[99, "u_abs_max"] = 9.9
    rows["tau1"], rows["tau2"] = 0.05, np.linspace(0.01, 0.2, 200)
    rows.loc[150, "tau1"] = 0.002  # the stiffest filter of all
    ids, worst = audit_ids(rows, 24, seed=0)  # at most 11 worst, 6 stiffest, the rest random
    assert len(ids) == 24 == len(set(ids))
    assert {17, 42, 77, 99} <= set(ids)
    assert {150, 0, 1, 2, 3, 4} <= set(ids)  # smallest min(tau1, tau2) among ok
    assert worst["margin_rel_min (all)"] == 17 and worst["margin_rel_min"] == 42
    assert worst["z1_tail_max"] == 77  # not the failed 17
    again, _ = audit_ids(rows, 24, seed=0)
    other, _ = audit_ids(rows, 24, seed=1)
    np.testing.assert_array_equal(ids, again)
    assert set(other) != set(ids) and {17, 42, 77, 99} <= set(other)
    assert len(audit_ids(rows.head(5), 10, seed=0)[0]) == 5


def test_verdict_lines():
    cfg = parse_config(STIFF)
    rows = _rows()
    numbers = compare(rows, rows.copy(), cfg, 1e-3)
    audit = {"samples": 20, "dt": 0.02, "dt_ref": 0.01, "dtype": "float64",
             "dtype_ref": "float64", "tol": 1e-3, "flagged": False, **numbers}  # fmt: skip
    audit["metrics"] = [m.__dict__ for m in numbers["metrics"]]
    assert verdict(audit).endswith("passed (tolerance 0.001)")


@pytest.mark.parametrize(
    "sim, key",
    [({"audit": -1}, "simulation.audit"), ({"audit": 2.5}, "simulation.audit"),
     ({"audit_tol": 0.0}, "simulation.audit_tol"), ({"audit_tol": "x"}, "simulation.audit_tol")],
)  # fmt: skip
def test_audit_settings_are_checked(sim, key):
    with pytest.raises(ValueError, match=key):
        parse_config({"name": "a", "plant": "case1", "simulation": sim})
    with pytest.raises(ValueError, match="static"):
        parse_config({"name": "a", "plant": "case1", "params": {"audit": 3}})


@pytest.mark.slow
def test_the_audit_pool_of_a_large_sweep_keeps_its_worst_and_stiffest_picks(tmp_path, monkeypatch):
    """Beyond `POOL_ROWS`, the audit picks from a part-by-part pool: the worst and the
    stiffest samples must be exactly those of all rows (ground truth: all rows at once)."""
    from iblf_jax.sweep import audit as audit_mod
    from iblf_jax.sweep.store import Store

    # the smoke sweep's simulation and chunk size: its compiled rollout is reused
    raw = {"name": "pool", "plant": "case1",
           "simulation": {"t_final": 2.0, "dt": 1e-3, "settle_time": 1.0, "dtype": "float64",
                          "audit": 0},
           "sweep": {"samples": 256, "method": "sobol", "chunk_size": 16,
                     "vary": {"tau2": {"low": 0.005, "high": 0.2, "scale": "log"},
                              "x1_0": {"low": -0.7, "high": 0.7},
                              "k1": {"low": 0.1, "high": 6.0}}}}  # fmt: skip
    out = run_sweep(parse_config(raw), tmp_path / "p", quiet=True, report=False)
    store = Store(out)
    rows = store.read_rows()
    assert set(rows["status"]) - {"ok"} and "ok" in set(rows["status"])
    monkeypatch.setattr(audit_mod, "POOL_ROWS", 10)
    pool = audit_mod.audit_pool(store, 8, seed=0)
    assert len(pool) < 0.8 * len(rows)
    assert audit_mod._worst_ids(pool) == audit_mod._worst_ids(rows)
    for k in (1, 3, 6):
        assert audit_mod.stiffest_ids(pool, k) == audit_mod.stiffest_ids(rows, k)
    ids, worst = audit_ids(pool, 8, seed=0)
    assert len(ids) == 8 and set(worst.values()) <= set(ids)


# Each margin against its own bound (the module docstring of sweep/audit.py): x_i against
# kc_i, u against uc, alpha_{i,d} against kc_{i+1}, alpha_{n,d} (units of u) against uc.
BOUND_OF = {"margin_x1": "kc1", "margin_x2": "kc2", "margin_u": "uc",
            "margin_alpha1d": "kc2", "margin_alpha2d": "uc", "margin_rel_min": None}  # fmt: skip


def test_compare_measures_every_margin_against_its_own_bound():
    cfg = parse_config(STIFF)
    rows = _rows()
    rows["kc1"], rows["kc2"], rows["uc"] = 0.8, 2.5, 10.0  # three different bounds
    ref = rows.copy()
    for k, (metric, bound) in enumerate(BOUND_OF.items()):
        scale = 1.0 if bound is None else rows.loc[k + 1, bound]
        ref.loc[k + 1, metric] += 3e-4 * scale  # 3e-4 of its bound, at sample k + 1
    ref.loc[10, "z1_max"] *= 1.0 + 2e-4  # any other metric: against its own value
    got = {m.metric: m for m in compare(rows, ref, cfg, 1e-3)["metrics"]}
    for k, metric in enumerate(BOUND_OF):
        assert got[metric].max_rel == pytest.approx(3e-4, rel=1e-9), metric
        assert got[metric].sample_id == k + 1 and got[metric].checked, metric
    assert got["z1_max"].max_rel == pytest.approx(2e-4 / (1.0 + 2e-4), rel=1e-9)
    assert not compare(rows, ref, cfg, 1e-3)["flagged_ids"]  # 3e-4 < 1e-3 everywhere
    assert compare(rows, ref, cfg, 2e-4)["flagged_ids"] == tuple(range(1, 7))


def test_compare_shifts_t_fail_over_the_samples_failed_in_both_runs():
    cfg = parse_config(STIFF)
    rows = _rows()
    ref = rows.copy()
    for frame, k, status, t in [
        (rows, 2, "state_violation", 0.30), (ref, 2, "state_violation", 0.36),  # 0.06 earlier
        (rows, 5, "input_violation", 0.50), (ref, 5, "input_violation", 0.47),  # 0.03 later
        (rows, 8, "state_violation", 0.20), (ref, 8, "input_violation", 0.90),  # changed
        (ref, 11, "state_violation", 0.95),  # ok at dt, failed at dt / 2: changed
    ]:  # fmt: skip
        frame.loc[k, ["status", "fail_var", "t_fail"]] = [status, "x1", t]
    got = compare(rows, ref, cfg, 1e-3)
    assert got["t_fail_max_shift"] == pytest.approx(0.06, rel=1e-12)
    assert got["changed_ids"] == (8, 11) and got["status_changed"] == pytest.approx(2 / 20)
    assert got["outcome_changed"] == pytest.approx(1 / 20)  # 11 only: 8 failed in both


def test_a_failure_kind_tie_is_reported_not_flagged():
    """Two bounds crossed within `TIE_STEPS` steps of each other: which goes first is
    below the step's resolution, so a change of kind with `t_fail` within that is a tie
    (listed, not flagged); beyond it, or between ok and failed, the sample is flagged."""
    cfg = parse_config(STIFF)
    dt = cfg.simulation.dt
    rows = _rows()
    ref = rows.copy()
    for frame, k, status, var, t in [
        (rows, 2, "input_violation", "u", 0.30), (ref, 2, "infeasible", "alpha2d", 0.30 - dt),
        (rows, 4, "input_violation", "u", 0.30), (ref, 4, "infeasible", "alpha2d", 0.30 + 2 * dt),
        (rows, 6, "input_violation", "u", 0.30), (ref, 6, "infeasible", "alpha2d", 0.30 + 3 * dt),
        (rows, 9, "state_violation", "x1", 0.30), (ref, 9, "state_violation", "x2", 0.30),
        (ref, 12, "input_violation", "u", 0.30 + dt),  # ok at dt: an outcome change
    ]:  # fmt: skip
        frame.loc[k, ["status", "fail_var", "t_fail"]] = [status, var, t]
    got = compare(rows, ref, cfg, 1e-3)
    assert got["tie_ids"] == (2, 4, 9)
    assert got["flagged_ids"] == (6, 12)
    assert got["changed_ids"] == (2, 4, 6, 9, 12)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("dt", [1e-3, 2e-3, 5e-3, 0.02])
def test_a_tie_exactly_two_steps_apart_is_a_tie_at_every_grid_time(dt, dtype):
    """The sweep's `t_fail` is `(step + 1) * dt` rounded in its dtype (integrate.py), the
    reference's `j * (dt / 2)` in float64: a change of failure kind shifted by at most
    `TIE_STEPS` = 2 steps (4 half steps) is a tie at every step of a 40 s horizon, one of
    2.5 or 3 steps is flagged (ground truth: the integer step counts)."""
    cfg = parse_config({**STIFF, "simulation": {**STIFF["simulation"], "t_final": 40.0,
                                                 "dt": dt, "dtype": dtype}})  # fmt: skip
    steps = np.unique(np.geomspace(1, round(40.0 / dt), 120).astype(np.int64))
    halves = np.array([-6, -5, -4, -3, -2, -1, 0, 1, 2, 3, 4, 5, 6])
    k, h = (a.ravel() for a in np.meshgrid(steps, halves, indexing="ij"))
    t = (k.astype(dtype) * np.asarray(dt, dtype)).astype(np.float64)  # as the rollout rounds
    t_ref = (2 * k + h).astype(np.float64) * (dt / 2)  # the reference: float64 at dt / 2
    rows = _rows(len(k))
    ref = rows.copy()
    rows[["status", "fail_var", "t_fail"]] = pd.DataFrame(
        {"status": "input_violation", "fail_var": "u", "t_fail": t}
    )
    ref[["status", "fail_var", "t_fail"]] = pd.DataFrame(
        {"status": "infeasible", "fail_var": "alpha2d", "t_fail": t_ref})  # fmt: skip
    got = compare(rows, ref, cfg, 1e-3)
    ids = rows["sample_id"].to_numpy()
    assert set(got["tie_ids"]) == set(ids[np.abs(h) <= 4].tolist())
    assert set(got["flagged_ids"]) == set(ids[np.abs(h) > 4].tolist())
