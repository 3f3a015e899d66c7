"""OpenTURNS beside `iblf probability`, same event: `SubsetSampling` beside our `subset`
(with its `move`) or `subset-is`, `StandardSpaceCrossEntropyImportanceSampling` beside our
`ce` (`[probability] estimator`).

    python benchmarks/probability_peer.py CONFIG [--set NAME=VALUE ...] [--runs R]
        [--out DIR] [--analytic BETA]

For each run `r` (seeds `seed + r`), our `subset` and OpenTURNS's `SubsetSampling`
(Au-Beck's method as OpenTURNS implements it) estimate the same failure probability
with the same `per_level` samples, `p0` and failure event: the input is uniform on the
unit cube of the config's `[sweep.vary]` box (OpenTURNS maps it to standard normal space
itself), and the model is our batched rollout (`iblf_jax.probability.run.limit_state`,
the config's `[search]` objective), which OpenTURNS calls on whole blocks of `batch`
points (`setBlockSize`). Each row: estimator, run, estimate, its stated c.o.v., the
simulations it ran and its wall time. For `ce`, both fit a diagonal Gaussian in standard
normal space with the elite fraction `p0` and `per_level` samples per level; OpenTURNS
estimates from its last level's samples, ours from a fresh `final_samples` sample of a
defensive mixture (see `iblf_jax/probability/crossentropy.py`). The last rows, per
estimator, the mean, the spread over runs and the mean simulations. `--analytic BETA`
replaces the rollout by `g(x) = BETA - sum Phi^-1(x_k) / sqrt(d)` (`P = Phi(-BETA)`), a
check of the wrapper that takes seconds. Needs `pip install -e '.[bench]'` (openturns).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd


def openturns_subset(g, dim: int, n: int, p0: float, threshold: float, seed: int, block: int,
                     proposal: float = 2.0):  # fmt: skip
    """OpenTURNS's SubsetSampling of `P[g(x) <= threshold]`, `x` uniform in `[0, 1]^dim`."""
    import openturns as ot

    ot.RandomGenerator.SetSeed(seed)
    model = ot.PythonFunction(dim, 1, func_sample=lambda xs: np.asarray(g(np.array(xs)))[:, None])
    inputs = ot.RandomVector(ot.JointDistribution([ot.Uniform(0.0, 1.0)] * dim))
    event = ot.ThresholdEvent(ot.CompositeRandomVector(model, inputs), ot.LessOrEqual(),
                              threshold)  # fmt: skip
    algo = ot.SubsetSampling(event, proposal, p0)
    algo.setBlockSize(block)
    algo.setMaximumOuterSampling(n // block)
    algo.run()
    r = algo.getResult()
    return float(r.getProbabilityEstimate()), float(r.getCoefficientOfVariation()), algo


def openturns_ce(g, dim: int, n: int, rho: float, threshold: float, seed: int, block: int):
    """OpenTURNS's standard-space cross-entropy importance sampling of the same event."""
    import openturns as ot

    ot.RandomGenerator.SetSeed(seed)
    model = ot.PythonFunction(dim, 1, func_sample=lambda xs: np.asarray(g(np.array(xs)))[:, None])
    inputs = ot.RandomVector(ot.JointDistribution([ot.Uniform(0.0, 1.0)] * dim))
    event = ot.ThresholdEvent(ot.CompositeRandomVector(model, inputs), ot.LessOrEqual(),
                              threshold)  # fmt: skip
    algo = ot.StandardSpaceCrossEntropyImportanceSampling(event, rho)
    algo.setBlockSize(block)
    algo.setMaximumOuterSampling(n // block)
    algo.run()
    r = algo.getResult()
    return float(r.getProbabilityEstimate()), float(r.getCoefficientOfVariation()), algo


def main(argv: list[str] | None = None) -> int:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", help="folder for table.md and table.parquet")
    ap.add_argument("--analytic", type=float, help="beta of the analytic linear check")
    ap.add_argument("--only", choices=("iblf", "openturns"), help="run one estimator only")
    args = ap.parse_args(argv)

    from iblf_jax.config import load_config
    from iblf_jax.probability.crossentropy import cross_entropy
    from iblf_jax.probability.mixture import subset_importance
    from iblf_jax.probability.run import failure_event, limit_state
    from iblf_jax.probability.subset import subset_simulation
    from iblf_jax.schema.probability import Probability

    try:
        cfg = load_config(args.config, args.overrides)
        lim = limit_state(cfg)
        _, target, _ = failure_event(cfg)
    except ValueError as err:
        print(f"probability_peer: error: {err}", file=sys.stderr)
        return 2
    s = cfg.probability or Probability()
    dim = lim.ev.box.dim
    if args.analytic is not None:
        from scipy import special

        beta = args.analytic
        target = 0.0

        class Counted:
            simulations = 0

            def __call__(self, x):
                self.simulations += len(x)
                return beta - special.ndtri(x).sum(axis=1) / np.sqrt(dim)

        lim = Counted()
    rows = []
    for r in range(args.runs):
        seed = s.seed + r
        names = {"ce": ("iblf ce", "openturns CrossEntropy"),
                 "subset-is": ("iblf subset-is", "openturns SubsetSampling")}.get(
            s.estimator, ("iblf subset", "openturns SubsetSampling"))  # fmt: skip
        for name in names:
            if args.only and not name.startswith(args.only):
                continue
            before, t0 = lim.simulations, time.perf_counter()
            if name == "iblf subset":
                res = subset_simulation(lim, dim, threshold=target, n=s.per_level, p0=s.p0,
                                        seed=seed, proposal_std=s.proposal_std,
                                        max_levels=s.max_levels, move=s.move)  # fmt: skip
                est, cov, levels = res.estimate, res.cov, len(res.levels)
            elif name == "iblf subset-is":
                res = subset_importance(lim, dim, threshold=target, n=s.per_level, p0=s.p0,
                                        seed=seed, proposal_std=s.proposal_std,
                                        max_levels=s.max_levels, move=s.move,
                                        final=s.final_samples,
                                        defensive=s.defensive)  # fmt: skip
                est, cov, levels = res.estimate, res.cov, len(res.levels) - 1
            elif name == "iblf ce":
                res = cross_entropy(lim, dim, threshold=target, n=s.per_level, rho=s.p0,
                                    final=s.final_samples, defensive=s.defensive, seed=seed,
                                    max_levels=s.max_levels)  # fmt: skip
                est, cov, levels = res.estimate, res.cov, len(res.levels) - 1
            elif name == "openturns CrossEntropy":
                est, cov, algo = openturns_ce(lim, dim, s.per_level, s.p0, target, seed,
                                              min(s.batch, s.per_level))  # fmt: skip
                levels = int(algo.getStepsNumber())
            else:
                est, cov, algo = openturns_subset(lim, dim, s.per_level, s.p0, target, seed,
                                                  min(s.batch, s.per_level))  # fmt: skip
                levels = int(algo.getStepsNumber())
            row = {"estimator": name, "run": r, "estimate": est, "cov": cov, "levels": levels,
                   "simulations": lim.simulations - before,
                   "wall_s": time.perf_counter() - t0}  # fmt: skip
            rows.append(row)
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in row.items()), flush=True)  # fmt: skip
    tab = pd.DataFrame(rows)
    agg = tab.groupby("estimator", sort=False).agg(
        runs=("run", "size"), mean=("estimate", "mean"), spread=("estimate", "std"),
        stated_cov=("cov", "mean"), simulations=("simulations", "mean"),
        wall_s=("wall_s", "mean"))  # fmt: skip
    agg["spread_cov"] = agg["spread"] / agg["mean"]
    md = ["| estimator | run | estimate | c.o.v. (stated) | levels | simulations | wall s |",
          "|---|---|---|---|---|---|---|"]  # fmt: skip
    md += [f"| {x.estimator} | {x.run} | {x.estimate:.3g} | {x.cov:.3g} | {x.levels} | "
           f"{x.simulations} | {x.wall_s:.0f} |" for x in tab.itertuples()]  # fmt: skip
    md += ["", "| estimator | runs | mean | c.o.v. over runs | stated c.o.v., mean | "
           "simulations, mean |", "|---|---|---|---|---|---|"]  # fmt: skip
    md += [f"| {k} | {int(a.runs)} | {a['mean']:.3g} | {a.spread_cov:.3g} | {a.stated_cov:.3g} | "
           f"{a.simulations:.0f} |" for k, a in agg.iterrows()]  # fmt: skip
    text = "\n".join(md) + "\n"
    print(text)
    if args.out:
        from iblf_jax.files import write_atomic, write_text_atomic

        out = Path(args.out)
        write_text_atomic(out / "table.md", text)
        write_atomic(out / "table.parquet", lambda f: tab.to_parquet(f, index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
