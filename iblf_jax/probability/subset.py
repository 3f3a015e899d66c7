"""Subset simulation (Au and Beck 2001) of a small failure probability `P[g(x) <= c]`.

The input `x` is uniform on the unit cube `[0, 1]^d`; the method works in standard
normal space, `x = Phi(u)` componentwise with `u ~ N(0, I)`, so every point it ever
proposes lies in the closed cube (`Phi` maps the real line into `[0, 1]`). The failure
event `F = {g <= c}` is reached through intermediate events `F_1 ⊃ F_2 ⊃ ... ⊃ F`,
`F_j = {g <= b_j}`, each threshold `b_j` the `p0`-quantile of the previous level's
samples, so that `P(F) = p0^(m-1) P(F | F_{m-1})` (Au-Beck eq. 1-2).

- Level 0 is plain Monte Carlo: `N` i.i.d. samples.
- Level `j >= 1`: the `N_c = p0 N` samples below `b_j` seed `N_c` Markov chains of
  `N_s = N / N_c` states each (the seed is the first state), whose stationary law is
  the standard normal conditioned on `F_j`. One step of every chain is one batched call
  `g(points)`: the chains of a level advance together.
- The chain move is the componentwise (modified) Metropolis of Au-Beck sec. 3: each
  coordinate proposes `u_k + s eps`, `eps ~ N(0, 1)`, and keeps it with probability
  `min(1, phi(xi_k) / phi(u_k))`; the candidate is then kept only if `g <= b_j`
  (otherwise the chain repeats its state). Candidates that moved no coordinate are not
  simulated.
- `move = "acs"`: adaptive conditional sampling (Papaioannou, Betz, Zwirglmaier and
  Straub 2015, Algorithm 5). Each coordinate proposes `rho_k u_k + sigma_k eps`,
  `rho_k = sqrt(1 - sigma_k^2)`, a draw of the standard normal conditioned on `u_k`, so
  the candidate needs no Metropolis ratio and is kept when `g <= b_j`. The spread
  `sigma_k = min(1, lambda s_k)`, `s_k` the seeds' sample standard deviation in
  coordinate `k`, and the scale starts at `lambda = 0.6` each level and follows the
  acceptance of each batch step of the chains towards 0.44:
  `log lambda += (a_t - 0.44) / sqrt(t)` after step `t`.
- The c.o.v. of level `j` is `delta_j^2 = (1 - p_j) / (N p_j) (1 + gamma_j)` (Au-Beck
  eq. 28), `gamma_j = 2 sum_k (1 - k / N_s) rho_j(k)` from the chains' correlation of the
  indicator `1{g <= b_{j+1}}` (eq. 25-29; `gamma_0 = 0`), and the estimate's c.o.v. is
  `sqrt(sum_j delta_j^2)` (levels taken as uncorrelated, as Au-Beck do; the true value
  is somewhat larger when the levels are correlated).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import special

from iblf_jax.errors import IblfError

LimitState = Callable[[np.ndarray], np.ndarray]  # (m, d) unit points -> (m,) values


def to_unit(u: np.ndarray) -> np.ndarray:
    """Standard normal -> unit cube, `Phi` componentwise; always in `[0, 1]`."""
    return special.ndtr(u)


def values_at(g: LimitState, u: np.ndarray) -> np.ndarray:
    """`g` at the standard normal points `u` (mapped into the cube), float64, NaN as
    +inf (never a failure)."""
    v = np.asarray(g(to_unit(u)), dtype=np.float64).reshape(len(u))
    return np.where(np.isnan(v), np.inf, v)


@dataclass(frozen=True)
class Level:
    threshold: float  # b_j (the last level: the failure threshold c)
    probability: float  # p_j = P(F_j | F_{j-1}), the fraction of this level's samples below
    samples: int  # samples of this level (N)
    simulations: int  # new evaluations of g this level cost
    acceptance: float  # fraction of chain steps that moved (nan at level 0)
    gamma: float  # the chains' correlation factor (0 at level 0)
    cov: float  # delta_j


@dataclass(frozen=True)
class SubsetResult:
    estimate: float
    cov: float  # Au-Beck's c.o.v. of the estimate
    levels: tuple[Level, ...]
    simulations: int
    failures: np.ndarray  # (k, d) distinct unit points of the last level with g <= c
    failure_values: np.ndarray  # (k,) their values
    converged: bool  # False: max_levels was reached before b_j <= c
    settings: dict = field(default_factory=dict)


def correlation_factor(indicator: np.ndarray, p: float) -> float:
    """Au-Beck's `gamma` (eq. 27-29) of `indicator` `(N_s, N_c)`: chains in columns."""
    ns, nc = indicator.shape
    var = p * (1.0 - p)
    if ns < 2 or var <= 0:
        return 0.0
    x = indicator.astype(np.float64)
    gamma = 0.0
    for k in range(1, ns):
        r = np.sum(x[:-k] * x[k:]) / ((ns - k) * nc) - p * p  # R_j(k)
        gamma += 2.0 * (1.0 - k / ns) * r / var
    return float(gamma)


