"""Status priority within one state (docs/design.md 3.3): state, then input, then infeasible, then
non-finite; `fail_var` is the first flagged quantity of the winning group.

Ground truth: a plain-Python statement of the rule (`expected_status`), applied to every
combination of flags, and rollouts whose initial state breaks several conditions at
once, checked with an independent numpy evaluation of the initial filter states.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import iblf_jax as ib
from iblf_jax import metrics as mt

PRIORITY = ("state_violation", "input_violation", "infeasible", "nonfinite")


def flag_names(n: int, learned: tuple[int, ...]) -> tuple[list[str], list[str]]:
    """Names of the `crossed` flags (x_i, u, alpha_{i,d}) and of the `nonfinite` flags
    (the same, then one per network), as `fail_var` names the quantities."""
    bounded = [f"x{i}" for i in range(1, n + 1)] + ["u"] + [f"alpha{i}d" for i in range(1, n + 1)]
    return bounded, bounded + [f"theta{i}" for i in learned]


def expected_status(crossed, nonfinite, n: int, learned) -> tuple[str, str]:
    """The priority as a rule: the first status whose condition holds, and its first quantity."""
    bounded, all_names = flag_names(n, learned)
    groups = {
        "state_violation": [bounded[i] for i in range(n) if crossed[i]],
        "input_violation": ["u"] if crossed[n] else [],
        "infeasible": [bounded[i] for i in range(n + 1, 2 * n + 1) if crossed[i]],
        "nonfinite": [all_names[i] for i, f in enumerate(nonfinite) if f],
    }
    for status in PRIORITY:
        if groups[status]:
            return status, groups[status][0]
    return "ok", ""


def _classify_batch(crossed: np.ndarray, nonfinite: np.ndarray, n: int):
    fn = jax.jit(jax.vmap(lambda c, f: mt.classify(c, f, n)))
    code, var = fn(jnp.asarray(crossed), jnp.asarray(nonfinite))
    return np.asarray(code), np.asarray(var)


class _Plant:
    """Just what `metrics.fail_var_names` reads of a plant."""

    def __init__(self, order, learned):
        self.order, self.learned = order, learned


@pytest.mark.parametrize(
    ("n", "learned", "count"),
    [(2, (1, 2), None), (1, (1,), None), (3, (2, 3), 3000)],
    ids=["n2-all", "n1-all", "n3-random"],
)
def test_classify_every_combination_of_flags(n, learned, count):
    """Every combination of flags (n = 1, 2: all 2^(3n+1+m); n = 3: 3000 random ones with
    about half the flags set) against the rule, status and `fail_var` by name."""
    width_c, width_f = 2 * n + 1, 2 * n + 1 + len(learned)
    if count is None:
        bits = np.array(list(itertools.product((False, True), repeat=width_c + width_f)))
    else:
        bits = np.random.default_rng(12).random((count, width_c + width_f)) < 0.3
    crossed, nonfinite = bits[:, :width_c], bits[:, width_c:]
    code, var = _classify_batch(crossed, nonfinite, n)
    names = [*mt.fail_var_names(_Plant(n, learned), "iblf"), ""]  # index -1 -> ""
    assert names[:-1] == flag_names(n, learned)[1]
    seen = set()
    for c, f, got_code, got_var in zip(crossed, nonfinite, code, var, strict=True):
        want = expected_status(c, f, n, learned)
        assert (mt.STATUSES[got_code], names[got_var]) == want, (c, f)
        seen.add(want[0])
    assert seen == {"ok", *PRIORITY}
    # several groups at once are really exercised: every pair of groups is set together
    groups = [crossed[:, :n].any(1), crossed[:, n], crossed[:, n + 1 :].any(1), nonfinite.any(1)]
    for g, h in itertools.combinations(groups, 2):
        assert np.any(g & h)


@pytest.mark.parametrize(
    ("hi", "lo"),
    list(itertools.combinations(range(4), 2)),
    ids=lambda i: PRIORITY[i],
)
def test_classify_each_pair_of_groups(hi, lo):
    """One flag from each of two groups: the higher-priority group wins, whichever flag of
    it is set (the last quantity of a group, so a wrong offset shows)."""
    n, learned = 2, (1, 2)
    crossed, nonfinite = np.zeros(5, bool), np.zeros(7, bool)
    last = {0: ("c", n - 1), 1: ("c", n), 2: ("c", 2 * n), 3: ("f", 6)}
    for g in (hi, lo):
        kind, i = last[g]
        (crossed if kind == "c" else nonfinite)[i] = True
    code, var = _classify_batch(crossed[None], nonfinite[None], n)
    names = mt.fail_var_names(_Plant(n, learned), "iblf")
    want = expected_status(crossed, nonfinite, n, learned)
    assert want[0] == PRIORITY[hi]
    assert (mt.STATUSES[code[0]], names[var[0]]) == want


# ---------------------------------------------------------------------------------------
# Rollouts whose initial state breaks several conditions at once.

_GL_X, _GL_W = np.polynomial.legendre.leggauss(64)


def _rho(z, a, k):
    s = 0.5 * (_GL_X + 1.0)
    w = s * z + a
    return float(np.dot(0.5 * _GL_W, k * k / (k * k - w * w)))


def alpha1_at_start(P) -> float:
    """`alpha_1(0)` of Case 1 (theta = 0, `yd(0) = 0`), docs/design.md 1.4, in numpy."""
    x1, kc1 = P["x1_0"], P["kc1"]
    beta1 = kc1**2 / (kc1**2 - x1**2)
    yd_dot = P["yd_amp"] * P["yd_freq"]
    z1 = x1
    return -P["k1"] * z1 - 0.5 * beta1 * z1 + yd_dot * _rho(z1, 0.0, kc1) / beta1


# The spec of `test_rollout.test_online_metrics_equal_recorded`: compiled once per session.
RUN_KW = dict(t_final=3.0, dt=1e-3, settle_time=1.5)


@pytest.mark.parametrize(
    ("overrides", "status", "var"),
    [
        # |u| >= uc and |alpha_{1,d}(0)| >= kc2 (checked below): input wins
        (dict(x1_0=0.75, u_0=10.5), "input_violation", "u"),
        (dict(x1_0=-0.75, u_0=-10.0), "input_violation", "u"),
        # |x2| >= kc2 as well: the state wins over both
        (dict(x1_0=0.75, x2_0=2.6, u_0=10.5), "state_violation", "x2"),
        # the filter bound alone (alpha_{2,d} is then out of its bound too)
        (dict(x1_0=0.75), "infeasible", "alpha1d"),
        # x2 is NaN (so is alpha_{2,d}, which depends on it): infeasible beats nonfinite
        (dict(x1_0=0.75, x2_0=math.nan), "infeasible", "alpha1d"),
        # and input beats nonfinite
        (dict(x1_0=0.75, x2_0=math.nan, u_0=11.0), "input_violation", "u"),
    ],
)
@pytest.mark.slow
def test_initial_state_breaking_several_bounds(simulate_case, overrides, status, var):
    """The status of the initial state (`t_fail = 0`, every metric NaN) when it breaks two
    or three conditions at once. (Both rollout paths share the initial classification.)"""
    P = dict(ib.default_params(ib.CASE1), **overrides)
    # the conditions really hold at t = 0 (independently of the package)
    a1 = alpha1_at_start(P)
    assert abs(a1) >= P["kc2"], a1
    assert (abs(P["u_0"]) >= P["uc"]) == ("u_0" in overrides)
    m = simulate_case(ib.CASE1, **RUN_KW, **overrides).metrics
    names = mt.fail_var_names(ib.CASE1, "iblf")
    assert mt.STATUSES[int(m["status"])] == status
    assert names[int(m["fail_var"])] == var
    assert float(m["t_fail"]) == 0.0
    for name in mt.metric_names(ib.CASE1, "iblf"):
        assert math.isnan(float(m[name])), name
