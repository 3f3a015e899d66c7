"""Failure-probability estimators against closed forms (no rollout), and `iblf probability`.

Ground truths: `P = Phi(-beta)` for a limit state linear in standard normal space,
`2 Phi(-beta)` for a two-region one, scipy's own binomial intervals, and the binomial
law for the intervals' coverage.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import special, stats

from iblf_jax import intervals as iv
from iblf_jax.probability import crossentropy as ce
from iblf_jax.probability import mixture as mx
from iblf_jax.probability import subset as ss
from iblf_jax.probability.montecarlo import montecarlo
from iblf_jax.schema.probability import Probability


def linear(beta: float, dim: int):
    """`g(x) = beta - sum_k Phi^-1(x_k) / sqrt(d)`: `P[g <= 0] = Phi(-beta)`."""
    return lambda x: beta - special.ndtri(x).sum(axis=1) / np.sqrt(dim)


def two_region(beta: float):
    """`g(x) = beta - |u1 + u2| / sqrt(2)`: two half-planes, `P = 2 Phi(-beta)`."""
    return lambda x: beta - np.abs(special.ndtri(x[:, 0]) + special.ndtri(x[:, 1])) / np.sqrt(2)


def two_corners(b1: float, b2: float):
    """Failure in one of two opposite quadrant corners, `u1 >= b1, u2 <= -b1` or
    `u1 <= -b2, u2 >= b2` (the shape of the Case 1 rare box's failures in `x1_0, x2_0`):
    `P = Phi(-b1)^2 + Phi(-b2)^2`."""

    def g(x):
        u = special.ndtri(x)
        return np.minimum(b1 - np.minimum(u[:, 0], -u[:, 1]), b2 - np.minimum(-u[:, 0], u[:, 1]))

    return g


# ---------------------------------------------------------------- intervals


@pytest.mark.parametrize("k,n", [(0, 50), (1, 50), (7, 400), (400, 400), (13, 4096)])
def test_intervals_match_scipy(k, n):
    for method, name in (("exact", "clopper-pearson"), ("wilson", "wilson")):
        ref = stats.binomtest(k, n).proportion_ci(0.95, method=method)
        got = iv.interval(k, n, 0.95, name)
        assert got.low == pytest.approx(ref.low, abs=1e-12)
        assert got.high == pytest.approx(ref.high, abs=1e-12)
    # k = 0: the exact upper bound in closed form, 1 - (alpha / 2)^(1 / n)
    assert iv.clopper_pearson(0, 4096).high == pytest.approx(1 - 0.025 ** (1 / 4096), rel=1e-12)
    assert "0 of 4096: below 0.0009 at 95 %" in iv.describe(iv.clopper_pearson(0, 4096), 0, 4096)


def _coverage(method: str, n: int, p: float) -> float:
    """The exact coverage at `p`: the binomial probability of the `k` whose interval holds p."""
    k = np.arange(n + 1)
    held = np.array([(lambda i: i.low <= p <= i.high)(iv.interval(int(j), n, 0.95, method))
                     for j in k])  # fmt: skip
    return float(stats.binom.pmf(k, n, p)[held].sum())


def test_interval_coverage():
    """Clopper-Pearson covers every p at >= 95 % (exact, so conservative); Wilson's
    coverage averaged over p is close to 95 % (it dips below at some p)."""
    n = 200
    ps = np.geomspace(1e-3, 0.5, 40)
    cp = np.array([_coverage("clopper-pearson", n, p) for p in ps])
    wi = np.array([_coverage("wilson", n, p) for p in ps])
    assert cp.min() >= 0.95 - 1e-9
    assert 0.93 <= wi.mean() <= 0.97


def test_montecarlo_covers_truth_at_nominal_rate():
    beta, dim = 2.0, 3
    truth = special.ndtr(-beta)
    hits = [montecarlo(linear(beta, dim), dim, 1000, seed=s).interval for s in range(300)]
    rate = np.mean([h.low <= truth <= h.high for h in hits])
    assert rate >= 0.93
    est = np.mean([h.estimate for h in hits])
    assert abs(est - truth) < 3 * np.sqrt(truth * (1 - truth) / (1000 * 300))


def test_montecarlo_same_points_whatever_the_batch():
    g = linear(1.0, 2)
    a = montecarlo(g, 2, 999, seed=3, batch=100)
    b = montecarlo(g, 2, 999, seed=3, batch=999)
    assert a.failed == b.failed and np.array_equal(a.failures, b.failures)


# ---------------------------------------------------------------- subset simulation


def test_correlation_factor_closed_forms():
    # chains that never move: rho(k) = 1 for every lag, gamma = 2 sum (1 - k/Ns) = Ns - 1
    ns, nc = 10, 50
    frozen = np.repeat((np.arange(nc) < 5)[None, :], ns, axis=0)
    assert ss.correlation_factor(frozen, 0.1) == pytest.approx(ns - 1)
    # independent states: gamma is 0 up to sampling noise
    iid = np.random.default_rng(0).uniform(size=(ns, 20000)) < 0.1
    assert abs(ss.correlation_factor(iid, float(iid.mean()))) < 0.1


def test_correlation_factor_by_hand_on_a_known_chain_layout():
    """Chains in columns, states down: chain 0 = (1, 1, 0), chain 1 = (0, 0, 0). By hand:
    p = 1/3, R(0) = p(1 - p) = 2/9, R(1) = (1 + 0) / 4 - 1/9 = 5/36, R(2) = 0 / 2 - 1/9,
    gamma = 2 [(2/3)(5/36) + (1/3)(-1/9)] / (2/9) = 1/2 (read along the other axis, as
    chains (1, 0), (1, 0), (0, 0), it would be -1/2). And a second layout, chains (1, 0,
    1, 0) and (1, 1, 1, 1): p = 3/4, R(0) = 3/16, R(1) = (0 + 3) / 6 - 9/16 = -1/16,
    R(2) = (1 + 2) / 4 - 9/16 = 3/16, R(3) = (0 + 1) / 2 - 9/16 = -1/16, gamma =
    2 [(3/4)(-1/16) + (1/2)(3/16) + (1/4)(-1/16)] / (3/16) = 1/3."""
    one = np.array([[1, 0], [1, 0], [0, 0]], dtype=bool)
    assert ss.correlation_factor(one, 1 / 3) == pytest.approx(0.5, rel=1e-12)
    two = np.array([[1, 1], [0, 1], [1, 1], [0, 1]], dtype=bool)
    assert ss.correlation_factor(two, 0.75) == pytest.approx(1 / 3, rel=1e-12)


@pytest.mark.parametrize("move", ["metropolis", "acs"])
def test_each_level_of_a_run_holds_p0_and_its_chains_gamma(move):
    """A real run (linear limit state, P = 1.3e-3, N = 500, p0 = 0.1), its samples caught
    level by level through `save`: below each intermediate threshold lie exactly p0 N of
    the level's samples (so each level's probability is p0 = 0.1, not 51 / 500), the
    threshold lies between the p0 N-th and next smallest values, the next level's first
    row of states is those seeds, and each level's gamma is Au-Beck's eq. 27-29 summed
    here chain by chain (chain c = samples c, c + Nc, c + 2 Nc, ...)."""
    n, p0, nc = 500, 0.1, 50
    ns = n // nc
    seen = []
    res = ss.subset_simulation(linear(3.0, 4), 4, n=n, p0=p0, seed=3, move=move,
                               save=lambda st: seen.append(np.array(st["y"])))  # fmt: skip
    assert res.converged and len(res.levels) >= 3
    for j, lv in enumerate(res.levels[:-1]):  # the intermediate levels
        y = seen[j]
        assert int(np.sum(y <= lv.threshold)) == nc and lv.probability == p0
        low = np.sort(y)
        assert low[nc - 1] < lv.threshold < low[nc]
        nxt = seen[j + 1]
        assert sorted(nxt[:nc]) == sorted(low[:nc].tolist())  # the seeds start the chains
    for j, lv in enumerate(res.levels[1:], start=1):
        below = seen[j] <= lv.threshold
        p = below.mean()
        gamma = 0.0
        for k in range(1, ns):
            r = (
                sum(
                    float(below[c + t * nc]) * float(below[c + (t + k) * nc])
                    for c in range(nc)
                    for t in range(ns - k)
                )
                / ((ns - k) * nc)
                - p * p
            )
            gamma += 2 * (1 - k / ns) * r / (p * (1 - p))
        assert lv.gamma == pytest.approx(gamma, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("move", ["metropolis", "acs"])
@pytest.mark.parametrize("beta,n,runs", [(2.0, 500, 60), (3.0, 500, 60), (4.5, 1000, 60)])
def test_subset_linear_limit_state(beta, n, runs, move):
    """Mean of independent runs within its stated c.o.v. of Phi(-beta); the stated c.o.v.
    within a factor 2 of the spread over runs (Au-Beck's formula neglects the correlation
    between levels, so it is somewhat low)."""
    dim = 7
    truth = special.ndtr(-beta)
    res = [ss.subset_simulation(linear(beta, dim), dim, n=n, seed=s, move=move)
           for s in range(runs)]  # fmt: skip
    est = np.array([r.estimate for r in res])
    stated = float(np.mean([r.cov for r in res]))
    assert all(r.converged for r in res)
    assert abs(est.mean() / truth - 1) < 3 * stated / np.sqrt(runs)
    assert abs(est.mean() / truth - 1) < stated  # a single run's stated c.o.v.
    spread = est.std(ddof=1) / truth
    assert 0.5 * stated < spread < 2.0 * stated
    assert len(res[0].levels) >= np.floor(-np.log10(truth))  # levels of p0 = 0.1


@pytest.mark.parametrize("move", ["metropolis", "acs"])
def test_subset_two_regions(move):
    beta = 3.0
    truth = 2 * special.ndtr(-beta)
    res = [ss.subset_simulation(two_region(beta), 4, n=500, seed=s, move=move)
           for s in range(60)]  # fmt: skip
    est = np.array([r.estimate for r in res])
    stated = float(np.mean([r.cov for r in res]))
    assert abs(est.mean() / truth - 1) < 3 * stated / np.sqrt(len(res))
    # the failure samples of a run cover both regions (u1 + u2 of both signs)
    s = special.ndtri(res[0].failures[:, :2]).sum(axis=1)
    assert (s > 0).any() and (s < 0).any()


def test_subset_same_seed_same_estimate():
    g = linear(3.0, 5)
    a, b = (ss.subset_simulation(g, 5, n=300, seed=11) for _ in range(2))
    c = ss.subset_simulation(g, 5, n=300, seed=12)
    assert a.estimate == b.estimate and a.simulations == b.simulations
    assert np.array_equal(a.failures, b.failures)
    assert c.estimate != a.estimate


def test_chain_moves_never_leave_the_box():
    """Every point the method asks for lies in the closed unit cube, also when the failure
    region sits in a corner and the chains are pushed far out in normal space."""
    seen = []

    def g(x):
        seen.append(x.copy())
        return 9.0 - special.ndtri(np.clip(x, 1e-300, 1.0)).min(axis=1)  # all u_k >= 9

    ss.subset_simulation(g, 3, n=200, seed=0, proposal_std=5.0, max_levels=12)
    pts = np.concatenate(seen)
    assert pts.min() >= 0.0 and pts.max() <= 1.0
    big = np.array([[-1e6, -40.0, 0.0, 40.0, 1e6]])
    rng = np.random.default_rng(0)
    for _ in range(20):
        big = ss.metropolis_proposal(big, 50.0, rng)
        x = ss.to_unit(big)
        assert x.min() >= 0.0 and x.max() <= 1.0


def test_conditional_proposal_leaves_the_standard_normal_invariant():
    """aCS's move (`rho u + sigma eps`) from standard normal points gives standard normal
    points (Kolmogorov-Smirnov against scipy's normal, and the lag-one correlation is
    `rho`), whatever `sigma` in (0, 1]; the adapted spread is capped at 1."""
    from scipy import stats

    rng = np.random.default_rng(0)
    u = rng.standard_normal((40000, 3))
    sigma = np.array([0.1, 0.6, 1.0])
    xi = ss.conditional_proposal(u, sigma, rng)
    for k in range(3):
        assert stats.kstest(xi[:, k], "norm").pvalue > 0.01, k
        rho = np.corrcoef(u[:, k], xi[:, k])[0, 1]
        assert rho == pytest.approx(np.sqrt(1 - sigma[k] ** 2), abs=0.02), k
    seeds = np.array([[0.0, 0.0], [2.0, 0.1], [4.0, 0.2]])
    np.testing.assert_allclose(ss.acs_sigma(ss.acs_spread(seeds), 0.6), [1.0, 0.06])


def test_subset_failures_are_failures():
    g = linear(3.0, 4)
    r = ss.subset_simulation(g, 4, n=500, seed=0)
    assert len(r.failures) > 0
    np.testing.assert_allclose(g(r.failures), r.failure_values, rtol=0, atol=1e-9)
    assert (r.failure_values <= 0).all()
    assert r.simulations == 500 + (len(r.levels) - 1) * 450 - sum(
        450 - lv.simulations for lv in r.levels[1:]
    )


def test_subset_bad_settings():
    with pytest.raises(ValueError, match="multiple of 1 / p0"):
        ss.subset_simulation(linear(2, 2), 2, n=105, p0=0.1)
    with pytest.raises(ValueError, match="p0"):
        ss.subset_simulation(linear(2, 2), 2, n=100, p0=1.5)
    with pytest.raises(ValueError, match="move = 'gibbs': allowed values are metropolis, acs"):
        ss.subset_simulation(linear(2, 2), 2, n=100, move="gibbs")


def test_failure_is_at_or_below_the_threshold():
    """`g <= c` is a failure (as `iblf search` reaches a threshold at `<=`): a limit state
    that sits exactly on it fails everywhere."""

    def on_threshold(x):
        return np.where(x[:, 0] < 0.25, 0.5, 0.0)  # 3/4 of the box exactly at c = 0.5

    r = montecarlo(on_threshold, 2, 400, threshold=0.5, seed=0)
    assert r.failed == 400
    s = ss.subset_simulation(on_threshold, 2, n=100, threshold=0.0, seed=0)
    truth = 0.75
    assert abs(s.estimate - truth) < 4 * np.sqrt(truth * (1 - truth) / 100)


# ---------------------------------------------------------------- cross-entropy sampling


@pytest.mark.parametrize("beta", [2.0, 3.0, 4.5])
def test_ce_linear_limit_state(beta):
    """Mean of 40 independent runs within 3 standard errors (by its stated c.o.v.) of
    Phi(-beta), down to 3.4e-6; the stated c.o.v. within a factor 1.6 of the spread over
    runs; the stated c.o.v. falls below subset simulation's at the same budget."""
    dim, runs = 7, 40
    truth = special.ndtr(-beta)
    res = [ce.cross_entropy(linear(beta, dim), dim, n=500, final=1000, seed=s)
           for s in range(runs)]  # fmt: skip
    est = np.array([r.estimate for r in res])
    stated = float(np.mean([r.cov for r in res]))
    assert all(r.converged for r in res)
    assert abs(est.mean() / truth - 1) < 3 * stated / np.sqrt(runs)
    spread = est.std(ddof=1) / truth
    assert stated / 1.6 < spread < 1.6 * stated
    assert stated < 0.2  # subset at these budgets states 0.15-0.46 (test above)


