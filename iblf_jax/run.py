"""`iblf simulate`: one closed-loop run to a trajectory table, metrics and figures."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from iblf_jax import executables
from iblf_jax import metrics as mt
from iblf_jax.config import Config
from iblf_jax.files import write_atomic, write_text_atomic
from iblf_jax.integrate import Record, compiled_simulate, recorded_program
from iblf_jax.params import as_params, program_key
from iblf_jax.sweep.store import owned_output


def trajectory_table(rec: Record, plant) -> pd.DataFrame:
    """The recorded run as the columns of docs/design.md §6.2; rows after a failure dropped."""
    n = plant.order
    r = jax.tree.map(np.asarray, rec)
    cols = {"t": r.t}
    for i in range(n):
        cols[f"x{i + 1}"] = r.state.x[:, i]
    cols["u"] = r.state.u
    cols["yd"] = r.out.yd
    for i in range(n + 1):
        cols[f"z{i + 1}"] = r.out.z[:, i]
    for i in range(n):
        cols[f"alpha{i + 1}"] = r.out.alpha[:, i]
        cols[f"alpha{i + 1}d"] = r.state.alpha_d[:, i]
    for i in range(n):
        cols[f"f{i + 1}"] = r.out.f[:, i]
        cols[f"fhat{i + 1}"] = r.out.fhat[:, i]
    for k, i in enumerate(plant.learned):
        cols[f"theta{i}_norm"] = np.linalg.norm(r.state.theta[k], axis=-1)
    frame = pd.DataFrame({k: np.asarray(v, dtype=np.float64) for k, v in cols.items()})
    return frame[np.asarray(r.alive, dtype=bool)].reset_index(drop=True)


def _jsonable(row: dict) -> dict:
    out = {}
    for k, v in row.items():
        v = v.item() if isinstance(v, np.ndarray | np.generic) else v
        out[k] = None if isinstance(v, float) and not math.isfinite(v) else v
    return out


def run_single(cfg: Config):
    """Run one config's recorded simulation; returns `(metrics row, trajectory table)`."""
    spec = replace(cfg.spec(), step="reference")  # a single run: the plain RK4 step
    p = as_params(cfg.params, spec)
    key, traced = program_key(spec, horizon=False)
    cols, rec = executables.run_cached(
        key, cfg.record_every, (p, traced),
        make_jit=lambda name: recorded_program(key, cfg.record_every, name),
        traced_run=lambda: compiled_simulate(spec, cfg.record_every)(p),
    )  # fmt: skip
    row = mt.decode(jax.device_get(cols), spec.plant)
    return {
        k: v.item() if isinstance(v, np.ndarray) else v for k, v in row.items()
    }, trajectory_table(rec, spec.plant)


@dataclass(frozen=True)
class RunResult:
    out: Path  # the folder written
    metrics: dict  # the row of docs/design.md §4
    trajectory: pd.DataFrame  # the trajectory table of docs/design.md §6.2


# What `iblf simulate` writes into its folder (and all that `--overwrite` may remove).
OUTPUTS = ("trajectory.parquet", "metrics.json", "*.png")


def simulate_config(
    cfg: Config,
    out: str | Path | None = None,
    figures: bool = True,
    *,
    overwrite: bool = False,
    drawer=None,
) -> RunResult:
    """`iblf simulate`: write `trajectory.parquet`, `metrics.json` and PNG figures to `out`
    (default `results/NAME`).

    The run owns `out` while it writes (the owner lock `out/.lock`: a second writer is
    refused, naming this one). A non-empty `out` needs `overwrite`, which replaces only
    the files a run writes. `drawer` (the command's, `iblf_jax/drawer.py`) draws the
    figures in a process of its own; without one they are drawn here.
    """
    out = Path(out) if out is not None else Path("results") / cfg.name
    with owned_output(out, OUTPUTS, overwrite, "iblf simulate", "write a simulation"):
        return simulate_into(cfg, out, figures, drawer)


def simulate_into(cfg: Config, out: Path, figures: bool = True, drawer=None) -> RunResult:
    """Run `cfg` and write its files into `out`, a folder the caller owns and has prepared
    (`simulate_config` for one run, `reproduce` for its four)."""
    from iblf_jax import report

    start = time.perf_counter()
    row, traj = run_single(cfg)
    wall = time.perf_counter() - start
    write_atomic(out / "trajectory.parquet", lambda f: traj.to_parquet(f, index=False))
    meta = {"name": cfg.name, "plant": cfg.plant, "dtype": cfg.simulation.dtype,
            "dt": cfg.simulation.dt, "t_final": cfg.simulation.t_final,
            "settle_time": cfg.simulation.settle_time, "projection": cfg.simulation.projection,
            "controller": cfg.simulation.controller,
            "wall_time_s": wall, "metrics": _jsonable(row), "params": dict(cfg.params)}  # fmt: skip
    if cfg.simulation.coarse_dt is not None:  # a graded step (docs/design.md §3.7)
        meta.update(coarse_dt=cfg.simulation.coarse_dt, coarse_from=cfg.simulation.coarse_from)
    write_text_atomic(out / "metrics.json", json.dumps(meta, indent=2))
    if figures:
        drawn = drawer is not None and drawer.draw(out / "trajectory.parquet", cfg, out, len(traj))
        if not drawn:  # no helper, or one that could not draw them
            report.single_run_figures(traj, cfg, out)
    return RunResult(out, row, traj)
