"""`iblf search`: objectives, methods, the gradient, the boundary, outputs, config errors.

Short horizon (0.5 s, float64): the Case 1 `x1_0` boundary is crossed at t ~ 0.09 s, so
it is the same as for the 40 s run. One 1-D box (`x1_0`) throughout, so the rollout and
its gradient are compiled once for the whole file.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import iblf_jax  # noqa: F401  (x64)
from iblf_jax import CASE1, Spec, as_params, default_params
from iblf_jax.config import load_config, parse_config
from iblf_jax.integrate import compiled_simulate
from iblf_jax.metrics import decode
from iblf_jax.search import objective as ob
from iblf_jax.search.methods import METHODS, make_method, reflect
from iblf_jax.search.run import evaluator, run_trial, search

T = 0.5
LOW, HIGH = 0.0, 0.78


def raw(**search):
    table = {"objective": "robustness", "budget": 200, "trials": 1, "batch": 8, "starts": 4,
             "sobol_starts": 8, **search}  # fmt: skip
    return {
        "name": "search_test",
        "plant": "case1",
        "simulation": {"t_final": T, "settle_time": 0.25, "dtype": "float64"},
        "sweep": {"samples": 8, "method": "random", "vary": {"x1_0": {"low": LOW, "high": HIGH}}},
        "search": table,
    }


def unit(x1_0) -> np.ndarray:
    return ((np.asarray(x1_0, dtype=np.float64) - LOW) / (HIGH - LOW)).reshape(-1, 1)


@pytest.fixture(scope="module")
def reference():
    """Single runs with the plain reference step (not the search's rollout)."""
    spec = Spec.from_times(CASE1, T, 1e-3, 0.25)
    run, p0 = compiled_simulate(spec), default_params(CASE1)

    def at(x1_0: float) -> dict:
        return decode(run(as_params({**p0, "x1_0": x1_0}, spec)), CASE1)

    return at


@pytest.fixture(scope="module")
def boundary(reference) -> float:
    """The positive feasibility boundary in `x1_0`, by bisection of single runs."""
    lo, hi = 0.3, 0.78
    assert reference(lo)["status"] == "ok" and reference(hi)["status"] != "ok"
    for _ in range(24):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if reference(mid)["status"] == "ok" else (lo, mid)
    return lo


@pytest.fixture(scope="module")
def ev_robust():
    return evaluator(parse_config(raw()))


@pytest.fixture(scope="module")
def ev_feasible():
    return evaluator(parse_config(raw(require_ok=True)))


# ---------------------------------------------------------------- objectives


def _cols(**kw):
    base = {"kc1": 0.8, "kc2": 2.5, "uc": 10.0, "margin_x1": 0.4, "margin_x2": 1.0,
            "margin_u": 5.0, "margin_alpha1d": 1.5, "margin_alpha2d": 4.0, "status": 0,
            "t_fail": math.nan, "z1_tail_max": 0.01}  # fmt: skip
    return {k: np.asarray(v, dtype=float) for k, v in {**base, **kw}.items()}


def test_constraint_margin_is_the_smallest_relative_margin_over_each_bound():
    # relative: x1 0.5, x2 0.4, u 0.5, alpha1d 0.6 (bound kc2), alpha2d 0.4 (bound uc)
    assert ob.constraint_margin(_cols(), 2, "iblf") == pytest.approx(0.4)
    # / kc2
    assert ob.constraint_margin(_cols(margin_alpha1d=0.25), 2, "iblf") == pytest.approx(0.1)
    assert ob.constraint_margin(_cols(margin_alpha2d=0.5), 2, "iblf") == pytest.approx(0.05)  # / uc
    tracking = ob.Objective("tracking", t_final=T, z1_bound=0.015)
    assert ob.evaluate(tracking, _cols(z1_tail_max=0.012)) == pytest.approx(0.2)
    # a violation r = (0.015 - 0.02) / 0.015 = -1/3 is squeezed into (-1, 0): r / (1 - r)
    assert ob.evaluate(tracking, _cols(z1_tail_max=0.02)) == pytest.approx(-0.25)


def test_failed_samples_are_ordered_by_t_fail():
    t = np.array([0.0, 0.1, 0.2, 0.4, 0.5])
    cols = _cols(status=np.full(5, 3), t_fail=t)
    r = ob.evaluate(ob.Objective("robustness", t_final=T), cols)
    np.testing.assert_allclose(r, -(1 - t / T))
    feasible = ob.evaluate(ob.Objective("robustness", t_final=T, require_ok=True), cols)
    assert np.all(feasible > ob.FAIL_VALUE - 1e-12) and np.all(np.diff(feasible) < 0)
    mx = ob.Objective("metric", t_final=T, metric="z1_tail_max", direction="max")
    assert ob.evaluate(mx, _cols(z1_tail_max=0.3)) == pytest.approx(-0.3)
    assert ob.evaluate(mx, _cols(z1_tail_max=math.nan)) >= ob.FAIL_VALUE  # never NaN


@pytest.mark.slow
def test_robustness_goes_continuously_to_zero_at_the_boundary_from_the_ok_side(
    ev_robust, boundary, reference
):
    delta = np.array([3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 1e-5, 1e-6])
    r, rows = ev_robust.values(unit(boundary - delta))
    assert list(rows["status"]) == ["ok"] * len(delta)
    assert np.all(r > 0) and np.all(np.diff(r) < 0)  # falls towards the boundary
    assert r[-1] < 1e-3 * r[0] and r[-1] < 100 * delta[-1]  # reaches 0 there, like delta
    # the same number from a single reference run, through the plain formula
    row = reference(float(boundary - 1e-3))
    bounds = {"x1": 0.8, "x2": 2.5, "u": 10.0, "alpha1d": 2.5, "alpha2d": 10.0}
    by_hand = min(row[f"margin_{k}"] / b for k, b in bounds.items())
    assert r[3] == pytest.approx(by_hand, rel=1e-9)


@pytest.mark.slow
def test_robustness_is_monotone_in_t_fail_on_the_failing_side(ev_robust, boundary):
    x = boundary + np.array([1e-4, 1e-2, 4e-2, 8e-2, 0.12, 0.16, 0.18])
    r, rows = ev_robust.values(unit(x))
    assert np.all(rows["status"] != "ok") and np.all(r <= 0)
    order = np.argsort(rows["t_fail"], kind="stable")
    assert np.all(np.diff(r[order]) >= 0)  # later failure, larger robustness
    assert len(set(rows["t_fail"])) >= 3  # the path does cross several failure times


@pytest.mark.slow
def test_gradient_matches_central_differences(ev_feasible):
    u = unit([0.25, 0.3, 0.45, 0.5])  # ok: the same objective with or without require_ok
    value, grad = ev_feasible.value_and_grad(u)
    h = 1e-6
    up, _ = ev_feasible.values(np.vstack([u + h, u - h]))
    fd = (up[:4] - up[4:]) / (2 * h)
    np.testing.assert_allclose(ev_feasible.values(u)[0], value, rtol=1e-10)
    assert np.all(np.abs(grad[:, 0]) > 1e-3)  # not a flat region
    np.testing.assert_allclose(grad[:, 0], fd, rtol=1e-5)


@pytest.mark.slow
def test_soft_margin_is_a_soft_minimum_of_the_relative_margins(reference):
    import jax

    from iblf_jax.search.rollout import rollout

    spec = Spec.from_times(CASE1, T, 1e-3, 0.25)
    p = as_params({**default_params(CASE1), "x1_0": 0.45}, spec)
    beta = 200.0
    soft = float(jax.jit(lambda q: rollout(q, spec, smooth=beta)["soft_margin"])(p))
    row = reference(0.45)  # hard minimum over the same step ends, from the reference run
    bounds = {"x1": 0.8, "x2": 2.5, "u": 10.0, "alpha1d": 2.5, "alpha2d": 10.0}
    hard = min(row[f"margin_{k}"] / b for k, b in bounds.items())
    terms = (spec.n_steps + 1) * len(bounds)  # every step end and bounded quantity
    assert hard - math.log(terms) / beta <= soft <= hard + 1e-12


# ---------------------------------------------------------------- methods


class Planted:
    """A cheap objective with a known minimum `c` (value 0) in the unit cube."""

    def __init__(self, c):
        self.c = np.asarray(c, dtype=np.float64)

    def _f(self, u):
        return np.sum((np.asarray(u) - self.c) ** 2, axis=-1)

    def values(self, u):
        return self._f(u), None

    def value_and_grad(self, u):
        return self._f(u), 2 * (np.asarray(u) - self.c)


@pytest.mark.slow
@pytest.mark.parametrize("name", METHODS)
@pytest.mark.parametrize("c", [(0.3, 0.7, 0.55), (1.0, 0.2, 0.0)])  # inside, on faces
def test_each_method_finds_a_planted_minimum(name, c):
    method = make_method(name, 3, 16, **({"starts": 4, "sobol": 16} if name == "gradient" else {}))
    trial = run_trial(method, 3, Planted(c), 500, -1.0, False)
    assert len(trial.values) == 500  # the last batch is cut to the budget
    assert trial.best < {"random": 0.03, "sobol": 0.03, "cmaes": 1e-6, "gradient": 1e-6}[name]
    if name in ("cmaes", "gradient"):
        np.testing.assert_allclose(trial.best_unit, c, atol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("name", METHODS)
def test_same_seed_same_result(name):
    method = make_method(name, 3, 16, **({"starts": 4, "sobol": 16} if name == "gradient" else {}))
    runs = [run_trial(method, s, Planted((0.2, 0.4, 0.9)), 64, -1.0, False) for s in (5, 5, 6)]
    np.testing.assert_array_equal(runs[0].values, runs[1].values)
    assert not np.array_equal(runs[0].values, runs[2].values)


def test_box_maps_log_ranges_in_log_space():
    from iblf_jax.designs.vary import Range
    from iblf_jax.search.box import Box

    box = Box.from_vary({"k1": Range(0.1, 10.0, "log"), "d_amp": Range(-0.5, 0.5)})
    v = box.to_values(np.array([[0.0, 0.0], [0.5, 0.25], [1.0, 1.0]]))
    np.testing.assert_allclose(v, [[0.1, -0.5], [1.0, -0.25], [10.0, 0.5]], rtol=1e-12)
    np.testing.assert_allclose(box.to_unit(v), [[0.0, 0.0], [0.5, 0.25], [1.0, 1.0]], atol=1e-12)


def test_reflect_maps_onto_the_cube():
    z = np.array([-0.25, 0.0, 0.4, 1.0, 1.25, 2.5, -1.75])
    np.testing.assert_allclose(reflect(z), [0.25, 0.0, 0.4, 1.0, 0.75, 0.5, 0.25])


# ---------------------------------------------------------------- on Case 1


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gradient", "cmaes"])
def test_search_locates_the_feasibility_boundary(ev_feasible, boundary, name):
    cfg = parse_config(raw(require_ok=True))
    from iblf_jax.search.run import method_of

    trial = run_trial(method_of(cfg, name, 1), 0, ev_feasible, 200, -1.0, False)
    assert len(trial.values) == 200
    x1_0 = ev_feasible.params_of(trial.best_unit)[0]["x1_0"]
    assert abs(boundary - x1_0) < 0.005 and x1_0 < boundary + 1e-6  # from the ok side


@pytest.mark.slow
def test_same_seed_same_result_on_case1(ev_feasible):
    cfg = parse_config(raw(require_ok=True))
    from iblf_jax.search.run import method_of

    runs = [run_trial(method_of(cfg, "cmaes", 1), 7, ev_feasible, 24, -1.0, False) for _ in "ab"]
    np.testing.assert_array_equal(runs[0].values, runs[1].values)


@pytest.mark.slow
def test_search_writes_tables_and_a_command_that_reruns_the_worst_case(tmp_path, boundary):
    cfg = parse_config(raw(methods=["random", "sobol"], budget=16, trials=2))
    out = tmp_path / "search"
    result = search(cfg, out, quiet=True)
    for name in ("history.parquet", "table.md", "table.parquet", "worst.json", "best_so_far.png"):
        assert (out / name).is_file()
    import pandas as pd

    hist = pd.read_parquet(out / "history.parquet")
    assert len(hist) == 2 * 2 * 16
    tab = result.table.set_index("method")
    falsified = hist.groupby(["method", "trial"]).objective.min() <= 0
    for m in ("random", "sobol"):
        assert tab.loc[m, "reached"] == falsified[m].mean()
    # the printed command, re-run as a single reference run, gives the same objective
    w = result.worst
    sets = [s.split(" ")[0] for s in w["command"].split("--set ")[1:]]
    rerun = load_config(out / "config.toml", sets)
    spec = rerun.spec()
    cols = decode(compiled_simulate(spec)(as_params(rerun.params, spec)), CASE1)
    value = ob.evaluate(ob.Objective("robustness", t_final=T), {**cols, **rerun.params})
    assert float(value) == pytest.approx(w["objective"], rel=1e-9, abs=1e-12)
    with pytest.raises(ValueError, match="not empty"):
        search(cfg, out, quiet=True)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"budgett": 3}, "unknown key search.budgett; allowed"),
        ({"methods": ["random", "annealing"]}, "search.methods = 'annealing'"),
        ({"budget": 0}, "search.budget = 0"),
        ({"objective": "tracking"}, "search.z1_bound: missing"),
        ({"objective": "metric", "metric": "z9"}, "search.metric = 'z9'"),
        ({"direction": "max"}, "search.direction"),
        ({"require_ok": 1}, "search.require_ok = 1"),
        ({"smooth": -1.0}, "search.smooth = -1.0"),
    ],
)
def test_config_errors_name_the_key(change, match):
    with pytest.raises(ValueError, match=match.replace("(", r"\(").replace("[", r"\[")):
        parse_config(raw(**change))


def test_search_needs_ranges():
    bad = raw()
    bad["sweep"]["vary"] = {"x1_0": {"values": [0.1, 0.2]}}
    with pytest.raises(ValueError, match=r"sweep\.vary\.x1_0"):
        evaluator(parse_config(bad))
