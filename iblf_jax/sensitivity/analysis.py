"""Sobol' first-order and total indices from the rows of a Saltelli sweep (tables in, tables out).

The estimators and their bootstrap intervals are SALib's (`SALib.analyze.sobol.analyze`:
Saltelli's 2010 first-order and Jansen's total-effect estimators, intervals `z * std` of
the estimates over bootstrap resamples of the base points): it reads exactly the
row order of the `"saltelli"` sweep method (`iblf_jax.designs.saltelli`). No second-order
indices: they need the `BA` rows as well, `N (2 D + 2)` runs instead of `N (D + 2)`.

Failed samples are values of their own, never NaN (a NaN would turn every index NaN):
each output gives a failed sample the worst value it can have, see `OUTPUTS`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd

from iblf_jax.designs.saltelli import rows_per_base
from iblf_jax.errors import IblfError
from iblf_jax.schema.sensitivity import OUTPUT_FILLS
from iblf_jax.status import OK_LABEL

OUTPUTS = OUTPUT_FILLS  # output name -> its fill for a failed sample (the schema owns it)
CONF_LEVEL = 0.95


def output_table(rows: pd.DataFrame, outputs: Sequence[str] = tuple(OUTPUTS)) -> pd.DataFrame:
    """One column per output, failed samples replaced by their documented value (no NaN)."""
    unknown = [o for o in outputs if o not in OUTPUTS]
    if unknown:
        raise IblfError(f"sensitivity.outputs: unknown {unknown}; allowed: {list(OUTPUTS)}")
    ok = (rows["status"] == OK_LABEL).to_numpy()
    fill = {
        "margin_rel_min": np.zeros(len(rows)),
        "z1_tail_max": rows["kc1"].to_numpy(float),
        "u_abs_max": rows["uc"].to_numpy(float),
    }
    out = {}
    for name in outputs:
        if name == "failed":
            out[name] = (~ok).astype(np.float64)
            continue
        values = np.where(ok, rows[name].to_numpy(float), fill[name])
        bad = ~np.isfinite(values)
        if bad.any():  # an ok sample always has its metrics (and a tail: settle <= t_final)
            ids = rows["sample_id"].to_numpy()[bad][:5].tolist()
            raise IblfError(f"{name}: non-finite values for ok samples {ids}")
        out[name] = values
    return pd.DataFrame(out, index=rows.index)


def sobol_indices(
    values: pd.DataFrame,
    parameters: Sequence[str],
    *,
    resamples: int = 1000,
    seed: int = 0,
    conf_level: float = CONF_LEVEL,
) -> pd.DataFrame:
    """First-order `S1` and total `ST` indices with interval half-widths, per column of `values`.

    `values` holds one column per output, its rows in design order (`sample_id` order):
    `N (D + 2)` rows for `D = len(parameters)`. An output with no variance has no indices
    (NaN, with `variance = 0`).
    """
    from SALib.analyze import sobol

    d = len(parameters)
    per = rows_per_base(d)
    if len(values) % per or len(values) < 2 * per:
        raise IblfError(
            f"{len(values)} rows: a Saltelli design over {d} parameters has N * {per} rows"
        )
    problem = {"num_vars": d, "names": list(parameters), "bounds": [[0.0, 1.0]] * d}
    records = []
    for k, name in enumerate(values.columns):
        y = values[name].to_numpy(np.float64)
        var = float(np.var(y))
        nan = np.full(d, np.nan)
        if var == 0.0:
            res = {"S1": nan, "S1_conf": nan, "ST": nan, "ST_conf": nan}
        else:
            with warnings.catch_warnings():  # SALib warns about N not a power of two only
                warnings.simplefilter("ignore", UserWarning)
                # SALib takes seed 0 for "no seed" (`if seed:`): offset it to stay reproducible.
                res = sobol.analyze(problem, y, calc_second_order=False, num_resamples=resamples,
                                    conf_level=conf_level, seed=seed + 1 + k)  # fmt: skip
        for j, p in enumerate(parameters):
            records.append({
                "output": name, "parameter": p,
                "S1": float(res["S1"][j]), "S1_conf": float(res["S1_conf"][j]),
                "ST": float(res["ST"][j]), "ST_conf": float(res["ST_conf"][j]),
                "mean": float(np.mean(y)), "variance": var,
            })  # fmt: skip
    return pd.DataFrame(records)
