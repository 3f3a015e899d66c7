"""Quickstart: one run of the paper's Case 1 and a sweep of your own, from Python.

Run from the repository root: `python examples/quickstart.py` (writes
results/quickstart/; `--short` for a 0.5 s horizon, 32 samples and no figures, as the tests
run it).
"""

from __future__ import annotations

import sys


# --8<-- [start:main]
def main(out="results/quickstart", short=False):
    import iblf_jax

    iblf_jax.setup()  # first: one XLA CPU device per core, float64 on

    from iblf_jax.config import load_config
    from iblf_jax.run import simulate_config
    from iblf_jax.sweep.runner import read_rows, run_sweep
    from iblf_jax.sweep.summary import summarize

    # --set NAME=VALUE strings, as on the command line (short: what the tests run)
    run_sets = ["simulation.t_final=0.5", "simulation.settle_time=0.25"] if short else []
    sweep_sets = [*run_sets, "simulation.audit=0", "sweep.samples=32"] if short else []

    # One closed-loop run: trajectory.parquet, metrics.json and figures.
    paper = load_config("configs/case1_paper.toml", run_sets)
    run = simulate_config(paper, f"{out}/paper", figures=not short, overwrite=True)
    print(f"status {run.metrics['status']}, tail max |z1| {run.metrics['z1_tail_max']:.4f}")

    # A sweep of your own config: parquet parts, then summary.md, summary.parquet, figures/.
    mine = load_config("examples/my_sweep.toml", sweep_sets)
    folder = run_sweep(mine, f"{out}/my_sweep", overwrite=True, quiet=True, report=False)
    print(summarize(folder, figures=not short).headline)

    rows = read_rows(folder)  # one row per sample, every parameter and metric
    print(rows.status.value_counts().to_string())
    return folder


# --8<-- [end:main]
if __name__ == "__main__":
    main(short="--short" in sys.argv[1:])
