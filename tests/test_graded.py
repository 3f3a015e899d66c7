"""The graded step (`simulation.coarse_dt`, docs/design.md §3.7): `dt` up to `coarse_from`,
then `coarse_dt`, against independent ground truth.

- the trajectory against scipy's DOP853 on the numpy loop of `tests/test_rollout.py`
  (the projection inactive), at every 0.1 s on both sides of the switch;
- the online metrics against the record of every step end, with the rms averages and
  the IAE weighted by the time each step end stands for (numpy, from the times alone);
- a failure in the coarse part: its `t_fail` on the coarse grid, within a step of the
  reference crossing;
- the located batched rollout against a loop of single runs; the config's checks.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from test_rollout import CASE1_REF, INFEASIBLE_X10, flat_state, solve_reference

import iblf_jax as ib
from iblf_jax import metrics as mt
from iblf_jax.batching import run_padded
from iblf_jax.config import parse_config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.integrate import compiled_simulate
from iblf_jax.sweep.audit import reference_spec


def run(t_final, dt, coarse_dt, coarse_from, settle_time=0.0, record_every=None, **values):
    spec = ib.Spec.from_times(ib.CASE1, t_final, dt, settle_time, coarse_dt=coarse_dt,
                              coarse_from=coarse_from)  # fmt: skip
    v = ib.default_params(ib.CASE1) | values
    p = ib.as_params(v, spec)
    if record_every is None:
        return spec, v, {k: np.asarray(x) for k, x in compiled_simulate(spec)(p).items()}, None
    m, rec = compiled_simulate(spec, record_every)(p)
    return spec, v, {k: np.asarray(x) for k, x in m.items()}, jax.tree.map(np.asarray, rec)


NO_PROJECTION = dict(c_theta1=1e3, c_theta2=1e3, d_amp=0.2, x2_0=-0.4)


@pytest.mark.slow
def test_graded_rollout_matches_scipy_dop853():
    """Case 1, 5 s: dt = 1e-3 to 1 s, then 4e-3. Both parts follow DOP853 to RK4's
    accuracy at their own step (the coarse part 4^4 = 256 times looser than the fine)."""
    spec, v, m, rec = run(5.0, 1e-3, 4e-3, 1.0, record_every=100, **NO_PROJECTION)
    assert m["status"] == mt.OK
    t = rec.t.astype(np.float64)
    np.testing.assert_allclose(t, np.arange(51) * 0.1, rtol=0, atol=1e-12)
    assert spec.steps_total == 1000 + 1000
    y_ref = solve_reference(CASE1_REF, v, t).y.T
    err = np.abs(flat_state(rec.state) - y_ref)
    z1_ref = y_ref[:, 0] - v["yd_amp"] * np.sin(v["yd_freq"] * t)
    z1_err = np.abs(rec.out.z[:, 0] - z1_ref)
    fine, coarse = t <= 1.0 + 1e-9, t > 1.0 + 1e-9
    print(f"max |err| fine {err[fine].max():.2e}, coarse {err[coarse].max():.2e}")
    assert z1_err.max() < 1e-7
    assert err[:, :2].max() < 1e-7
    assert err.max() < 1e-5
    assert err[fine].max() < 1e-6


def weighted_metrics(rec, v, settle_time, coarse_from, weight):
    """u_rms, z1_tail_rms and z1_iae from a record of every step end: each point stands
    for the step that starts there (the last for the coarse step before it)."""
    t = rec.t.astype(np.float64)
    w = np.where(t < coarse_from - 1e-9, 1.0, weight)
    u, z1 = rec.state.u.astype(np.float64), np.abs(rec.out.z[:, 0]).astype(np.float64)
    tail = t >= settle_time - 1e-9
    return {
        "u_rms": math.sqrt(np.sum(w * u**2) / np.sum(w)),
        "z1_tail_rms": math.sqrt(np.sum((w * z1**2)[tail]) / np.sum(w[tail])),
        "z1_iae": float(np.sum(0.5 * np.diff(t) * (z1[1:] + z1[:-1]))),
        "z1_tail_max": float(z1[tail].max()),
        "u_abs_max": float(np.abs(u).max()),
    }


@pytest.mark.slow
@pytest.mark.parametrize("settle_time", [1.5, 0.4])  # the tail after / across the switch
def test_graded_metrics_equal_the_record_weighted_by_time(settle_time):
    """dt = 1e-3 to 0.5 s, then 4e-3 to 3 s, u_0 = 0.5 so that the transient weighs in
    `u_rms`: the unweighted mean of the step ends would differ by far more than rounding."""
    _, v, m, rec = run(3.0, 1e-3, 4e-3, 0.5, settle_time=settle_time, record_every=1,
                          b_hat=1.25, d_amp=0.2, u_0=0.5)  # fmt: skip
    assert m["status"] == mt.OK
    assert rec.t.shape == (500 + 625 + 1,) and np.all(rec.alive)
    want = weighted_metrics(rec, v, settle_time, 0.5, 4.0)
    for name, value in want.items():
        assert float(m[name]) == pytest.approx(value, rel=1e-12), name
    plain = math.sqrt(np.mean(rec.state.u.astype(np.float64) ** 2))
    assert abs(plain - want["u_rms"]) > 1e-3 * want["u_rms"]  # the weights matter here
    if settle_time != 1.5:
        return
    # and against the uniform fine step, to the accuracy of the coarse one
    fine = ib.Spec.from_times(ib.CASE1, 3.0, 1e-3, settle_time)
    ref = compiled_simulate(fine)(ib.as_params(v, fine))
    for name in ("u_rms", "z1_tail_rms", "z1_iae", "margin_rel_min"):
        assert float(m[name]) == pytest.approx(float(ref[name]), rel=5e-3), name


@pytest.mark.slow
def test_a_failure_in_the_coarse_part_is_on_the_coarse_grid():
    """alpha_2d reaches its bound at about 0.038 s; with the coarse step from 0.01 s the
    failure is found at a coarse step end, within a step of DOP853's crossing."""
    dt2 = 2e-3
    _, v, m, rec = run(2.0, 1e-3, dt2, 0.01, settle_time=0.02, record_every=1,
                          x1_0=INFEASIBLE_X10, c_theta1=1e3, c_theta2=1e3)  # fmt: skip
    assert mt.STATUSES[int(m["status"])] == "infeasible"
    t_fail = float(m["t_fail"])
    assert t_fail > 0.01
    assert t_fail == pytest.approx(round(t_fail / dt2) * dt2, abs=1e-12)

    def hits_bound(t, y, P):
        return 10.0 - abs(y[4]) - 1e-12

    hits_bound.terminal = True
    sol = solve_reference(CASE1_REF, v, np.array([0.0, 0.5]), events=hits_bound)
    t_star = float(sol.t_events[0][0])
    assert t_fail - 2 * dt2 <= t_star <= t_fail + dt2
    np.testing.assert_array_equal(rec.alive, rec.t < t_fail - 0.5 * dt2)