def test_ce_interval_covers_the_truth_at_about_its_rate():
    """`estimate +- 1.96 c.o.v. estimate` covers Phi(-3) in about 95 % of 100 runs."""
    truth = special.ndtr(-3.0)
    res = [ce.cross_entropy(linear(3.0, 4), 4, n=300, final=600, seed=s) for s in range(100)]
    hits = [abs(r.estimate - truth) <= 1.96 * r.cov * r.estimate for r in res]
    assert 0.88 <= np.mean(hits) <= 1.0


def test_ce_two_regions():
    """Two half-planes (`P = 2 Phi(-3)`): the diagonal Gaussian spans both and the mean
    over runs is unbiased; the failures found lie in both regions."""
    truth = 2 * special.ndtr(-3.0)
    res = [ce.cross_entropy(two_region(3.0), 4, n=500, final=1000, seed=s) for s in range(40)]
    est = np.array([r.estimate for r in res])
    stated = float(np.mean([r.cov for r in res]))
    assert abs(est.mean() / truth - 1) < 3 * est.std(ddof=1) / truth / np.sqrt(len(res))
    assert abs(est.mean() / truth - 1) < stated
    s = special.ndtri(res[0].failures[:, :2]).sum(axis=1)
    assert (s > 0).any() and (s < 0).any()


