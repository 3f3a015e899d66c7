"""The main job's step on the hardest samples of the 10^5-sample reference sweep.

`configs/case1_search.toml`'s reference sweep (10^5 uniform random samples of the main
job's box, seed 0, `docs/studies/worst-case.md`) was flagged by its own audit at its
step (frozen, float32, dt = 1e-3). This re-runs, from its design alone, its worst
feasible margin (sample 36845) and worst tail error (31711), and its `--stiffest`
samples (smallest `min_i tau_i`), with the main job's step (`configs/case1_robustness
.toml`: located projection, float64, its `dt` and graded step) against a fine
reference (the plain RK4 step, located, float64, `--ref-dt`), and prints the audit's
comparison (every margin and `z1_tail_max` within 1e-3, no status change):

    python experiments/step_size/reference_picks.py [--stiffest 30] [--ref-dt 2.5e-4]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from dt_study import largest, reference_rows

from iblf_jax.config import load_config, with_samples
from iblf_jax.sweep.audit import compare
from iblf_jax.sweep.chunks import chunk_table, run_chunk

REFERENCE = "configs/case1_search.toml"
MAIN = "configs/case1_robustness.toml"
WORST = (36845, 31711)  # the reference's worst feasible margin and tail error


def picks(stiffest: int):
    """The reference design's rows: its two worst cases and its stiffest samples."""
    design = load_config(REFERENCE)
    rows = chunk_table(design, 0, design.sweep.samples)
    taus = [c for c in rows.columns if c.startswith("tau")]
    stiff = rows[taus].min(axis=1).nsmallest(stiffest).index
    keep = sorted(set(WORST) | set(rows.loc[stiff, "sample_id"].tolist()))
    return rows[rows["sample_id"].isin(keep)].reset_index(drop=True)


def main() -> None:
    import iblf_jax

    iblf_jax.setup()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stiffest", type=int, default=30)
    ap.add_argument("--ref-dt", type=float, default=2.5e-4)
    a = ap.parse_args()
    rows = picks(a.stiffest)
    cfg = with_samples(load_config(MAIN), len(rows))  # the same box and parameters
    got = run_chunk(cfg.spec(), rows, len(rows))
    ref = reference_rows(cfg, rows, a.ref_dt, "located")
    fine = compare(got, ref, cfg, cfg.simulation.audit_tol)
    s = cfg.simulation
    print(f"{len(rows)} samples of the {REFERENCE} reference design (its worst cases "
          f"{WORST} and its {a.stiffest} stiffest), {s.steps}, {s.projection}, {s.dtype}, "
          f"against the plain step at dt = {a.ref_dt:g} (located, float64)\n")  # fmt: skip
    print(f"- largest difference: {largest(fine['metrics'])}")
    print(f"- samples flagged: {len(fine['flagged_ids'])} {list(fine['flagged_ids'])}")
    ties = len(fine["tie_ids"])
    print(f"- status changed: {100 * fine['status_changed']:.1f} % "
          f"(ok <-> failed {100 * fine['outcome_changed']:.1f} %, ties {ties})")  # fmt: skip
    ok = got["status"] == "ok"
    print(f"- ok: {int(ok.sum())} of {len(rows)}; min tau of the stiffest: "
          f"{np.min(rows[['tau1', 'tau2']].to_numpy()):.5f}")  # fmt: skip


if __name__ == "__main__":
    main()