@pytest.mark.slow
def test_located_graded_batch_equals_frozen_single_runs_without_switches():
    """The located projection's batched scan over both pieces (`run_padded`) against one
    frozen `simulate` per sample, on samples whose weights never reach their ball (the
    two projections then take the same steps): the batched scan's pieces start and end
    where the single runs' do."""
    located = ib.Spec.from_times(ib.CASE1, 1.0, 1e-3, 0.5, projection="located",
                                 coarse_dt=2.5e-3, coarse_from=0.25)  # fmt: skip
    frozen = ib.Spec.from_times(ib.CASE1, 1.0, 1e-3, 0.5, coarse_dt=2.5e-3, coarse_from=0.25)
    base = ib.default_params(ib.CASE1) | {"c_theta1": 1e3, "c_theta2": 1e3}
    rng = np.random.default_rng(0)
    n = 3
    values = {k: np.full(n, x) for k, x in base.items()}
    values["p1"] = rng.uniform(5.0, 40.0, n)
    values["x1_0"] = rng.uniform(-0.2, 0.2, n)
    batch = run_padded(located, values, 16)
    assert float(np.max(batch["theta1_ratio_max"])) < 0.9  # no switch anywhere
    for i in range(n):
        p = ib.as_params({k: x[i] for k, x in values.items()}, frozen)
        one = compiled_simulate(frozen)(p)
        for name in ("status", "margin_u", "z1_tail_max", "u_rms", "z1_iae", "u_abs_max"):
            a, b = float(batch[name][i]), float(one[name])
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=f"{i} {name}")
    assert (batch["status"] == mt.OK).sum() >= 2  # the tail metrics are compared too


def config(**sim):
    base = {"t_final": 2.0, "dt": 1e-3, "settle_time": 1.0}
    return {"name": "g", "plant": "case1", "simulation": base | sim}


@pytest.mark.parametrize(
    ("sim", "message"),
    [
        ({"coarse_dt": 2e-3}, "simulation.coarse_dt needs simulation.coarse_from"),
        ({"coarse_from": 0.5}, "simulation.coarse_from needs simulation.coarse_dt"),
        ({"coarse_dt": 1e-3, "coarse_from": 0.5}, "must be > dt"),
        ({"coarse_dt": 3e-3, "coarse_from": 0.5}, "coarse_from = 0.5 is not a whole number"),
        ({"coarse_dt": 2e-3, "coarse_from": 2.0}, "must be in (0, t_final"),
        ({"coarse_dt": 3e-3, "coarse_from": 0.3}, "t_final = 2.0 is not a whole number"),
        ({"coarse_dt": -2e-3, "coarse_from": 0.5}, "simulation.coarse_dt"),
    ],
)
def test_bad_graded_settings_name_the_key(sim, message):
    with pytest.raises(IblfError) as err:
        parse_config(config(**sim))
    assert message in str(err.value)
    assert len(str(err.value).splitlines()) == 1


