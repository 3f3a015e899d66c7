"""Cross-entropy importance sampling of a small failure probability `P[g(x) <= c]`.

The input `x` is uniform on the unit cube `[0, 1]^d`; as in `subset`, the method works in
standard normal space, `x = Phi(u)` componentwise with `u ~ phi = N(0, I)`, so every
point it asks for lies in the closed cube.

The multilevel cross-entropy method (Rubinstein 1999; Kurtz and Song 2013 for
reliability) fits a Gaussian proposal `N(mu, C)`, `C` diagonal, to the failure region in
levels, then estimates `P` by importance sampling from it:

- Level `j` draws `N` points from the proposal `q_j`, evaluates `g` on all of them (one
  batched call), and sets its threshold `b_j` to the `rho`-quantile of the values, or
  `c` once the quantile is at or below `c`.
- The points with `g <= b_j` (the elite) refit the proposal (mean and per-coordinate variances) by
  weighted maximum likelihood, weights `phi(u) / q_j(u)`: the Gaussian closest in cross-entropy
  (Kullback-Leibler) to `phi` conditioned on `g <= b_j`.
- When a level reaches `b_j = c`, its failure points fit the final proposal, and a
  fresh sample of `final` points from it gives the estimate
  `P = mean(1{g <= c} phi / q)`, with c.o.v. `std(1{g <= c} phi / q) / (sqrt(final) P)`.
  The final proposal is fixed before its sample is drawn, so the estimate is unbiased
  and its c.o.v. is the plain sample c.o.v. of i.i.d. terms.

Every proposal is a defensive mixture `q = a phi + (1 - a) N(mu, C)` (Hesterberg 1995),
`a = defensive`: a weight `phi / q` is at most `1 / a`, and every point of the cube
keeps a positive density, so the estimate stays unbiased whatever the fit.

**Its limit: failure regions one Gaussian cannot span.** Two regions opposite each other
along one direction it spans with a wide variance (the two-region test); otherwise it
follows the region that dominates the early levels, and a region it has lost is reached
only through the defensive share, so the estimate is low and its stated c.o.v.
optimistic. On the paper's Case 1 rare box,
whose failures sit in two corners of the initial states, it found one corner and
estimated 4.2e-4 (stated c.o.v. 0.17) against 8.9e-4 by brute force (docs/design.md §6.5;
a mixture of two or three Gaussians fitted by EM at each level lost the second corner
too). `subset` has no such limit; use `ce` where the failure region is known to be one,
and check it against `subset` before quoting it.

A run that does not reach `c` in `max_levels` levels still gives an unbiased estimate
from its last proposal, marked not converged.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from iblf_jax.errors import IblfError
from iblf_jax.probability.subset import Level, LimitState, to_unit, values_at

RIDGE = 1e-9  # added to every fitted variance (a degenerate elite set)
LOG_2PI = math.log(2 * math.pi)


@dataclass(frozen=True)
class Proposal:
    """`a N(0, I) + (1 - a) N(mean, diag(var))` in standard normal space."""

    mean: np.ndarray  # (d,)
    var: np.ndarray  # (d,)
    defensive: float  # a

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        nominal = rng.uniform(size=n) < self.defensive
        z = rng.standard_normal((n, len(self.mean)))
        return np.where(nominal[:, None], z, self.mean + z * np.sqrt(self.var))

    def log_weight(self, u: np.ndarray) -> np.ndarray:
        """`log(phi(u) / q(u))`, the log likelihood ratio of the input law to the proposal."""
        d = u.shape[1]
        log_phi = -0.5 * (np.sum(u * u, axis=1) + d * LOG_2PI)
        r = u - self.mean
        log_g = -0.5 * (np.sum(r * r / self.var, axis=1) + np.sum(np.log(self.var)) + d * LOG_2PI)
        if self.defensive <= 0.0:
            return log_phi - log_g
        a, b = math.log(self.defensive), math.log1p(-self.defensive)
        return log_phi - np.logaddexp(a + log_phi, b + log_g)


def nominal(dim: int, defensive: float) -> Proposal:
    return Proposal(np.zeros(dim), np.ones(dim), defensive)


def fit(u: np.ndarray, log_w: np.ndarray, defensive: float) -> Proposal:
    """The cross-entropy update: the diagonal Gaussian of weighted maximum likelihood (the
    weighted mean and per-coordinate variances) of the points `u`, log weights `log_w`.

    Diagonal, not full: a full covariance fitted to the few hundred elite points of a
    level degenerates in 7 dimensions (a handful of points carry the weight and the
    variances collapse; on the linear limit state at `P = 1.3e-3` the estimate was off by
    orders of magnitude). Nor a mean shift alone (covariance `I`): it lost one of the two
    half-planes of the two-region case.
    """
    w = np.exp(log_w - log_w.max())
    w = w / w.sum()
    mean = w @ u
    r = u - mean
    return Proposal(mean, w @ (r * r) + RIDGE, defensive)


def importance_estimate(fail: np.ndarray, log_weight: np.ndarray) -> tuple[float, float, float]:
    """`(P, c.o.v., effective failure samples)` of i.i.d. draws of a fixed proposal:
    `P = mean(1{fail} phi / q)`, its sample c.o.v., and Kish's effective sample size of
    the failures' weights (`ce` and `subset-is` share it)."""
    terms = np.where(fail, np.exp(log_weight), 0.0)
    p = float(terms.mean())
    cov = float(terms.std(ddof=1) / (math.sqrt(len(terms)) * p)) if p > 0 else math.inf
    w = terms[fail]
    ess = float(w.sum() ** 2 / np.sum(w * w)) if len(w) else 0.0
    return p, cov, ess