def test_ce_weight_is_the_likelihood_ratio_of_the_mixture():
    """`log(phi / q)` against scipy's densities of the two mixture parts, by hand."""
    rng = np.random.default_rng(0)
    mean, var = np.array([1.0, -0.5, 2.0]), np.array([0.3, 1.7, 0.05])
    q = ce.Proposal(mean, var, 0.2)
    u = rng.normal(size=(50, 3)) * 2
    phi = stats.multivariate_normal(np.zeros(3), np.eye(3)).pdf(u)
    gauss = stats.multivariate_normal(mean, np.diag(var)).pdf(u)
    np.testing.assert_allclose(q.log_weight(u), np.log(phi / (0.2 * phi + 0.8 * gauss)),
                               rtol=1e-10)  # fmt: skip
    # the sample is the mixture: 80 % within 4 std of `mean` in the narrow coordinate,
    # and N(0, I)'s share of that window from the other 20 %
    x = q.sample(20000, rng)
    window = (np.abs(x[:, 2] - 2.0) < 0.9).mean()
    assert abs(window - (0.8 + 0.2 * (stats.norm.cdf(2.9) - stats.norm.cdf(1.1)))) < 0.015


def test_ce_fit_is_the_weighted_moments():
    rng = np.random.default_rng(1)
    u, lw = rng.normal(size=(40, 3)), rng.normal(size=40)
    w = np.exp(lw) / np.exp(lw).sum()
    q = ce.fit(u, lw, 0.1)
    np.testing.assert_allclose(q.mean, (w[:, None] * u).sum(axis=0), rtol=1e-12)
    np.testing.assert_allclose(q.var, (w[:, None] * (u - q.mean) ** 2).sum(axis=0),
                               rtol=0, atol=ce.RIDGE * 1.01)  # fmt: skip


def same_seed_runs(estimator):
    """Seeds 4, 4 and 5 of `estimator(g, 5, n=200, final=300, seed=...)` on a linear
    limit state at beta 3: the first result, after checking that the same seed gives the
    same estimate and failures, another seed another estimate, and that every point `g`
    saw lies in the unit box."""
    seen = []

    def g(x):
        seen.append(x.copy())
        return linear(3.0, 5)(x)

    a, b = (estimator(g, 5, n=200, final=300, seed=4) for _ in range(2))
    c = estimator(g, 5, n=200, final=300, seed=5)
    assert a.estimate == b.estimate and np.array_equal(a.failures, b.failures)
    assert c.estimate != a.estimate
    pts = np.concatenate(seen)
    assert pts.min() >= 0.0 and pts.max() <= 1.0
    return a


def test_ce_same_seed_same_estimate_and_points_in_the_box():
    a = same_seed_runs(ce.cross_entropy)
    assert a.simulations == 200 * (len(a.levels) - 1) + 300
    np.testing.assert_allclose(linear(3.0, 5)(a.failures), a.failure_values, atol=1e-9)
    assert (a.failure_values <= 0).all()


def test_ce_not_converged_is_said_and_still_an_estimate():
    """One level of 100 points cannot reach P = 3.4e-6: the run says so; the estimate
    from that level's proposal is still an importance-sampling estimate (finite or 0)."""
    r = ce.cross_entropy(linear(4.5, 3), 3, n=100, final=200, seed=0, max_levels=1)
    assert not r.converged and len(r.levels) == 2
    assert r.levels[-1].threshold == 0.0 and r.estimate >= 0.0


def test_ce_bad_settings():
    with pytest.raises(ValueError, match=r"rho = 1\.5"):
        ce.cross_entropy(linear(2, 2), 2, rho=1.5)
    with pytest.raises(ValueError, match="defensive = 1"):
        ce.cross_entropy(linear(2, 2), 2, defensive=1)
    with pytest.raises(ValueError, match="elite"):
        ce.cross_entropy(linear(2, 2), 2, n=10, rho=0.1)


# ---------------------------------------------------------------- subset, then importance sampling


def _subset_is_runs(g, dim, runs):
    return [mx.subset_importance(g, dim, n=500, final=1000, seed=s, move="acs")
            for s in range(runs)]  # fmt: skip


@pytest.mark.parametrize("beta", [2.0, 3.0, 4.5])
def test_subset_is_linear_limit_state(beta):
    """Mean of 30 runs within 3 standard errors of Phi(-beta), down to 3.4e-6; the stated
    c.o.v. within a factor 1.6 of the spread over runs and below the Au-Beck c.o.v. of
    the same runs' subset stage."""
    dim, runs = 7, 30
    truth = special.ndtr(-beta)
    res = _subset_is_runs(linear(beta, dim), dim, runs)
    est = np.array([r.estimate for r in res])
    stated = float(np.mean([r.cov for r in res]))
    spread = est.std(ddof=1) / truth
    assert all(r.converged for r in res)
    assert abs(est.mean() / truth - 1) < 3 * spread / np.sqrt(runs)
    assert stated / 1.6 < spread < 1.6 * stated
    assert stated < np.mean([r.subset.cov for r in res])


def test_subset_is_two_corners():
    """Two opposite corners (`P = 1.0e-3`, 81 % and 19 % of it): the mean of 40 runs
    within 3 standard errors of the truth, the stated c.o.v. within a factor 1.6 of the
    spread, and the first run's mixture has a component in each corner."""
    b1, b2, runs = 1.9, 2.2, 40
    truth = special.ndtr(-b1) ** 2 + special.ndtr(-b2) ** 2
    res = _subset_is_runs(two_corners(b1, b2), 7, runs)
    est = np.array([r.estimate for r in res])
    stated = float(np.mean([r.cov for r in res]))
    spread = est.std(ddof=1) / truth
    assert abs(est.mean() / truth - 1) < 3 * spread / np.sqrt(runs)
    assert stated / 1.6 < spread < 1.6 * stated
    m = res[0].proposal.means
    assert ((m[:, 0] > 1) & (m[:, 1] < -1)).any() and ((m[:, 0] < -1) & (m[:, 1] > 1)).any()


def test_mixture_weight_is_the_likelihood_ratio_and_the_sample_its_law():
    """`log(phi / q)` against scipy's densities of the parts, by hand; the sample's share
    near each component's mean is that component's weight (plus the input law's share)."""
    rng = np.random.default_rng(0)
    w = np.array([0.7, 0.3])
    means = np.array([[2.0, -2.0, 0.0], [-2.5, 2.5, 0.5]])
    var = np.array([[0.1, 0.2, 1.0], [0.05, 0.1, 0.8]])
    q = mx.MixtureProposal(w, means, var, 0.2)
    u = rng.normal(size=(60, 3)) * 2
    phi = stats.multivariate_normal(np.zeros(3), np.eye(3)).pdf(u)
    mix = sum(w[k] * stats.multivariate_normal(means[k], np.diag(var[k])).pdf(u) for k in (0, 1))
    np.testing.assert_allclose(q.log_weight(u), np.log(phi / (0.2 * phi + 0.8 * mix)),
                               rtol=1e-10)  # fmt: skip
    x = q.sample(40000, rng)
    near = [(np.abs(x[:, :2] - means[k, :2]).max(axis=1) < 1.0).mean() for k in (0, 1)]
    box = [np.prod(np.diff(stats.norm.cdf(means[k, :2, None] + [-1, 1]))) for k in (0, 1)]
    for k in (0, 1):
        inner = np.prod(stats.norm.cdf(1 / np.sqrt(var[k, :2])) * 2 - 1)
        assert abs(near[k] - (0.8 * w[k] * inner + 0.2 * box[k])) < 0.01


