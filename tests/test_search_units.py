"""The search's small parts on their own, no rollout: a trial's proof field by field, the
trials' seeds, the table's counts, and the methods' rules for a worse or undefined value.

Ground truths: hand-computed small cases (a proof with one field changed, a trace whose
first hit and best-at-budget are read off by eye) and the methods' documented rules (a
rejected step goes halfway back to the start's best point; CMA-ES restarts after
`patience` generations without an improvement).
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest

from iblf_jax.config import parse_config
from iblf_jax.search import objective as ob
from iblf_jax.search import trials as tf
from iblf_jax.search.methods import CMAES, Gradient, Subset
from iblf_jax.search.run import plan, table
from iblf_jax.search.trials import Planned, Trial

PLANNED = Planned("sobol", 2, 9, 8)
VALUES = np.array([0.5, 0.25, -0.125, 0.0, 1.0])


def _written(tmp_path, values=VALUES, planned=PLANNED, fp="f" * 16):
    trial = Trial(planned.method, planned.trial, values, np.array([0.1, 0.9]), 1.5, {"r": 1})
    return tf.write_trial(tmp_path, planned, trial, fp)


def _edit_proof(path, **changes):
    """Rewrite the trial file with its proof's fields changed (the rows kept)."""
    table_ = pq.read_table(path)
    meta = dict(table_.schema.metadata)
    proof = json.loads(meta[tf.META_KEY])
    proof.update(changes)
    meta[tf.META_KEY] = json.dumps(proof).encode()
    pq.write_table(table_.replace_schema_metadata(meta), path)


def test_a_trial_reads_back_exactly(tmp_path):
    _written(tmp_path)
    got = tf.read_trial(tmp_path, PLANNED, "f" * 16)
    assert isinstance(got, Trial)
    assert np.array_equal(got.values, VALUES) and np.array_equal(got.best_unit, [0.1, 0.9])
    assert (got.wall_s, got.info) == (1.5, {"r": 1})


@pytest.mark.parametrize(
    "field, value",
    [("format", 2), ("fingerprint", "e" * 16), ("method", "random"), ("trial", 3),
     ("seed", 10), ("budget", 16), ("rows", 4), ("checksum", "0" * 64)],
)  # fmt: skip
def test_every_field_of_a_trials_proof_is_checked_on_its_own(tmp_path, field, value):
    path = _written(tmp_path)
    _edit_proof(path, **{field: value})
    got = tf.read_trial(tmp_path, PLANNED, "f" * 16)
    assert isinstance(got, str), f"a proof with {field} = {value!r} was accepted"


@pytest.mark.parametrize(
    "planned, fp",
    [(PLANNED, "e" * 16), (Planned("sobol", 2, 10, 8), "f" * 16),
     (Planned("sobol", 2, 9, 16), "f" * 16)],
)  # fmt: skip
def test_a_trial_written_for_another_config_or_seed_is_not_kept(tmp_path, planned, fp):
    _written(tmp_path)  # written for PLANNED under "f" * 16; the file name is the same
    assert isinstance(tf.read_trial(tmp_path, planned, fp), str)


def test_a_trial_longer_than_its_budget_is_not_kept(tmp_path):
    _written(tmp_path, values=np.arange(9.0))  # budget 8: rows and proof agree, 9 rows
    assert tf.read_trial(tmp_path, PLANNED, "f" * 16) == "9 rows, its proof says 9"


def test_needed_counts_simulations_up_to_the_first_hit():
    t = Trial("m", 0, np.array([3.0, 2.0, 0.5, 0.0, -1.0]), np.zeros(1), 0.0)
    assert t.needed(0.5) == 3  # the third simulation is the first at or below 0.5
    assert t.needed(3.0) == 1 and t.needed(-1.0) == 5 and t.needed(-2.0) is None