@dataclass(frozen=True)
class CrossEntropyResult:
    estimate: float
    cov: float  # the sample c.o.v. of the final importance-sampling estimate
    levels: tuple[Level, ...]  # the fitting levels, then the estimate stage
    simulations: int
    failures: np.ndarray  # (k, d) distinct unit points with g <= c that the run found
    failure_values: np.ndarray  # (k,) their values
    converged: bool  # False: max_levels was reached before a level's quantile reached c
    effective_samples: float  # Kish's effective sample size of the final failure weights
    proposal: Proposal  # the final proposal, in standard normal space
    settings: dict = field(default_factory=dict)


def _check(n: int, rho: float, final: int, defensive: float, max_levels: int) -> int:
    if not 0 < rho < 1:
        raise IblfError(f"rho = {rho!r}: must be in (0, 1), e.g. 0.1")
    elite = math.ceil(rho * n)
    if n < 2 or elite < 2:
        raise IblfError(f"n = {n!r}: rho n = {rho * n:g} elite points; at least 2 are needed")
    if final < 2:
        raise IblfError(f"final = {final!r}: must be >= 2")
    if not 0 <= defensive < 1:
        raise IblfError(f"defensive = {defensive!r}: must be in [0, 1)")
    if max_levels < 1:
        raise IblfError(f"max_levels = {max_levels!r}: must be >= 1")
    return elite


def cross_entropy(
    g: LimitState,
    dim: int,
    *,
    threshold: float = 0.0,
    n: int = 1000,
    rho: float = 0.1,
    final: int = 1000,
    defensive: float = 0.1,
    seed: int = 0,
    max_levels: int = 16,
    progress: Callable[[Level], None] | None = None,
    save: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> CrossEntropyResult:
    """Estimate `P[g(x) <= threshold]`, `x` uniform in `[0, 1]^dim` (see the module doc).

    `g` takes a batch `(m, dim)` of unit points and returns `(m,)` values (NaN counts as
    +inf, never a failure). `progress` is called with each level and the estimate stage.
    `save` is called with the run's state (numpy arrays and plain values) before each
    level and before the estimate stage; a run given that state as `resume` (same
    arguments) goes on from there and ends exactly as the uninterrupted run would.
    """
    elite = _check(n, rho, final, defensive, max_levels)
    rng = np.random.default_rng(seed)

    def state(j):
        return {"j": j, "rng": rng.bit_generator.state, "mean": q.mean, "var": q.var,
                "levels": [lv.__dict__ for lv in levels], "converged": converged,
                "found_u": np.concatenate(found_u), "found_y": np.concatenate(found_y)}  # fmt: skip

    def draw(m):
        """`m` points of the proposal and their values; the failures among them kept."""
        u = q.sample(m, rng)
        y = values_at(g, u)
        fail = y <= threshold
        found_u.append(u[fail])
        found_y.append(y[fail])
        return u, y, fail

    q = nominal(dim, defensive)
    levels, converged, start = [], False, 0
    found_u, found_y = [np.zeros((0, dim))], [np.zeros(0)]
    if resume is not None:
        rng.bit_generator.state = resume["rng"]
        q = Proposal(resume["mean"], resume["var"], defensive)
        levels = [Level(**lv) for lv in resume["levels"]]
        converged, start = resume["converged"], resume["j"]
        found_u, found_y = [resume["found_u"]], [resume["found_y"]]
    for j in range(start, max_levels):
        if save is not None:
            save(state(j))
        u, y, _ = draw(n)
        b = float(np.sort(y, kind="stable")[elite - 1])
        converged = b <= threshold
        b = threshold if converged else b
        keep = y <= b
        level = Level(b, float(keep.mean()), n, n, float("nan"), float("nan"), float("nan"))
        levels.append(level)
        if progress is not None:
            progress(level)
        if not np.isfinite(b):
            break  # every value non-finite: nothing to fit; the estimate says so
        q = fit(u[keep], q.log_weight(u[keep]), defensive)
        if converged or j == max_levels - 1:
            break
    if save is not None and start < max_levels:
        save(state(max_levels))  # the estimate stage
    u, _, fail = draw(final)
    p, cov, ess = importance_estimate(fail, q.log_weight(u))
    levels.append(Level(threshold, float(fail.mean()), final, final, float("nan"),
                        float("nan"), cov))  # fmt: skip
    if progress is not None:
        progress(levels[-1])
    pts, idx = np.unique(to_unit(np.concatenate(found_u)), axis=0, return_index=True)
    values = np.concatenate(found_y)[idx]
    sims = sum(lv.simulations for lv in levels)
    settings = {"n": n, "rho": rho, "final": final, "defensive": defensive, "seed": seed,
                "max_levels": max_levels, "threshold": threshold}  # fmt: skip
    return CrossEntropyResult(p, cov, tuple(levels), sims, pts, values, bool(converged), ess,
                              q, settings)  # fmt: skip