def test_mixture_fit_finds_two_clusters_and_shrinks_towards_the_input_law():
    """EM on 3000 points of a known two-component mixture: BIC picks 2 components, their
    weights and means come back; the variances are the fitted ones shrunk by
    `PRIOR` pseudo-samples of 1 and widened by `INFLATE`, recomputed here by hand."""
    rng = np.random.default_rng(3)
    n, d = 3000, 4
    pick = rng.uniform(size=n) < 0.25
    truth_m = np.array([[2.0, -2.0, 0.0, 0.0], [-2.0, 2.0, 0.0, 0.0]])
    truth_s = np.array([[0.3, 0.3, 1.0, 1.0], [0.5, 0.2, 1.0, 1.0]])
    k = pick.astype(int)
    u = truth_m[k] + rng.standard_normal((n, d)) * truth_s[k]
    q = mx.mixture_fit(special.ndtr(u), 0.1, np.random.default_rng(0))
    assert len(q.weights) == 2
    order = np.argsort(-q.weights)  # the heavier (75 %) is the first truth component
    np.testing.assert_allclose(q.weights[order], [0.75, 0.25], atol=0.03)
    np.testing.assert_allclose(q.means[order], truth_m, atol=0.1)
    nk = q.weights[order, None] * n
    fitted = (q.var[order] / mx.INFLATE**2 * (nk + mx.PRIOR) - mx.PRIOR) / nk
    np.testing.assert_allclose(np.sqrt(fitted), truth_s, rtol=0.1)


def test_subset_is_same_seed_same_estimate_points_in_the_box_and_its_cost():
    a = same_seed_runs(mx.subset_importance)
    assert a.simulations == a.subset.simulations + 300 == sum(lv.simulations for lv in a.levels)
    assert a.levels[:-1] == a.subset.levels and a.levels[-1].samples == 300
    np.testing.assert_allclose(linear(3.0, 5)(a.failures), a.failure_values, atol=1e-9)
    assert (a.failure_values <= 0).all() and len(a.failures) > len(a.subset.failures)


def test_subset_is_with_no_failure_found_is_plain_monte_carlo():
    """One subset level cannot reach `P = 3.4e-6`: not converged, no failure to fit, and
    the estimate stage samples the input law itself (every weight 1)."""
    r = mx.subset_importance(linear(4.5, 3), 3, n=100, final=200, seed=0, max_levels=1)
    assert not r.converged and len(r.proposal.weights) == 0
    assert r.estimate == r.levels[-1].probability


def test_subset_is_bad_settings():
    with pytest.raises(ValueError, match="final = 1"):
        mx.subset_importance(linear(2, 2), 2, final=1)
    with pytest.raises(ValueError, match="defensive = 0"):
        mx.subset_importance(linear(2, 2), 2, defensive=0)
    with pytest.raises(ValueError, match=r"p0 = 1\.5"):
        mx.subset_importance(linear(2, 2), 2, p0=1.5)


# ---------------------------------------------------------------- interrupted and resumed


class _Interrupt:
    """`g` that raises KeyboardInterrupt on its `after`-th call (then never again)."""

    def __init__(self, g, after):
        self.g, self.after, self.calls = g, after, 0

    def __call__(self, x):
        self.calls += 1
        if self.calls == self.after:
            raise KeyboardInterrupt
        return self.g(x)


def _same(a, b):
    assert a.estimate == b.estimate and a.cov == b.cov and a.simulations == b.simulations
    assert a.converged == b.converged and len(a.levels) == len(b.levels)
    for la, lb in zip(a.levels, b.levels, strict=True):  # acceptance and gamma may be NaN
        np.testing.assert_array_equal(list(la.__dict__.values()), list(lb.__dict__.values()))
    np.testing.assert_array_equal(a.failures, b.failures)
    np.testing.assert_array_equal(a.failure_values, b.failure_values)


@pytest.mark.parametrize("where", [0.0, 0.3, 0.6, 0.99])
@pytest.mark.parametrize("method", ["subset", "acs", "ce", "subset-is"])
def test_a_resumed_run_ends_as_the_uninterrupted_one(method, where):
    """Interrupted at a batch of evaluations (a fraction `where` of the run's batches,
    the second at the earliest), resumed from the last state it saved (round-tripped
    through `progress.npz`): the same result bit for bit."""
    import tempfile

    from iblf_jax.probability.run import load_progress, save_progress

    g, dim = linear(3.5, 4), 4
    move = "acs" if method == "acs" else "metropolis"
    run = {
        "subset": lambda g, **kw: ss.subset_simulation(g, dim, n=200, seed=3, move=move, **kw),
        "ce": lambda g, **kw: ce.cross_entropy(g, dim, n=200, final=300, seed=3, **kw),
        "subset-is": lambda g, **kw: mx.subset_importance(g, dim, n=200, final=300, seed=3,
                                                          **kw),
    }[method if method != "acs" else "subset"]  # fmt: skip
    counted = _Interrupt(g, -1)
    whole = run(counted)
    after = max(2, round(where * counted.calls))
    saved = []
    with pytest.raises(KeyboardInterrupt):
        run(_Interrupt(g, after), save=saved.append)
    assert saved  # the first state is saved before (ce) or after (subset) the first batch
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "progress.npz"
        save_progress(path, saved[-1], "f" * 16)
        state = load_progress(path, "f" * 16)
        with pytest.raises(ValueError, match="another config"):
            load_progress(path, "0" * 16)
    _same(run(g, resume=state), whole)


# ---------------------------------------------------------------- on the rollout (Case 1)


def case1_raw(**probability) -> dict:
    """The rare falsification box at a 0.5 s horizon; failure: a relative margin <= 0.31
    (about 1 sample in 100 of this box). `subset` with Metropolis unless told."""
    return {
        "name": "prob_test",
        "plant": "case1",
        "simulation": {"t_final": 0.5, "dt": 1e-3, "settle_time": 0.25, "dtype": "float32",
                       "audit": 0},
        "sweep": {"samples": 16, "method": "random", "vary": {
            "a1": {"low": 0.5, "high": 0.7}, "a2": {"low": 0.5, "high": 1.5},
            "a3": {"low": 1.0, "high": 1.5}, "d_amp": {"low": 0.0, "high": 0.28},
            "d_freq": {"low": 0.1, "high": 1.0}, "x1_0": {"low": -0.4, "high": 0.4},
            "x2_0": {"low": -0.5, "high": 0.5}}},
        "search": {"objective": "robustness", "threshold": 0.31},
        # subset with Metropolis unless told (the default estimator is subset-is)
        "probability": {"batch": 100, "estimator": "subset", "move": "metropolis", **probability},
    }  # fmt: skip


@pytest.mark.slow
def test_case1_subset_agrees_with_montecarlo():
    from iblf_jax.config import parse_config
    from iblf_jax.probability.run import estimate, limit_state

    mc_cfg = parse_config(case1_raw(estimator="montecarlo", samples=2000, seed=1))
    ss_cfg = parse_config(case1_raw(estimator="subset", per_level=300, seed=2))
    mc = estimate(mc_cfg, limit_state(mc_cfg))
    ss_ = estimate(ss_cfg, limit_state(ss_cfg))
    assert 4 <= mc.failed <= 80  # the box is what the test is about (about 1e-2)
    assert len(ss_.levels) >= 2 and ss_.converged
    spread = np.hypot(mc.cov * mc.estimate, ss_.cov * ss_.estimate)
    assert abs(ss_.estimate - mc.estimate) <= 3 * spread
    assert ss_.simulations < mc.simulations / 2


@pytest.mark.slow
def test_iblf_probability_folder_and_rerun(tmp_path, capsys):
    """The CLI writes every output, the resolved config loads back equal, and a failure
    sample's `iblf simulate` line re-runs it to a failure."""
    import shlex

    import pandas as pd

    from iblf_jax.cli import main
    from iblf_jax.config import load_config, parse_config, to_toml

    cfg = parse_config(case1_raw(per_level=100, normal={"x1_0": {"mean": 0.3, "std": 0.1}}))
    src = tmp_path / "c.toml"
    src.write_text(to_toml(cfg))
    out = tmp_path / "prob"
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 0
    for name in ("config.toml", "meta.json", "levels.parquet", "failures.parquet",
                 "probability.md", "probability.png"):  # fmt: skip
        assert (out / name).is_file(), name
    assert load_config(out / "config.toml") == cfg
    fails = pd.read_parquet(out / "failures.parquet")
    assert len(fails) > 0 and (fails["objective"] <= 0.31).all()
    assert fails["x1_0"].mean() > 0.1  # drawn around the normal's mean 0.3, not uniformly
    levels = pd.read_parquet(out / "levels.parquet")
    assert {"threshold", "acceptance", "samples", "simulations"} <= set(levels.columns)
    # the first failure's `iblf simulate` line sets exactly its parameters, and a single
    # (unbatched) rollout of those parameters fails with the same objective
    from iblf_jax import as_params
    from iblf_jax.config import parse_override
    from iblf_jax.integrate import compiled_simulate
    from iblf_jax.search import objective as ob
    from iblf_jax.search.run import objective_of

    first = fails.iloc[0]
    argv = shlex.split(first["command"])
    assert argv[:3] == ["iblf", "simulate", str(out / "config.toml")]
    sets = dict(parse_override(argv[k + 1]) for k, a in enumerate(argv) if a == "--set")
    assert set(sets) == set(cfg.sweep.vary)
    assert all(sets[n] == first[n] for n in sets)
    values = {**cfg.params, **sets}
    spec = cfg.spec()
    metrics = compiled_simulate(spec)(as_params(values, spec))
    cols = {k: np.asarray(v, dtype=np.float64) if k != "status" else np.asarray(v)
            for k, v in metrics.items()}  # fmt: skip
    cols |= {k: np.asarray(v, dtype=np.float64) for k, v in values.items()}
    value = float(ob.evaluate(objective_of(cfg), cols))
    assert value <= 0.31
    assert value == pytest.approx(first["objective"], abs=1e-6)
    # a second run into the same folder is refused, nothing deleted
    capsys.readouterr()
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err