def test_table_counts_and_best_at_each_budget():
    obj = ob.Objective("robustness")
    a = np.concatenate([np.full(256, 0.5), [0.25], np.full(767, 0.4), [-0.1]])  # 1025 values
    b = np.concatenate([np.full(300, 0.3), [0.0], np.full(724, 0.2)])
    trials = [Trial("cmaes", 0, a, np.zeros(1), 2.0), Trial("cmaes", 1, b, np.zeros(1), 4.0)]
    row = table(trials, obj, target=0.0, budget=1025).iloc[0]
    assert row.reached == 1.0 and row.sims_mean == (1025 + 301) / 2
    assert row.best_at_256 == (0.5 + 0.3) / 2  # the median over trials of the first 256
    assert row.best_at_1024 == (0.25 + 0.0) / 2
    assert row.best == -0.1 and row.wall_s_mean == 3.0
    assert "best_at_4096" not in row


def test_every_trial_of_a_method_has_its_own_seed():
    raw = {"name": "s", "plant": "case1",
           "sweep": {"samples": 8, "vary": {"x1_0": {"low": 0.0, "high": 0.7}}},
           "search": {"methods": ["random", "sobol"], "trials": 3, "seed": 40}}  # fmt: skip
    got = [(p.method, p.trial, p.seed) for p in plan(parse_config(raw))]
    assert got == [("random", 0, 40), ("random", 1, 41), ("random", 2, 42),
                   ("sobol", 0, 40), ("sobol", 1, 41), ("sobol", 2, 42)]  # fmt: skip


# ---------------------------------------------------------------- the methods' rules


def _descending():
    """A 2-D gradient method past its Sobol batch: its two starts, values 0.25 and 0.5."""
    g = Gradient(2, starts=2, sobol=4)
    state = g.init(0)
    points, needs_grad, state = g.ask(state)
    assert not needs_grad and points.shape == (4, 2)
    return g, g.tell(state, points, np.array([0.25, 0.5, 0.75, 1.0])), points[:2]


@pytest.mark.parametrize("bad", [0.9, math.nan, math.inf, -math.inf])
def test_a_worse_or_undefined_value_sends_a_start_halfway_back(bad):
    """A step to a worse value, or to an undefined one (a NaN or infinite objective,
    counted as the worst), is rejected: the next point is halfway between the rejected
    one and the start's best, the best is kept and the step scale halved."""
    g, state, starts = _descending()
    np.testing.assert_array_equal(state.x, starts)  # the best two of the batch
    x, needs_grad, state = g.ask(state)
    assert needs_grad
    tried = np.clip(x + np.array([[0.125, -0.0625], [0.0625, 0.125]]), 0, 1)
    values = np.array([bad, 0.125])  # start 0 worse (or undefined), start 1 better
    after = g.tell(state, tried, values, np.ones((2, 2)))
    np.testing.assert_array_equal(after.x[0], 0.5 * (tried[0] + starts[0]))
    np.testing.assert_array_equal(after.best, [0.25, 0.125])
    np.testing.assert_array_equal(after.x_best, [starts[0], tried[1]])
    np.testing.assert_array_equal(after.scale, [0.5, 1.0])


def test_an_undefined_value_never_enters_a_subset_chain():
    """A chain step keeps a candidate only at or below the level's threshold; a NaN or
    infinite value is the worst, so the chain keeps its state."""
    s = Subset(2, chains=2, p0=0.25)  # levels of 8 samples, 2 chains
    state = s.init(1)
    for vals in ([0.8, 0.7], [0.6, 0.5], [0.4, 0.3], [0.2, 0.1]):  # threshold (0.2 + 0.3) / 2
        _, _, state = s.ask(state)
        state = s.tell(state, None, np.array(vals))
    assert state.threshold == 0.25 and len(state.chains_u) == 2
    before = state.chains_u.copy()
    _, _, state = s.ask(state)
    after = s.tell(state, None, np.array([math.nan, -math.inf]))
    np.testing.assert_array_equal(after.chains_u, before)
    np.testing.assert_array_equal(after.chains_y, [0.1, 0.2])