def level_cov(p: float, n: int, gamma: float) -> float:
    """`delta_j = sqrt((1 - p) / (n p) (1 + gamma))` (Au-Beck eq. 28)."""
    if p <= 0:
        return float("inf")
    return float(np.sqrt((1.0 - p) / (n * p) * (1.0 + gamma)))


def metropolis_proposal(u: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """Componentwise Metropolis in standard normal space (Au-Beck sec. 3, step 1)."""
    xi = u + std * rng.standard_normal(u.shape)
    log_ratio = 0.5 * (u * u - xi * xi)  # log phi(xi) - log phi(u)
    keep = np.log(rng.uniform(size=u.shape)) < log_ratio
    return np.where(keep, xi, u)


MOVES = ("metropolis", "acs")
ACS_START, ACS_TARGET = 0.6, 0.44  # Papaioannou et al. 2015: lambda_0 and a*


def conditional_proposal(u: np.ndarray, sigma: np.ndarray,
                         rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """`rho u + sigma eps` per coordinate (`rho = sqrt(1 - sigma^2)`, `sigma <= 1`): a
    draw from the standard normal conditioned on `u`, which leaves `N(0, I)` invariant."""
    return np.sqrt(1.0 - sigma * sigma) * u + sigma * rng.standard_normal(u.shape)


def acs_spread(seeds: np.ndarray) -> np.ndarray:
    """The seeds' sample standard deviation `s_k` per coordinate (one seed: 1)."""
    return seeds.std(axis=0, ddof=1) if len(seeds) > 1 else np.ones(seeds.shape[1])


def acs_sigma(spread: np.ndarray, scale: float) -> np.ndarray:
    """`min(1, lambda s_k)`: the conditional draw's spread per coordinate."""
    return np.minimum(1.0, scale * spread)


def _check(n: int, p0: float, std: float, max_levels: int) -> tuple[int, int]:
    if not 0 < p0 < 1:
        raise IblfError(f"p0 = {p0!r}: must be in (0, 1), e.g. 0.1")
    nc = round(p0 * n)
    if nc < 1 or nc * round(1 / p0) != n or not np.isclose(nc, p0 * n):
        raise IblfError(f"n = {n!r}: must be a multiple of 1 / p0 = {1 / p0:g} (p0 n chains)")
    if not std > 0:
        raise IblfError(f"proposal_std = {std!r}: must be > 0")
    if max_levels < 1:
        raise IblfError(f"max_levels = {max_levels!r}: must be >= 1")
    return nc, n // nc


def subset_simulation(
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
    progress: Callable[[Level], None] | None = None,
    save: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> SubsetResult:
    """Estimate `P[g(x) <= threshold]`, `x` uniform in `[0, 1]^dim` (see the module doc).

    `g` takes a batch `(m, dim)` of unit points and returns `(m,)` values (non-finite
    values count as +inf, never a failure). `progress` is called with each level.
    `save` is called with the run's state (numpy arrays and plain values) each time a
    level's samples are all evaluated; a run given that state as `resume` (same
    arguments) goes on from there and ends exactly as the uninterrupted run would.
    """
    nc, ns = _check(n, p0, proposal_std, max_levels)
    if move not in MOVES:
        raise IblfError(f"move = {move!r}: allowed values are {', '.join(MOVES)}")
    rng = np.random.default_rng(seed)
    if resume is None:
        u = rng.standard_normal((n, dim))
        y = values_at(g, u)
        sims, levels, product = n, [], 1.0
        chains = None  # (ns, nc) layout of the current level's samples (None: i.i.d.)
        acceptance, level_sims, first = float("nan"), n, 0
    else:
        rng.bit_generator.state = resume["rng"]
        u, y, sims, product = resume["u"], resume["y"], resume["sims"], resume["product"]
        levels = [Level(**lv) for lv in resume["levels"]]
        chains = True if resume["chains"] else None
        acceptance, level_sims, first = resume["acceptance"], resume["level_sims"], resume["j"]
    converged = False
    for j in range(first, max_levels):
        if save is not None:
            save({"j": j, "rng": rng.bit_generator.state, "u": u, "y": y, "sims": sims,
                  "product": product, "levels": [lv.__dict__ for lv in levels],
                  "chains": chains is not None, "acceptance": acceptance,
                  "level_sims": level_sims})  # fmt: skip
        order = np.argsort(y, kind="stable")
        b = 0.5 * (y[order[nc - 1]] + y[order[nc]]) if nc < n else y[order[-1]]
        last = b <= threshold or j == max_levels - 1
        b = threshold if b <= threshold else b
        below = y <= (threshold if last else b)
        p = float(below.mean())
        gamma = 0.0 if chains is None else correlation_factor(below.reshape(ns, nc), p)
        level = Level(float(b if not last else threshold), p, n, level_sims, acceptance, gamma,
                      level_cov(p, n, gamma))  # fmt: skip
        levels.append(level)
        if progress is not None:
            progress(level)
        product *= p
        if last:
            converged = bool(b <= threshold)  # a Python bool: meta.json writes it
            break
        # seeds: the nc samples below b, each the first state of its chain
        seeds = order[:nc]
        states_u = np.empty((ns, nc, dim))
        states_y = np.empty((ns, nc))
        states_u[0], states_y[0] = u[seeds], y[seeds]
        moved_count, level_sims = 0, 0
        scale = ACS_START  # aCS: the scale of this level's proposal, adapted step by step
        spread = acs_spread(states_u[0]) if move == "acs" else None  # once per level
        for t in range(1, ns):
            cur_u, cur_y = states_u[t - 1], states_y[t - 1]
            if move == "acs":
                cand = conditional_proposal(cur_u, acs_sigma(spread, scale), rng)
            else:
                cand = metropolis_proposal(cur_u, proposal_std, rng)
            moved = np.any(cand != cur_u, axis=1)
            new_u, new_y = cur_u.copy(), cur_y.copy()
            if moved.any():
                cy = values_at(g, cand[moved])
                level_sims += int(moved.sum())
                ok = cy <= b
                idx = np.flatnonzero(moved)[ok]
                new_u[idx], new_y[idx] = cand[idx], cy[ok]
                moved_count += int(ok.sum())
                if move == "acs":
                    scale *= float(np.exp((ok.sum() / nc - ACS_TARGET) / np.sqrt(t)))
            states_u[t], states_y[t] = new_u, new_y
        sims += level_sims
        acceptance = moved_count / (nc * (ns - 1)) if ns > 1 else float("nan")
        u, y = states_u.reshape(n, dim), states_y.reshape(n)
        chains = True
    fail = y <= threshold
    pts, first = np.unique(to_unit(u[fail]), axis=0, return_index=True)
    cov = float(np.sqrt(sum(lv.cov**2 for lv in levels)))
    settings = {"n": n, "p0": p0, "seed": seed, "proposal_std": proposal_std,
                "max_levels": max_levels, "threshold": threshold}  # fmt: skip
    if move != "metropolis":
        settings["move"] = move
    return SubsetResult(product, cov, tuple(levels), sims, pts, y[fail][first], converged,
                        settings)  # fmt: skip
