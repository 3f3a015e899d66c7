"""The estimators of `iblf probability` on analytic limit states, against the truth.

    python benchmarks/probability_analytic.py [--runs 100] [--per-level 1000] [--dim 7]
        [--final 1000]

`g(x) = beta - sum_k Phi^-1(x_k) / sqrt(d)` on the unit cube, `P = Phi(-beta)`, for
beta = 2, 3, 4.5 (`P` = 2.3e-2, 1.3e-3, 3.4e-6), and two opposite quadrant corners
(`u1 >= 1.9, u2 <= -1.9` or `u1 <= -2.2, u2 >= 2.2`, `P` = 1.0e-3). Per case: the mean
estimate over the runs relative to the truth, the c.o.v. over runs (the spread), the
mean stated c.o.v. (Au-Beck for subset), their ratio, and the mean simulations; plain
Monte Carlo's simulations for the same c.o.v. beside them. `subset` with `N = per-level`,
`p0 = 0.1` (componentwise Metropolis, and `acs`: adaptive conditional sampling); `ce`
with `N = per-level / 2` per level (elite fraction 0.1) and `final` samples for the estimate;
`subset-is` (acs) with `N = per-level / 2` and `final` importance samples. No rollout: a
few minutes.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy import special

from iblf_jax.probability.crossentropy import cross_entropy
from iblf_jax.probability.mixture import subset_importance
from iblf_jax.probability.montecarlo import samples_for_cov
from iblf_jax.probability.subset import subset_simulation


def cases(d: int):
    """`(label, g, P)`: the linear limit state at beta = 2, 3, 4.5, and two opposite
    quadrant corners of `(u1, u2)` (the shape of the Case 1 rare box's failures)."""
    for beta in (2.0, 3.0, 4.5):

        def g(x, beta=beta):
            return beta - special.ndtri(x).sum(axis=1) / np.sqrt(d)

        yield f"linear, beta {beta:g}", g, float(special.ndtr(-beta))
    b1, b2 = 1.9, 2.2

    def corners(x):
        u = special.ndtri(x)
        return np.minimum(b1 - np.minimum(u[:, 0], -u[:, 1]), b2 - np.minimum(-u[:, 0], u[:, 1]))

    yield "two corners", corners, float(special.ndtr(-b1) ** 2 + special.ndtr(-b2) ** 2)


def main() -> None:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--per-level", type=int, default=1000)
    ap.add_argument("--dim", type=int, default=7)
    ap.add_argument("--final", type=int, default=1000)
    args = ap.parse_args()
    d, n = args.dim, args.per_level
    print("| estimator | limit state | P | mean / P | c.o.v. over runs | stated c.o.v. | ratio | "
          "simulations | Monte Carlo for the same c.o.v. |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for label, g, truth in cases(d):
        estimators = {
            "subset": lambda seed, g=g: subset_simulation(g, d, n=n, seed=seed),
            "subset, acs": lambda seed, g=g: subset_simulation(g, d, n=n, seed=seed, move="acs"),
            "ce": lambda seed, g=g: cross_entropy(g, d, n=n // 2, final=args.final, seed=seed),
            "subset-is, acs": lambda seed, g=g: subset_importance(
                g, d, n=n // 2, final=args.final, seed=seed, move="acs"),
        }  # fmt: skip
        for name, run in estimators.items():
            runs = [run(s) for s in range(args.runs)]
            est = np.array([r.estimate for r in runs])
            spread = est.std(ddof=1) / est.mean()
            stated = float(np.mean([r.cov for r in runs]))
            sims = float(np.mean([r.simulations for r in runs]))
            print(f"| {name} | {label} | {truth:.3g} | {est.mean() / truth:.3f} | "
                  f"{spread:.3f} | {stated:.3f} | {spread / stated:.2f} | {sims:.0f} | "
                  f"{samples_for_cov(truth, spread):.3g} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