@pytest.mark.slow
def test_cmaes_restarts_after_patience_generations_without_improvement():
    es = CMAES(2, batch=6, patience=4, std_min=0.0)
    state = es.init(0)
    gens = [5.0, 4.0, 3.0] + [3.0] * 4  # improves up to the 3rd, then 4 without
    for i, v in enumerate(gens):
        points, _, state = es.ask(state)
        state = es.tell(state, points, np.full(len(points), v) + np.arange(len(points)))
        assert state.restarts == (1 if i == len(gens) - 1 else 0), i


@pytest.mark.slow
def test_cmaes_counts_patience_from_the_first_generation_of_a_start():
    """The first generation of a start sets its best; the restart comes `patience`
    generations without improvement after it (not one sooner), after a restart too."""
    es = CMAES(2, batch=6, patience=4, std_min=0.0)
    state = es.init(0)
    restarts = []
    for _ in range(10):  # never improving after the first generation of each start
        points, _, state = es.ask(state)
        state = es.tell(state, points, np.full(len(points), 5.0))
        restarts.append(state.restarts)
    assert restarts == [0, 0, 0, 0, 1, 1, 1, 1, 1, 2]


class _Rerun:
    """What `worst_case` needs of an evaluator: a 1-D box, parameters and a re-run."""

    box = SimpleNamespace(names=("x1_0",))

    def params_of(self, unit):
        return [{"x1_0": float(np.atleast_2d(unit)[0, 0]), "k1": 1.0}]

    def values(self, unit):
        return np.array([-0.5]), {"status": np.array(["state_violation"])}


def test_the_worst_case_is_the_lowest_value_over_every_trial(tmp_path):
    from iblf_jax.search.run import worst_case

    trials = [Trial("random", 0, np.array([0.3, -0.2]), np.array([0.1]), 1.0),
              Trial("sobol", 0, np.array([0.4, -0.5, 0.0]), np.array([0.7]), 1.0),
              Trial("sobol", 1, np.array([0.1]), np.array([0.9]), 1.0)]  # fmt: skip
    w = worst_case(trials, _Rerun(), ob.Objective("robustness"), tmp_path / "search")
    assert (w["method"], w["trial"], w["objective"]) == ("sobol", 0, -0.5)
    assert w["params"] == {"x1_0": 0.7, "k1": 1.0} and "--set x1_0=0.7" in w["command"]


@pytest.mark.slow
def test_the_soft_margin_reaches_the_final_state():
    """The search's soft minimum over time (`search.rollout.rollout`, `smooth = beta`)
    covers every step end up to `t_final`, as the metrics do: on a short run whose
    smallest margin is at `t_final` (x1 heading for its bound), it lies within
    `[hard - log(terms) / beta, hard]` of the hard minimum taken over the recorded
    states at every step end."""
    import jax

    import iblf_jax as ib
    from iblf_jax import integrate
    from iblf_jax.search.rollout import checked_relative_margins, rollout

    beta = 1e4
    spec = ib.Spec.from_times(ib.CASE1, 0.02, 1e-3, 0.01)
    p = ib.as_params(dict(ib.default_params(ib.CASE1), x1_0=0.5, x2_0=1.5), spec)
    soft = float(jax.jit(lambda q: rollout(q, spec, smooth=beta)["soft_margin"])(p))
    _, rec = jax.jit(lambda q: integrate.simulate_recorded(q, spec, 1))(p)
    margins = np.asarray(
        jax.vmap(lambda t, y: checked_relative_margins(t, y, p, spec))(rec.t, rec.state)
    )
    per_time = margins.min(axis=1)
    assert np.all(rec.alive) and int(np.argmin(per_time)) == len(per_time) - 1  # at t_final
    hard = float(per_time.min())
    assert hard - math.log(margins.size) / beta <= soft <= hard + 1e-12
