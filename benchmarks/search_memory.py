"""Host memory per history row of `iblf search` at its peak (what `search.run.ROW_BYTES`
bounds): synthetic trials through the search's own history, table, parquet write and
figure, no simulation. Prints the peak RSS above the start, per row.

    python benchmarks/search_memory.py [ROWS_PER_TRIAL]   # default 1000000 (2 x 2 trials)
"""

from __future__ import annotations

import resource
import sys
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    from iblf_jax.files import write_atomic
    from iblf_jax.search import objective as ob
    from iblf_jax.search.run import ROW_BYTES, figure, history, table
    from iblf_jax.search.trials import Trial

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
    obj = ob.Objective("robustness", t_final=1.0)
    rng = np.random.default_rng(0)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # imported before the start: not counted

    start = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    trials = [Trial(m, t, rng.uniform(-1, 1, n), np.zeros(2), 1.0)
              for m in ("random", "sobol") for t in range(2)]  # fmt: skip
    hist = history(trials, obj)
    table(trials, obj, 0.0, n)
    with tempfile.TemporaryDirectory() as tmp:
        write_atomic(Path(tmp) / "h.parquet", lambda f: hist.to_parquet(f, index=False))
        figure(hist, obj, Path(tmp) / "f.png", 0.0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    rows = 4 * n
    print(f"{rows} history rows: peak RSS {(peak - start) / rows:.0f} bytes per row above "
          f"the start (the search's refusal assumes {ROW_BYTES})")  # fmt: skip


if __name__ == "__main__":
    main()