@pytest.mark.slow
def test_iblf_probability_ce_folder(tmp_path):
    """`estimator = "ce"` from the command line: its levels end with the estimate stage at
    the failure threshold, the record says what it cost, every failure row fails."""
    import json

    import pandas as pd

    from iblf_jax.cli import main
    from iblf_jax.config import parse_config, to_toml

    cfg = parse_config(case1_raw(estimator="ce", per_level=100, final_samples=200))
    src = tmp_path / "c.toml"
    src.write_text(to_toml(cfg))
    out = tmp_path / "prob"
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 0
    levels = pd.read_parquet(out / "levels.parquet")
    meta = json.loads((out / "meta.json").read_text())
    assert levels["threshold"].iloc[-1] == 0.31 and levels["samples"].iloc[-1] == 200
    assert meta["simulations"] == 100 * (len(levels) - 1) + 200 == levels["simulations"].sum()
    assert meta["levels"] == len(levels) - 1 and meta["state"] == "complete"
    text = (out / "probability.md").read_text()
    assert "**Estimator `ce`**" in text and f"estimate: **{meta['estimate']:.3g}**" in text
    fails = pd.read_parquet(out / "failures.parquet")
    assert len(fails) > 0 and (fails["objective"] <= 0.31).all()


@pytest.mark.slow
def test_iblf_probability_subset_is_folder(tmp_path, capsys):
    """`estimator = "subset-is"` from the command line: subset's levels, then the estimate
    stage; the record and the report carry both estimates and the whole cost; every
    failure row fails; `defensive = 0` is refused (it would leave the weights unbounded)."""
    import json

    import pandas as pd

    from iblf_jax.cli import main
    from iblf_jax.config import parse_config, to_toml

    cfg = parse_config(case1_raw(estimator="subset-is", per_level=100, final_samples=200))
    src = tmp_path / "c.toml"
    src.write_text(to_toml(cfg))
    out = tmp_path / "prob"
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 0
    levels = pd.read_parquet(out / "levels.parquet")
    meta = json.loads((out / "meta.json").read_text())
    assert levels["threshold"].iloc[-1] == 0.31 and levels["samples"].iloc[-1] == 200
    assert meta["simulations"] == meta["subset_simulations"] + 200 == levels["simulations"].sum()
    assert meta["levels"] == len(levels) - 1 and meta["state"] == "complete"
    assert meta["components"] >= 1 and meta["estimate"] > 0
    text = (out / "probability.md").read_text()
    assert "**Estimator `subset-is`**" in text and f"estimate: **{meta['estimate']:.3g}**" in text
    assert f"subset's own estimate from the first stage: {meta['subset_estimate']:.3g}" in text
    fails = pd.read_parquet(out / "failures.parquet")
    assert len(fails) > 0 and (fails["objective"] <= 0.31).all()
    capsys.readouterr()
    bad = tmp_path / "bad.toml"
    bad.write_text(to_toml(cfg).replace("defensive = 0.1", "defensive = 0.0"))
    assert main(["probability", str(bad), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip()
    assert "probability.defensive = 0.0: must be in (0, 1) with estimator = 'subset-is'" in err
    assert not (tmp_path / "never").exists()


@pytest.mark.slow
def test_iblf_probability_resume(tmp_path, capsys, monkeypatch):
    """Ctrl-C in the middle of a subset run leaves `progress.npz` and says how to resume;
    `--resume` writes the tables an uninterrupted run writes (the re-run lines name the
    folder, so compared without it); a complete run, a changed config and a folder with
    no run are refused in one line, exit 2."""
    import json
    import shutil

    import pandas as pd

    from iblf_jax.cli import main
    from iblf_jax.config import parse_config, to_toml
    from iblf_jax.probability import run as prun

    src = tmp_path / "c.toml"
    src.write_text(to_toml(parse_config(case1_raw(per_level=100, seed=4))))
    whole, out = tmp_path / "whole", tmp_path / "cut"
    assert main(["probability", str(src), "--out", str(whole), "--quiet"]) == 0
    real, calls = prun.LimitState.__call__, []

    def interrupted(self, w):
        calls.append(len(np.atleast_2d(w)))
        if len(calls) == 12:  # inside level 1's chains
            raise KeyboardInterrupt
        return real(self, w)

    def counted(self, w):
        calls.append(len(np.atleast_2d(w)))
        return real(self, w)

    monkeypatch.setattr(prun.LimitState, "__call__", interrupted)
    capsys.readouterr()
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 130
    assert "--resume" in capsys.readouterr().err
    assert (out / "progress.npz").is_file()
    assert json.loads((out / "meta.json").read_text())["state"] == "interrupted"
    cut_sims, calls[:] = sum(calls[:11]), []  # the 12th call never ran
    monkeypatch.setattr(prun.LimitState, "__call__", counted)
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 2
    assert "use --resume to go on" in capsys.readouterr().err
    damaged = tmp_path / "damaged"  # the same interrupted run, its meta.json damaged
    shutil.copytree(out, damaged)
    (damaged / "meta.json").write_text('{"command": "iblf probability", "sta')
    edited = tmp_path / "edited"  # the same interrupted run, its config.toml edited by hand
    shutil.copytree(out, edited)
    text = (out / "config.toml").read_text()
    (edited / "config.toml").write_text(text.replace("seed = 4", "seed = 9"))
    assert (edited / "config.toml").read_text() != text
    capsys.readouterr()
    prun._check_resume(prun.Store(edited), text)  # progress.npz proves the given config
    assert "was changed after the run started" in capsys.readouterr().err
    assert (edited / "config.toml").read_text() == text
    assert main(["probability", str(src), "--out", str(out), "--resume", "--quiet"]) == 0
    assert not (out / "progress.npz").exists()
    for name in ("levels.parquet", "failures.parquet"):
        a, b = pd.read_parquet(whole / name), pd.read_parquet(out / name)
        pd.testing.assert_frame_equal(a.drop(columns=["command"], errors="ignore"),
                                      b.drop(columns=["command"], errors="ignore"))  # fmt: skip
    meta, ref = (json.loads((d / "meta.json").read_text()) for d in (out, whole))
    assert (meta["estimate"], meta["simulations"]) == (ref["estimate"], ref["simulations"])
    # every invocation is recorded, with the simulations it ran (counted above)
    assert [(i["state"], i["simulations"]) for i in meta["invocations"]] == [
        ("interrupted", cut_sims), ("finished", sum(calls))]  # fmt: skip
    # a damaged record is kept aside by --resume, and the new one says what is not known
    capsys.readouterr()
    with prun.Store(damaged).lock("test"):
        _, invs, record = prun.start_record(prun.Store(damaged), resume=True)
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "meta.json was damaged" in line and "are not known" in line
    assert [i["state"] for i in invs] == ["unknown", "running"] and invs[-1] is record
    (kept,) = damaged.glob("meta.json.damaged-*")
    assert kept.read_text() == '{"command": "iblf probability", "sta'
    prun._prepare(prun.Store(damaged), overwrite=True)  # what --overwrite clears: all ours
    assert not list(damaged.glob("meta.json.damaged-*"))
    for argv, match in (
        ([str(src), "--out", str(out), "--resume"], "is complete; nothing to resume"),
        ([str(src), "--out", str(out), "--resume", "--set", "probability.seed=5"],
         "config differs"),
        ([str(src), "--out", str(tmp_path / "none"), "--resume"], "holds no iblf probability"),
    ):  # fmt: skip
        capsys.readouterr()
        assert main(["probability", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err, err
    assert not (tmp_path / "none").exists()


@pytest.mark.parametrize("key,value,match", [
    ("p0", 0.3, "probability.p0 = 0.3: must be 1 / an integer"),
    ("per_level", 105, "probability.per_level = 105: must be a multiple of 1 / p0 = 10"),
    ("estimator", "is", "probability.estimator = 'is': allowed values are subset, subset-is, ce, "
     "montecarlo"),
    ("defensive", 1.0, r"probability.defensive = 1.0: must be in \[0, 1\)"),
    ("final_samples", 1, "probability.final_samples = 1: must be an integer >= 2"),
    ("bogus", 1, "unknown key probability.bogus"),
    ("normal", {"k1": {"mean": 0, "std": 1}}, "probability.normal.k1 = .*not a parameter"),
    ("normal", {"a1": {"mean": 0.6, "std": 0}}, r"probability.normal.a1.std = 0: must be > 0"),
])  # fmt: skip
def test_bad_probability_table(tmp_path, capsys, key, value, match):
    """One line naming the key, the value and what is allowed; exit 2; nothing written."""
    import re

    from iblf_jax.cli import main
    from iblf_jax.config import _toml_value, parse_config, to_toml

    text = re.sub(rf"\n{key} = [^\n]*", "", to_toml(parse_config(case1_raw())))
    if isinstance(value, dict):
        text += f"\n[probability.{key}]\n" + "".join(
            f"{k} = {{ mean = {v['mean']}, std = {v['std']} }}\n" for k, v in value.items()
        )
    else:
        text = text.replace("[probability]\n", f"[probability]\n{key} = {_toml_value(value)}\n")
    src = tmp_path / "c.toml"
    src.write_text(text)
    out = tmp_path / "never"
    assert main(["probability", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err
    assert not out.exists()


def test_sweep_headline_gives_the_failure_interval():
    import pandas as pd

    from iblf_jax.sweep.summary import headline

    worst = pd.DataFrame({"metric": [], "worst": [], "sample_id": [], "over": []})
    none = headline({"ok": 4096}, 4096, worst, Path("DIR"))
    high = 1 - 0.025 ** (1 / 4096)  # the exact bound with nothing failed
    assert f"0 of 4096: below {high:.3g} at 95 %" in none
    some = headline({"ok": 997, "state_violation": 3}, 1000, worst, Path("DIR"))
    ref = stats.binomtest(3, 1000).proportion_ci(0.95, method="exact")
    assert f"3 of 1000 (0.003; 95 % interval {ref.low:.3g} .. {ref.high:.3g}" in some


# ---------------------------------------------------------------- subset as a search method


class _Linear:
    """A search evaluator whose objective is `linear(beta, d)`: falsified at P = Phi(-beta)."""

    def __init__(self, beta, dim):
        self.g, self.seen = linear(beta, dim), []

    def values(self, u):
        self.seen.append(np.asarray(u))
        return self.g(np.asarray(u)), None


def test_subset_search_falsifies_a_rare_event_sooner_than_random():
    """At P = Phi(-3.09) = 1e-3 random sampling needs 1000 simulations on average; the
    subset falsifier (4 chains, p0 = 0.1) needs a few hundred at most, in every trial,
    and never asks for a point outside the box."""
    from iblf_jax.search.methods import make_method
    from iblf_jax.search.run import run_trial

    beta, dim = 3.09, 7
    method = make_method("subset", dim, 16, chains=4, p0=0.1)
    needed = []
    for seed in range(10):
        ev = _Linear(beta, dim)
        trial = run_trial(method, seed, ev, 2000, 0.0, True)
        needed.append(trial.needed(0.0))
        pts = np.concatenate(ev.seen)
        assert pts.min() >= 0.0 and pts.max() <= 1.0
    assert all(n is not None for n in needed)
    assert np.median(needed) < 200


def test_subset_search_same_seed_same_result():
    from iblf_jax.search.methods import make_method
    from iblf_jax.search.run import run_trial

    method = make_method("subset", 4, 16, chains=4)
    runs = [run_trial(method, s, _Linear(2.5, 4), 200, -np.inf, False) for s in (5, 5, 6)]
    np.testing.assert_array_equal(runs[0].values, runs[1].values)
    assert not np.array_equal(runs[0].values, runs[2].values)
    # without a stop it keeps walking down: the best of the later levels beats level 0's
    assert runs[0].values[40:].min() < runs[0].values[:40].min()


@pytest.mark.slow
def test_from_sweep_counts_the_search_failure_event(tmp_path):
    """A random sweep's rows give the same failure count as the limit state on the same
    points (the objective evaluated on decoded rows equals the rollout's)."""
    from iblf_jax.config import parse_config
    from iblf_jax.probability.run import from_sweep, limit_state
    from iblf_jax.search.box import Box
    from iblf_jax.sweep.runner import run_sweep

    raw = case1_raw()
    raw["sweep"] |= {"samples": 48, "chunk_size": 16, "seed": 3}
    raw["search"]["threshold"] = 0.45  # about 1 in 5 fails: a few in 48
    cfg = parse_config(raw)
    run_sweep(cfg, tmp_path / "sw", quiet=True, report=False)
    res, fails = from_sweep(tmp_path / "sw")
    assert res.simulations == 48
    import pandas as pd

    rows = pd.concat([pd.read_parquet(p) for p in sorted((tmp_path / "sw").glob("samples/*"))])
    box = Box.from_vary(cfg.sweep.vary)
    values = limit_state(cfg)(box.to_unit(rows[list(box.names)].to_numpy()))
    assert res.failed == int((values <= 0.45).sum())
    assert 0 < res.failed < 48 and len(fails) == res.failed
    assert res.interval.low <= res.estimate <= res.interval.high

    # "at or below": the same rows (the threshold is not part of the rollout) with the
    # threshold exactly one row's objective count that row as failed
    from iblf_jax.probability.run import failure_event
    from iblf_jax.search import objective as ob

    obj, _, _ = failure_event(cfg)
    cols = {c: rows[c].to_numpy() for c in rows.columns}
    cols = {c: v if v.dtype == object else v.astype(np.float64) for c, v in cols.items()}
    own = np.asarray(ob.evaluate(obj, cols), np.float64)
    at = float(np.sort(own)[len(own) // 2])  # a middle row's value, exactly
    raw["search"]["threshold"] = at
    assert failure_event(parse_config(raw))[1] == at  # robustness: threshold as it is
    run_sweep(parse_config(raw), tmp_path / "at", quiet=True, report=False)
    res_at, _ = from_sweep(tmp_path / "at")
    assert res_at.failed == int((own <= at).sum()) == len(own) // 2 + 1


def test_subset_search_levels_and_chains():
    """Driven by hand: each level holds `chains / p0` samples; the next threshold is the
    midpoint of its `chains`-th and next smallest values (recomputed here from what was
    told); every chain state stays at or below its level's threshold."""
    from iblf_jax.search.methods import make_method

    g = linear(2.0, 3)
    m = make_method("subset", 3, 16, chains=4, p0=0.2)
    state, level_values, thresholds = m.init(0), [], [np.inf]
    for _ in range(5 + 4 * 4):  # level 0: 5 asks of 4; then 4 seeds + 4 chain steps a level
        points, needs_grad, state = m.ask(state)
        assert not needs_grad and points.shape == (4, 3)
        values = g(points)
        before = state.threshold
        state = m.tell(state, points, values, None)
        if np.isfinite(before):  # a chain step: keep a candidate only at or below b
            level_values.append(np.where(values <= before, values, np.nan))
        else:
            level_values.append(values)
        if len(state.chains_y):
            assert (state.chains_y <= state.threshold).all()
        if state.threshold != thresholds[-1]:
            thresholds.append(state.threshold)
    assert len(thresholds) == 6 and np.all(np.diff(thresholds[1:]) < 0)
    # level 0: the 20 i.i.d. values told; its threshold is their midpoint quantile
    first = np.sort(np.concatenate(level_values[:5]))
    assert thresholds[1] == pytest.approx(0.5 * (first[3] + first[4]))


def test_failure_event_defaults_and_refusals(tmp_path):
    """Without [search]: robustness at 0 (a crossed bound); a metric objective needs a
    threshold, refused before anything is written."""
    from iblf_jax.config import parse_config
    from iblf_jax.probability import probability
    from iblf_jax.probability.run import failure_event

    raw = case1_raw()
    del raw["search"]
    obj, target, _ = failure_event(parse_config(raw))
    assert (obj.kind, target) == ("robustness", 0.0)
    raw["search"] = {"objective": "metric", "metric": "z1_tail_max", "direction": "max"}
    with pytest.raises(ValueError, match=r"search\.threshold: missing"):
        probability(parse_config(raw), tmp_path / "never")
    assert not (tmp_path / "never").exists()


def test_the_default_estimator_and_an_old_folder_of_the_former_one(tmp_path, capsys):
    """No estimator named: `subset-is` with `acs` and 3000 importance samples, written out
    in full. A folder the former default wrote (`subset`, Metropolis, 1000; its text has no
    `move` line) is refused by `--resume` with the usual message, whether the config names
    no estimator or names `subset` and 1000 (its move is now `acs`: the text would be the
    old one, were `move` not written out), never continued."""
    import re

    from iblf_jax.cli import main
    from iblf_jax.config import parse_config, to_toml

    raw = case1_raw()
    del raw["probability"]
    cfg = parse_config(raw)
    p = Probability()
    assert (p.estimator, p.move, p.final_samples, p.per_level) == ("subset-is", "acs", 3000, 1000)
    text = to_toml(replace(cfg, probability=p))
    for line in ('estimator = "subset-is"', 'move = "acs"', "final_samples = 3000"):
        assert line in text
    old = re.sub(r'move = "acs"\n', "", text).replace('"subset-is"', '"subset"')
    old = old.replace("final_samples = 3000", "final_samples = 1000")
    assert parse_config(tomllib.loads(old)).probability.move == "acs"  # what it would mean now
    named = tmp_path / "named.toml"
    named.write_text(re.sub(r"\n\[probability\][^\[]*", "\n", old, flags=re.S)
                     + '\n[probability]\nestimator = "subset"\nfinal_samples = 1000\n')  # fmt: skip
    plain = tmp_path / "plain.toml"
    plain.write_text(to_toml(cfg))
    out = tmp_path / "old"
    out.mkdir()
    (out / "config.toml").write_text(old)
    (out / "meta.json").write_text('{"command": "iblf probability", "state": "running"}')
    (out / "progress.npz").write_bytes(b"")
    for src in (plain, named):
        capsys.readouterr()
        assert main(["probability", str(src), "--out", str(out), "--resume"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "the config differs" in err, err
    assert (out / "config.toml").read_text() == old


def small_raw(**probability) -> dict:
    """`case1_raw` in float64 at `dt = 2e-3` in batches of at most 32 simulations: the
    program of the sweep tests' small config (tests/test_sweep_records.py), which a worker
    then compiles once for all of them."""
    raw = case1_raw(**probability)
    raw["simulation"] |= {"dtype": "float64", "dt": 2e-3}
    raw["probability"]["batch"] = 4
    return raw


def wide_raw(search: dict) -> dict:
    """`small_raw` with initial states and a disturbance wide enough that some samples end
    `infeasible` (a filtered virtual control at its bound), some before `settle_time`."""
    raw = small_raw()
    raw["sweep"]["vary"] |= {"x1_0": {"low": -0.79, "high": 0.79},
                             "x2_0": {"low": -2.4, "high": 2.4},
                             "d_amp": {"low": 0.0, "high": 8.0}}  # fmt: skip
    raw["search"] = {"batch": 4, **search}
    return raw


@pytest.mark.parametrize("search", [
    {"objective": "metric", "metric": "margin_rel_min", "threshold": 0.05},
    {"objective": "metric", "metric": "z1_tail_max", "direction": "max", "threshold": 0.3},
    {"objective": "robustness", "threshold": -0.9},
], ids=["margin_rel_min", "z1_tail_max", "robustness below 0"])  # fmt: skip
def test_a_crossed_constraint_is_a_failure_of_every_event(search):
    """Real rollouts (0.5 s) of 32 points of a wide box: the failure event of `iblf
    probability` (its limit state at or below the threshold) and of `iblf search` (its
    evaluator, the same test) is exactly "status not ok, or the metric beyond its
    threshold", recomputed here from the decoded rows: a sample that ended `infeasible`
    with a positive `margin_rel_min`, one that failed before `settle_time` (its tail
    metric NaN) and one that failed late (robustness above -0.9) all count."""
    from iblf_jax.config import parse_config
    from iblf_jax.probability.run import failure_event, limit_state
    from iblf_jax.search.run import evaluator

    cfg = parse_config(wide_raw(search))
    lim = limit_state(cfg)
    _, target, _ = failure_event(cfg)
    w = np.random.default_rng(0).uniform(size=(32, 7))  # one padded batch, as a chunk of 4
    searched, rows = evaluator(cfg).values(w)  # iblf search's evaluator, and the rows
    crossed = rows["status"] != "ok"
    assert 3 <= crossed.sum() <= 29  # the box is what the test is about
    if search["objective"] == "metric":
        m = rows[search["metric"]].astype(np.float64)
        beyond = (m >= 0.3) if search.get("direction") == "max" else (m <= 0.05)
        # the cases the event was missing: a crossing with a good (or no) metric
        assert (crossed & ~(m <= 0.05) & np.isfinite(m)).any() or (crossed & np.isnan(m)).any()
    else:
        beyond = np.zeros(len(w), dtype=bool)  # robustness below 0: only crossings count
        late = rows["t_fail"].astype(np.float64) > 0.05  # -(1 - t / t_final) > -0.9
        assert (crossed & late).any()
    expected = crossed | beyond
    assert np.array_equal(lim(w) <= target, expected)  # iblf probability's limit state
    assert np.array_equal(searched <= target, expected)


def test_a_feasible_samples_only_event_is_refused(tmp_path):
    """`require_ok = true` (the worst feasible sample) could never fail with `robustness`:
    refused in one line before anything is written, with every objective."""
    from iblf_jax.config import parse_config
    from iblf_jax.probability import probability

    for search in ({"objective": "robustness", "require_ok": True},
                   {"objective": "tracking", "z1_bound": 0.02, "require_ok": True},
                   {"objective": "metric", "metric": "z1_max", "threshold": 0.1,
                    "require_ok": True}):  # fmt: skip
        with pytest.raises(ValueError, match=r"search\.require_ok = true: iblf probability "
                           "counts every sample that crosses a constraint"):  # fmt: skip
            probability(parse_config(wide_raw(search)), tmp_path / "never")
    assert not (tmp_path / "never").exists()


def test_falsified_on_decoded_rows():
    """The event on a sweep's decoded rows (`from_sweep`): strings for the status."""
    from iblf_jax.failure import Objective, falsified

    cols = {"status": np.array(["ok", "infeasible", "ok", "state_violation"], dtype=object),
            "t_fail": np.array([np.inf, 0.1, np.inf, 0.4]),
            "margin_rel_min": np.array([0.3, 0.4, 0.01, np.nan])}  # fmt: skip
    obj = Objective("metric", t_final=0.5, metric="margin_rel_min", target=0.05)
    assert falsified(obj, cols).tolist() == [False, True, True, True]


@pytest.mark.parametrize(
    ("settings", "converged", "estimate"),
    [
        pytest.param({"max_levels": 1, "per_level": 30}, False, None, id="max_levels reached"),
        pytest.param({"per_level": 30, "threshold": 2.0}, True, 1.0, id="every sample fails"),
    ],
)
def test_a_subset_run_at_its_limits_writes_its_record(tmp_path, capsys, settings, converged,
                                                      estimate):  # fmt: skip
    """A subset run that stops at `max_levels`, and one where every sample fails
    (robustness <= 1 < 2 always), end with exit code 0 and a record: `meta.json` says
    whether it converged and `probability.md` the estimate (P = 1: one sample would do)."""
    import json

    from iblf_jax.cli import main
    from iblf_jax.config import parse_config, to_toml

    threshold = settings.pop("threshold", None)
    raw = small_raw(**settings)
    if threshold is not None:
        raw["search"]["threshold"] = threshold
    src = tmp_path / "c.toml"
    src.write_text(to_toml(parse_config(raw)))
    out = tmp_path / "prob"
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 0, capsys.readouterr()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["converged"] is converged and meta["state"] == "complete"
    text = (out / "probability.md").read_text()
    assert ("not converged" in text) is (not converged)
    if estimate is not None:
        assert f"estimate: **{estimate:.3g}**" in text
        assert "about 1 simulations" in text


@pytest.mark.parametrize("estimator", ["subset", "subset-is", "ce"])
def test_a_box_that_never_fails_states_a_bound(tmp_path, capsys, estimator):
    """Nothing of this box crosses a constraint at 0.5 s or comes near a zero margin: the
    report, the terminal line and `meta.json` give the bound of level 0's N i.i.d.
    samples, `1 - 0.05^(1/N)` at 95 % (computed here), instead of "P = 0, c.o.v. inf"
    with the advice to raise max_levels."""
    import json

    from iblf_jax.cli import main
    from iblf_jax.config import parse_config, to_toml

    n = 30
    raw = small_raw(estimator=estimator, per_level=n, max_levels=2, final_samples=n)
    raw["search"]["threshold"] = 0.0
    src = tmp_path / "c.toml"
    src.write_text(to_toml(parse_config(raw)))
    out = tmp_path / "prob"
    assert main(["probability", str(src), "--out", str(out), "--quiet"]) == 0
    bound = 1 - 0.05 ** (1 / n)  # 0.095
    text = (out / "probability.md").read_text()
    assert "**no failure found**" in text and f"**P < {bound:.2g} at 95 %**" in text
    assert "raise probability.max_levels" not in text
    assert "c.o.v. **inf**" not in text and "about inf simulations" not in text
    assert json.loads((out / "meta.json").read_text())["upper_bound_95"] == pytest.approx(bound)
    line = capsys.readouterr().out
    assert "no failure found (2 levels" in line or "no failure found (1 level," in line
    assert f"P below {bound:.2g} at 95 %" in line and "c.o.v. inf" not in line


def test_one_level_is_one_level():
    from iblf_jax.probability.run import plural

    assert (plural(1, "level"), plural(0, "level"), plural(3, "level")) == (
        "1 level",
        "0 levels",
        "3 levels",
    )


# ---------------------------------------------------------------- formulas on their own


@pytest.mark.parametrize("k,n", [(5, 4), (-1, 4), (1, 0)])
def test_an_impossible_count_is_refused(k, n):
    for method in iv.METHODS:
        with pytest.raises(ValueError, match=r"must be an integer"):
            iv.interval(k, n, 0.95, method)


def test_cov_formulas_in_closed_form():
    """Au-Beck eq. 28 and the plain Monte Carlo c.o.v. and sample count, by hand."""
    from iblf_jax.probability.montecarlo import cov_of, samples_for_cov

    assert ss.level_cov(0.1, 1000, 2.0) == pytest.approx(math.sqrt(0.9 / 100 * 3.0), rel=1e-14)
    assert ss.level_cov(0.1, 1000, 0.0) == pytest.approx(math.sqrt(0.9 / 100), rel=1e-14)
    assert cov_of(1e-3, 10**5) == pytest.approx(math.sqrt(0.999 / 100), rel=1e-14)
    assert samples_for_cov(1e-3, 0.1) == pytest.approx(0.999 / (1e-3 * 0.01), rel=1e-14)
    assert samples_for_cov(1e-3, cov_of(1e-3, 12345)) == pytest.approx(12345, rel=1e-12)


def test_a_normal_input_is_scipys_truncated_normal():
    """`[probability.normal]`: the unit coordinate w maps to the truncated normal's
    w-quantile (scipy.stats.truncnorm), in the box's unit coordinates; uniform ones pass."""
    from iblf_jax.designs.vary import Range
    from iblf_jax.probability.run import input_map
    from iblf_jax.schema.probability import Normal, Probability
    from iblf_jax.search.box import Box

    box = Box.from_vary({"a": Range(-1.0, 3.0), "b": Range(0.0, 1.0)})
    to_box = input_map(box, Probability(normal={"a": Normal(mean=2.0, std=0.5)}))
    w = np.array([[0.0, 0.3], [0.1, 0.5], [0.5, 0.0], [0.9, 1.0], [1.0, 0.7]])
    lo, hi = (-1.0 - 2.0) / 0.5, (3.0 - 2.0) / 0.5
    a = stats.truncnorm.ppf(w[:, 0], lo, hi, loc=2.0, scale=0.5)
    got = to_box(w)
    np.testing.assert_allclose(got[:, 0], (a + 1.0) / 4.0, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got[:, 1], w[:, 1])


@pytest.mark.parametrize(("mean", "std"), [
    (-1.3, 0.1), (50.0, 1.0), (-50.0, 1.0), (1.3, 0.1), (-40.0, 1.0), (0.39, 1e-3),
    (0.0, 0.1), (0.5, 0.1), (-0.4, 0.01), (1e4, 1.0),
])  # fmt: skip
def test_a_normal_input_far_in_a_tail_is_its_truncated_law(mean, std):
    """A mean many standard deviations outside [-0.4, 0.4] (both CDF values rounding to 0
    or to 1): every quantile is scipy.stats.truncnorm's (tail-stable, log space), the
    samples lie at the end nearer the mean, and their mean is the truncated law's
    (scipy's, and far out the closed form of the exponential tail, `std^2 / distance`
    from the end)."""
    from iblf_jax.probability.inputs import truncated_normal_unit

    lo, hi = -0.4, 0.4
    a, b = (lo - mean) / std, (hi - mean) / std
    w = np.array([0.0, 1e-12, 1e-6, 0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 1 - 1e-6, 1.0])
    got = truncated_normal_unit(w, mean, std, lo, hi)
    ref = (stats.truncnorm.ppf(w, a, b) - a) / (b - a)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    assert np.all(np.diff(got) >= 0) and got[0] == 0.0 and got[-1] == 1.0
    # the law's mean from a fine grid of quantiles (midpoint rule in w) is scipy's
    grid = (np.arange(20000) + 0.5) / 20000
    x = lo + (hi - lo) * truncated_normal_unit(grid, mean, std, lo, hi)
    if abs(mean) < 100:  # (scipy's own mean is off by 3e-5 at 1e4 standard deviations)
        assert x.mean() == pytest.approx(stats.truncnorm.mean(a, b, loc=mean, scale=std),
                                         abs=1e-5)  # fmt: skip
    if abs(mean) > 1:  # far outside: an exponential tail of mean std^2 / distance at the end
        end = lo if mean < lo else hi
        assert x.mean() == pytest.approx(
            end + np.sign(-end) * std**2 / abs(mean - end),
            rel=0,
            abs=3 * std**4 / abs(mean - end) ** 3 + 1e-3 * std**2 / abs(mean - end),
        )  # and the grid's


def test_a_normal_input_that_is_numerically_a_point_mass_is_refused(tmp_path, capsys):
    from iblf_jax.cli import main
    from iblf_jax.config import parse_config, to_toml

    src = tmp_path / "c.toml"
    src.write_text(to_toml(parse_config(case1_raw())) + "\n[probability.normal]\n"
                   "x1_0 = { mean = -3e6, std = 1.0 }\n")  # fmt: skip
    assert main(["probability", str(src), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "probability.normal.x1_0" in err
    assert "numerically a point mass at -0.4" in err and not (tmp_path / "never").exists()


@pytest.mark.parametrize("max_levels", [1, 2])
def test_subset_stops_at_max_levels_with_the_threshold_as_its_last_level(max_levels):
    """`P = 3.4e-6` cannot be reached in 1 or 2 levels of 100 samples: the last level is
    still measured against the failure threshold, so the estimate is at most
    `p0^(max_levels - 1)` times the (here zero) fraction below it, not `p0^max_levels`."""
    r = ss.subset_simulation(linear(4.5, 3), 3, n=100, seed=0, max_levels=max_levels)
    assert len(r.levels) == max_levels and not r.converged
    assert r.levels[-1].threshold == 0.0
    assert r.estimate == 0.0 and len(r.failures) == 0
