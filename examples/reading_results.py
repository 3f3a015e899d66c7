"""Reading a sweep's results with pandas, and re-running one of its samples alone.

Run after the quickstart: `python examples/reading_results.py results/quickstart/my_sweep`.
"""

from __future__ import annotations

import sys


# --8<-- [start:read]
def read(folder="results/case1_robustness"):
    import pandas as pd

    rows = pd.read_parquet(f"{folder}/samples")  # one row per sample
    print(rows.status.value_counts().to_string())
    print(rows[rows.status == "ok"].nlargest(5, "z1_tail_max")[["sample_id", "z1_tail_max"]])
    worst = pd.read_parquet(f"{folder}/summary.parquet")  # the worst-case table
    print(worst.head().to_string())
    return rows


# --8<-- [end:read]
# --8<-- [start:rerun]
def rerun(folder, rows, sample_id):
    """The `iblf simulate` line that re-runs one row alone, and the same run in Python."""
    import iblf_jax
    from iblf_jax.config import load_config
    from iblf_jax.run import simulate_config

    row = rows.loc[rows.sample_id == sample_id].iloc[0]
    cfg = load_config(f"{folder}/config.toml")  # the sweep's resolved config
    sets = [f"{n}={float(row[n])!r}" for n in iblf_jax.param_names(cfg.plant_model)]
    print(f"iblf simulate {folder}/config.toml --set name=sample{sample_id} --out "
          f"{folder}-sample{sample_id} " + " ".join(f"--set {s}" for s in sets))  # fmt: skip
    one = load_config(f"{folder}/config.toml", sets)
    result = simulate_config(one, f"{folder}-sample{sample_id}", figures=False, overwrite=True)
    print(f"sweep row: tail max |z1| {row.z1_tail_max:.6g}; "
          f"alone: {result.metrics['z1_tail_max']:.6g}")  # fmt: skip
    return row, result.metrics


# --8<-- [end:rerun]
def main(folder="results/case1_robustness", sample_id=None):
    import iblf_jax

    iblf_jax.setup()
    rows = read(folder)
    sample_id = int(rows.sample_id.iloc[0]) if sample_id is None else sample_id
    return rerun(folder, rows, sample_id)


if __name__ == "__main__":
    main(*sys.argv[1:2])
