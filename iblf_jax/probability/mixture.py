"""Subset simulation, then importance sampling from a Gaussian mixture fitted to its failures.

A two-stage estimate of `P[g(x) <= c]`, `x` uniform on `[0, 1]^d`, in standard normal
space (`x = Phi(u)`, `u ~ phi = N(0, I)`) as `subset` and `ce`:

1. **Find the failure region.** `subset_simulation` runs to the threshold. The distinct
   failure samples of its last level are states of Markov chains whose stationary law
   is `phi` conditioned on failure, the optimal importance-sampling density (Au and Beck
   1999 build their importance sampling on such samples).
2. **Fit a density to them.** A mixture of at most `MAX_COMPONENTS` diagonal Gaussians,
   fitted by EM, the number of components chosen by BIC (at least `2 d + 1` samples per
   component). Each component's variances are shrunk towards the input law's, with
   `PRIOR` pseudo-samples of variance 1, and widened by `INFLATE` (a proposal with
   lighter tails than the failure law makes the weights heavy-tailed). Mixed with the
   input law, it is the proposal `q = a phi + (1 - a) sum_k w_k N(m_k, diag(v_k))`,
   `a = defensive`.
3. **Estimate.** `final` fresh points of `q` give `P = mean(1{g <= c} phi / q)`, with the
   plain sample c.o.v. of those i.i.d. terms.

Why a mixture, not one Gaussian (`ce`, or `experiments/probability/is_check.py`): on the
paper's Case 1 rare box the failures sit in two opposite corners of the initial states.
One diagonal Gaussian that spans both spans the other two corners as well and wastes
most of its draws there; a mixture gives each corner its own component. `ce` cannot
use one, because its early levels follow one corner and lose the other
(docs/studies/probability.md); subset's chains keep both.

The constants were chosen on closed-form limit states (`tests/test_probability.py`):
without the shrinkage the components fitted to a few samples in 7 dimensions get
variances below 1 in the coordinates failure does not depend on, and on two opposite
quadrant corners (`P = 1.0e-3`) the mean of 40 runs fell to 0.87 of the truth with a
spread above the stated c.o.v.; with `PRIOR = 10` and `INFLATE = 1.3` it is 0.99 with
the spread at the stated c.o.v.

The estimate is unbiased whatever the subset stage found: the proposal is fixed before
its sample is drawn, and the defensive share keeps every point of the cube at a positive
density, with a weight `phi / q` of at most `1 / a`. A failure region subset missed is
reached only through that share, so a run's estimate is then low and its c.o.v.
optimistic, as `ce`'s: the report states subset's own estimate beside it for that reason.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import special

from iblf_jax.errors import IblfError
from iblf_jax.probability.crossentropy import importance_estimate
from iblf_jax.probability.subset import (
    Level,
    LimitState,
    SubsetResult,
    subset_simulation,
    to_unit,
    values_at,
)

LOG_2PI = math.log(2 * math.pi)
MAX_COMPONENTS = 4
PRIOR = 10.0  # pseudo-samples of variance 1 (the input law's) in every component's variances
INFLATE = 1.3  # the fitted standard deviations are widened by this factor
EM_STEPS, EM_TOL, RIDGE = 500, 1e-9, 1e-6
EDGE = 1e-12  # unit points are clipped to [EDGE, 1 - EDGE] before the normal quantile


def _log_components(u: np.ndarray, means: np.ndarray, var: np.ndarray) -> np.ndarray:
    """`log N(u_i; m_k, diag(v_k))`, `(n, K)`."""
    r = u[:, None, :] - means[None]
    return -0.5 * (np.sum(r * r / var[None], axis=2) + np.sum(np.log(var), axis=1)[None]
                   + u.shape[1] * LOG_2PI)  # fmt: skip


@dataclass(frozen=True)
class MixtureProposal:
    """`a N(0, I) + (1 - a) sum_k w_k N(m_k, diag(v_k))`, in standard normal space."""

    weights: np.ndarray  # (K,); K = 0: the input law alone
    means: np.ndarray  # (K, d)
    var: np.ndarray  # (K, d)
    defensive: float  # a

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        z = rng.standard_normal((n, self.means.shape[1]))
        if len(self.weights) == 0:
            return z
        nominal = rng.uniform(size=n) < self.defensive
        k = rng.choice(len(self.weights), size=n, p=self.weights)
        return np.where(nominal[:, None], z, self.means[k] + z * np.sqrt(self.var[k]))

    def log_weight(self, u: np.ndarray) -> np.ndarray:
        """`log(phi(u) / q(u))`, the log likelihood ratio of the input law to the proposal."""
        if len(self.weights) == 0:
            return np.zeros(len(u))
        log_phi = -0.5 * (np.sum(u * u, axis=1) + u.shape[1] * LOG_2PI)
        log_g = special.logsumexp(_log_components(u, self.means, self.var)
                                  + np.log(self.weights)[None], axis=1)  # fmt: skip
        a, b = math.log(self.defensive), math.log1p(-self.defensive)
        return log_phi - np.logaddexp(a + log_phi, b + log_g)


def em(u: np.ndarray, k: int, rng: np.random.Generator):
    """`(weights, means, var, log likelihood)` of a `k`-component diagonal Gaussian mixture
    fitted to `u` by EM, started from k-means++ seeds."""
    n = len(u)
    idx = [int(rng.integers(n))]
    for _ in range(1, k):
        d2 = np.min(np.sum((u[:, None, :] - u[idx][None]) ** 2, axis=2), axis=1)
        idx.append(int(rng.choice(n, p=d2 / d2.sum())) if d2.sum() > 0 else int(rng.integers(n)))
    means, var = u[idx].copy(), np.tile(u.var(axis=0) + RIDGE, (k, 1))
    weights, old = np.full(k, 1.0 / k), -math.inf
    for _ in range(EM_STEPS):
        lc = _log_components(u, means, var) + np.log(weights)[None]
        ll = special.logsumexp(lc, axis=1)
        r = np.exp(lc - ll[:, None])
        nk = r.sum(axis=0) + 1e-300
        weights, means = nk / n, (r.T @ u) / nk[:, None]
        var = np.maximum((r.T @ (u * u)) / nk[:, None] - means**2, 0.0) + RIDGE
        total = float(ll.sum())
        if total - old <= EM_TOL * abs(total):
            break
        old = total
    return weights, means, var, total


def mixture_fit(unit_points: np.ndarray, defensive: float,
                rng: np.random.Generator) -> MixtureProposal:  # fmt: skip
    """The proposal of the module doc, fitted to distinct unit points (the failures)."""
    d = unit_points.shape[1]
    u = special.ndtri(np.clip(unit_points, EDGE, 1.0 - EDGE))
    n = len(u)
    if n == 0:
        return MixtureProposal(np.zeros(0), np.zeros((0, d)), np.zeros((0, d)), defensive)
    best = None
    for k in range(1, MAX_COMPONENTS + 1):
        if k > 1 and n < k * (2 * d + 1):
            break
        w, m, v, ll = em(u, k, rng)
        bic = -2.0 * ll + (k * 2 * d + k - 1) * math.log(n)
        if best is None or bic < best[0]:
            best = (bic, w, m, v)
    _, w, m, v = best
    nk = (w * n)[:, None]
    v = (nk * v + PRIOR) / (nk + PRIOR) * INFLATE**2  # shrunk towards 1, then widened
    return MixtureProposal(w, m, v, defensive)


@dataclass(frozen=True)
class MixtureResult:
    estimate: float  # the importance-sampling estimate
    cov: float  # its sample c.o.v.
    levels: tuple[Level, ...]  # subset's levels, then the estimate stage
    simulations: int  # both stages
    failures: np.ndarray  # (k, d) distinct unit points with g <= c, both stages
    failure_values: np.ndarray  # (k,)
    converged: bool  # False: the subset stage stopped at max_levels above the threshold
    effective_samples: float  # Kish's effective sample size of the estimate's failure weights
    subset: SubsetResult  # the first stage, with its own (Au-Beck) estimate and c.o.v.
    proposal: MixtureProposal  # fitted to the subset stage's failures
    settings: dict = field(default_factory=dict)


def _check(final: int, defensive: float) -> None:
    if final < 2:
        raise IblfError(f"final = {final!r}: must be >= 2")
    if not 0 < defensive < 1:
        raise IblfError(f"defensive = {defensive!r}: must be in (0, 1), e.g. 0.1 (it bounds "
                        "every weight by 1 / defensive)")  # fmt: skip


def _subset_of(state: dict) -> SubsetResult:
    levels = tuple(Level(**lv) for lv in state["levels"])
    return SubsetResult(float(state["estimate"]), float(state["cov"]), levels,
                        int(state["sims"]), state["fail_u"], state["fail_y"],
                        bool(state["converged"]), dict(state["settings"]))  # fmt: skip


def subset_importance(
    g: LimitState,
    dim: int,
    *,
    threshold: float = 0.0,
    n: int = 1000,
    p0: float = 0.1,
    seed: int = 0,
    proposal_std: float = 1.0,
    max_levels: int = 16,
    move: str = "metropolis",
    final: int = 1000,
    defensive: float = 0.1,
    progress: Callable[[Level], None] | None = None,
    save: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> MixtureResult:
    """Estimate `P[g(x) <= threshold]`, `x` uniform in `[0, 1]^dim` (see the module doc).

    The subset stage takes `n`, `p0`, `seed`, `proposal_std`, `max_levels` and `move` as
    `subset_simulation` does; `final` points of the fitted proposal give the estimate.
    `save` is called with the run's state before each subset level and before the
    estimate stage; a run given that state as `resume` (same arguments) ends exactly as
    the uninterrupted run would.
    """
    _check(final, defensive)
    if resume is not None and resume.get("stage") == "estimate":
        sub = _subset_of(resume)
    else:
        inner = None if resume is None else {k: v for k, v in resume.items() if k != "stage"}
        sub = subset_simulation(
            g, dim, threshold=threshold, n=n, p0=p0, seed=seed, proposal_std=proposal_std,
            max_levels=max_levels, move=move, progress=progress, resume=inner,
            save=None if save is None else (lambda st: save({**st, "stage": "subset"})),
        )  # fmt: skip
        if save is not None:
            save({"stage": "estimate", "levels": [lv.__dict__ for lv in sub.levels],
                  "estimate": sub.estimate, "cov": sub.cov, "sims": sub.simulations,
                  "fail_u": sub.failures, "fail_y": sub.failure_values,
                  "converged": sub.converged, "settings": sub.settings})  # fmt: skip
    rng = np.random.default_rng([seed, 1])  # the estimate's own stream, apart from subset's
    q = mixture_fit(sub.failures, defensive, rng)
    u = q.sample(final, rng)
    y = values_at(g, u)
    fail = y <= threshold
    p, cov, ess = importance_estimate(fail, q.log_weight(u))
    stage = Level(threshold, float(fail.mean()), final, final, float("nan"), float("nan"), cov)
    if progress is not None:
        progress(stage)
    pts, idx = np.unique(np.concatenate([sub.failures, to_unit(u[fail])]), axis=0,
                         return_index=True)  # fmt: skip
    values = np.concatenate([sub.failure_values, y[fail]])[idx]
    settings = {**sub.settings, "final": final, "defensive": defensive}
    return MixtureResult(p, cov, (*sub.levels, stage), sub.simulations + final, pts, values,
                         sub.converged, ess, sub, q, settings)  # fmt: skip