def test_graded_settings_round_trip_and_old_texts_stay_the_same():
    cfg = parse_config(config(coarse_dt=2e-3, coarse_from=0.5))
    assert parse_config(__import__("tomllib").loads(to_toml(cfg))) == cfg
    assert "coarse_dt = 0.002" in to_toml(cfg)
    assert "coarse" not in to_toml(parse_config(config()))  # fingerprints unchanged
    spec = cfg.spec()
    assert [(s.dt, a, b) for s, a, b in spec.phases()] == [(1e-3, 0, 500), (2e-3, 250, 750)]
    ref = reference_spec(cfg)  # the audit halves both steps
    assert [(s.dt, a, b) for s, a, b in ref.phases()] == [(5e-4, 0, 1000), (1e-3, 500, 1500)]


def test_a_gradient_search_refuses_a_graded_step():
    raw = config(coarse_dt=2e-3, coarse_from=0.5)
    raw["sweep"] = {"samples": 4, "vary": {"k1": {"low": 0.5, "high": 2.0}}}
    raw["search"] = {"methods": ["gradient"], "budget": 200}
    with pytest.raises(IblfError, match="'gradient' differentiates a rollout of one step"):
        parse_config(raw)


@pytest.mark.slow
def test_a_graded_sweep_records_both_steps_and_its_audit_halves_both(tmp_path):
    """A small graded sweep: `meta.json`, the audit's record and `summary.md` name both
    steps; the audit's re-run is the graded step at half of each (checked against a
    re-run of its picks by hand); a uniform step's audit record has no `coarse` key."""
    from iblf_jax.sweep.audit import Audit
    from iblf_jax.sweep.chunks import run_chunk
    from iblf_jax.sweep.runner import read_rows, run_sweep
    from iblf_jax.sweep.store import Store

    raw = config(coarse_dt=2e-3, coarse_from=0.5, audit=4)
    vary = {"k1": {"low": 0.5, "high": 2.0}, "x1_0": {"low": -0.4, "high": 0.4}}
    raw["sweep"] = {"samples": 8, "method": "sobol", "chunk_size": 8, "vary": vary}
    cfg = parse_config(raw)
    out = run_sweep(cfg, tmp_path / "g", quiet=True)
    meta = Store(out).read_meta()
    assert (meta["coarse_dt"], meta["coarse_from"], meta["n_steps"]) == (2e-3, 0.5, 500 + 750)
    audit = meta["audit"]
    assert audit["coarse"] == [0.5, 2e-3, 1e-3] and audit["dt_ref"] == 5e-4
    summary = (out / "summary.md").read_text()
    assert "dt = 0.0005 to 0.5 s, then 0.001 in float64 against the sweep's dt = 0.001 to " \
           "0.5 s, then 0.002" in summary  # fmt: skip
    assert "dt = 0.001 to 0.5 s, then 0.002, t_final = 2 s" in summary
    rows = read_rows(out)
    picked = rows[rows["sample_id"].isin(audit["sample_ids"])].reset_index(drop=True)
    half = ib.Spec.from_times(ib.CASE1, 2.0, 5e-4, 1.0, coarse_dt=1e-3, coarse_from=0.5,
                              step="factored")  # fmt: skip
    again = run_chunk(half, picked, len(picked))
    by_metric = {m["metric"]: m for m in audit["metrics"]}
    both = (again["status"] == "ok") & (picked["status"] == "ok")
    assert both.any()
    diff = np.abs(again["margin_u"] - picked["margin_u"])[both].max()
    assert by_metric["margin_u"]["max_abs"] == pytest.approx(diff, rel=1e-9, abs=1e-15)
    fields = {k: v for k, v in audit.items() if k in Audit.__dataclass_fields__}
    uniform = Audit(**{**fields, "metrics": (), "coarse": None})
    assert "coarse" not in uniform.to_dict()  # a uniform step's record, as before


@pytest.mark.slow
def test_a_graded_simulate_records_each_piece_at_its_own_step():
    """`iblf simulate`'s trajectory: every 0.01 s (10 fine steps) to 0.5 s, then every
    0.01 s again (5 coarse steps), then t_final; the row at 0.5 s is the state a run
    that stops there ends in (its fine steps are the same arithmetic)."""
    from iblf_jax.run import run_single

    def traj(**sim):
        base = {"t_final": 1.0, "dt": 1e-3, "settle_time": 0.5, "record_dt": 0.01}
        return run_single(parse_config({"name": "g", "plant": "case1",
                                        "simulation": base | sim}))[1]  # fmt: skip

    graded = traj(coarse_dt=2e-3, coarse_from=0.5)
    np.testing.assert_allclose(graded["t"], np.arange(101) * 0.01, rtol=0, atol=1e-12)
    short = traj(t_final=0.5, settle_time=0.25)
    cols = ["x1", "x2", "u", "alpha2d"]
    np.testing.assert_array_equal(graded.iloc[50][cols].to_numpy(float),
                                  short.iloc[-1][cols].to_numpy(float))  # fmt: skip
