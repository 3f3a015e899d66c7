"""Importance sampling from a subset run's failure samples: an independent check of its P.

    python experiments/probability/is_check.py DIR [--samples 3000] [--inflate 1.5]
        [--defensive 0.1] [--seed 0]

Reads the `iblf probability` folder DIR (its `config.toml` and `failures.parquet`), fits
a diagonal Gaussian in standard normal space to the failure samples, widens it by
`--inflate`, mixes in the input law (`--defensive` share), draws `--samples` fresh points
and prints the importance-sampling estimate `mean(phi / q * 1{g <= c})` with its sample
c.o.v. The estimate is unbiased whatever the proposal, so it checks the subset estimate
without sharing its chains: a failure region the fitted Gaussian misses shows only
through the defensive share, which makes a single run's estimate low, never high on
average. Inputs: uniform ranges of `[sweep.vary]` only.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import special

from iblf_jax.config import parse_config
from iblf_jax.designs.vary import Range
from iblf_jax.probability.crossentropy import Proposal
from iblf_jax.probability.run import failure_event, limit_state
from iblf_jax.probability.subset import values_at


def normal_points(cfg, fails: pd.DataFrame) -> np.ndarray:
    """The failure samples' parameters as points in standard normal space."""
    cols = []
    for name, spec in cfg.sweep.vary.items():
        if not isinstance(spec, Range) or spec.scale != "linear":
            raise SystemExit(f"{name}: only linear ranges are supported here")
        unit = (fails[name].to_numpy(float) - spec.low) / (spec.high - spec.low)
        cols.append(special.ndtri(np.clip(unit, 1e-12, 1 - 1e-12)))
    return np.column_stack(cols)


def main() -> None:
    import iblf_jax

    iblf_jax.setup()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--inflate", type=float, default=1.5)
    ap.add_argument("--defensive", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cfg = parse_config(tomllib.loads((a.dir / "config.toml").read_text()))
    fails = pd.read_parquet(a.dir / "failures.parquet")
    z = normal_points(cfg, fails)
    q = Proposal(z.mean(axis=0), (a.inflate * z.std(axis=0, ddof=1)) ** 2, a.defensive)
    _, target, _ = failure_event(cfg)
    rng = np.random.default_rng(a.seed)
    u = q.sample(a.samples, rng)
    fail = values_at(limit_state(cfg), u) <= target
    terms = np.where(fail, np.exp(q.log_weight(u)), 0.0)
    est = terms.mean()
    cov = terms.std(ddof=1) / np.sqrt(a.samples) / est if est > 0 else float("inf")
    print(f"{a.dir}: {len(fails)} failure samples fitted; {a.samples} importance samples "
          f"(inflate {a.inflate:g}, defensive {a.defensive:g}, seed {a.seed}): "
          f"{int(fail.sum())} failures, P = {est:.3g}, c.o.v. {cov:.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
