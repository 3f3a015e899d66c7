"""The default estimator of `iblf probability` against the former one, on exact probabilities.

    python benchmarks/probability_default.py [--runs 20] [--dim 7]

Limit states on the unit cube in `dim` dimensions, in standard normal space `u = Phi^-1(x)`:
one coordinate, `u1 >= Phi^-1(1 - P)`, at `P` = 1e-3 and 1e-5; and a curved corner of two
coordinates, `(u1 + u2) / sqrt 2 + kappa ((u1 - u2) / sqrt 2)^2 >= beta` (`kappa = 0.2`),
whose `P = int phi(t) Phi(kappa t^2 - beta) dt` is computed by quadrature and `beta` set
so that `P = 1e-4`. Per case and estimator, over `runs` seeds: the mean estimate over the
truth, the spread over runs, the mean stated c.o.v., the mean simulations, and the
runs whose estimate lies within 2 stated c.o.v. of the truth.

The estimators: the default (`subset-is`, `move = "acs"`, `N = 1000`, 3000 importance
samples) and the former default (`subset`, componentwise Metropolis, `N = 1000`), each
with `p0 = 0.1`. No rollout: a few minutes.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy import integrate, optimize, special

from iblf_jax.probability.mixture import subset_importance
from iblf_jax.probability.subset import subset_simulation

KAPPA = 0.2


def curved_probability(beta: float) -> float:
    f = lambda t: np.exp(-0.5 * t * t) / np.sqrt(2 * np.pi) * special.ndtr(KAPPA * t * t - beta)  # noqa: E731
    return integrate.quad(f, -np.inf, np.inf, epsabs=0, epsrel=1e-12)[0]


def cases():
    for p in (1e-3, 1e-5):
        b = -special.ndtri(p)
        yield f"one coordinate, P = {p:g}", (lambda x, b=b: b - special.ndtri(x[:, 0])), p
    beta = optimize.brentq(lambda b: np.log(curved_probability(b)) - np.log(1e-4), 2.0, 6.0)

    def curved(x):
        u = special.ndtri(x[:, :2])
        s, t = (u[:, 0] + u[:, 1]) / np.sqrt(2), (u[:, 0] - u[:, 1]) / np.sqrt(2)
        return beta - s - KAPPA * t * t

    yield "curved corner of two, P = 1e-4", curved, curved_probability(beta)


ESTIMATORS = {
    "subset-is, acs, N = 1000, 3000 (default)": lambda g, d, s: subset_importance(
        g, d, n=1000, seed=s, move="acs", final=3000),
    "subset, metropolis, N = 1000 (former default)": lambda g, d, s: subset_simulation(
        g, d, n=1000, seed=s),
}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--dim", type=int, default=7)
    args = ap.parse_args()
    print("| limit state | estimator | mean / P | c.o.v. over runs | stated c.o.v. | "
          "simulations | within 2 stated c.o.v. |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for label, g, truth in cases():
        for name, run in ESTIMATORS.items():
            res = [run(g, args.dim, s) for s in range(args.runs)]
            est = np.array([r.estimate for r in res])
            cov = np.array([r.cov for r in res])
            sims = np.mean([r.simulations for r in res])
            inside = int(np.sum(np.abs(est / truth - 1) <= 2 * cov))
            print(f"| {label} | {name} | {est.mean() / truth:.3f} | "
                  f"{est.std(ddof=1) / truth:.3f} | {cov.min():.3f}-{cov.max():.3f} | "
                  f"{sims:.0f} | {inside} of {args.runs} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
