"""The main job's dt study: which step sizes pass, for each integrator (docs/studies/step-size.md).

Runs the first `--samples` points of the main job's design (`configs/case1_robustness.toml`,
40 s, float32 fast path, as the sweep runs them) at each `dt` and integrator, and
compares them with an independent fine reference (the plain reference RK4 step,
float64, `--ref-dt`) and with the audit's own selection (`simulation.audit` samples at
`dt / 2` in float64, same integrator). A row passes when no margin and no `z1_tail_max`
differs by more than `simulation.audit_tol` (relative to its bound, or to its value) and
no status changes, against both. Prints a markdown table:

    nice -n 10 python benchmarks/dt_study.py [--samples 256] [--ref-dt 2.5e-4] \\
        [--runs rk4:1e-3,rk4/located:1.6e-3,rk4/located@float64:1e-3,...] [--cache DIR]

A run is `INTEGRATOR[/PROJECTION][@DTYPE]:DT[>FROM:COARSE_DT]` (default projection and
dtype: the main job's; `>FROM:COARSE_DT` a graded step, `dt` up to `FROM` seconds, then
`COARSE_DT`; without it the step is uniform whatever the config says); `--cache` keeps
each run's rows as `INTEGRATOR_DT[_FROM_COARSE_DT]_PROJECTION_DTYPE.parquet`.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.batching import batch_sharding, batched_rollout
from iblf_jax.config import load_config, with_samples
from iblf_jax.sweep.audit import compare, run_audit
from iblf_jax.sweep.chunks import run_chunk, sample_table

CONFIG = "configs/case1_robustness.toml"


def with_step(cfg, dt: float, integrator: str, dtype: str | None = None, projection=None,
              coarse: tuple[float, float] | None = None, tol: float | None = None):  # fmt: skip
    """`cfg` with this step; `coarse = (from, coarse_dt)` a graded step, None uniform;
    `tol` the `rtol` and `atol` of `integrator = "tsit5"` (default 1e-6)."""
    adaptive = integrator == "tsit5"
    tol = (tol or 1e-6) if adaptive else None
    sim = dataclasses.replace(cfg.simulation, dt=dt, integrator=integrator,
                              dtype=dtype or cfg.simulation.dtype,
                              projection=projection or cfg.simulation.projection,
                              coarse_from=coarse[0] if coarse else None,
                              coarse_dt=coarse[1] if coarse else None, rtol=tol, atol=tol,
                              max_steps=200_000 if adaptive else None)  # fmt: skip
    return dataclasses.replace(cfg, simulation=sim)


def parse_run(cfg, run: str):
    """`(step label, dt label, file label, config)` of a run `INTEGRATOR[/PROJECTION]
    [@DTYPE]:DT[>FROM:COARSE_DT][~TOL]` (`~TOL`: `rtol = atol` of `tsit5`, whose `DT` is
    the output grid)."""
    step, _, rest = run.partition(":")
    rest, _, tol = rest.partition("~")
    dt, _, graded = rest.partition(">")
    coarse = tuple(map(float, graded.split(":"))) if graded else None
    step, _, dtype = step.partition("@")
    integrator, _, projection = step.partition("/")
    c = with_step(cfg, float(dt), integrator, dtype or None, projection or None, coarse,
                  float(tol) if tol else None)  # fmt: skip
    dt_label = f"{float(dt):g}" + (f" to {coarse[0]:g} s, then {coarse[1]:g}" if coarse else "")
    if tol:
        dt_label += f", tol {float(tol):g}"
    graded_part = f"_{coarse[0]:g}_{coarse[1]:g}" if coarse else ""
    sim = c.simulation
    tol_part = f"_tol{float(tol):g}" if tol else ""
    label = f"{integrator}_{float(dt):g}{graded_part}{tol_part}_{sim.projection}_{sim.dtype}"
    return step, dt_label, label, c


def reference_rows(cfg, rows: pd.DataFrame, dt: float, projection: str) -> pd.DataFrame:
    """The plain reference RK4 step (not the factored one), float64, at `dt`."""
    spec = with_step(cfg, dt, "rk4", "float64", projection).spec()
    sharding, size = batch_sharding(len(rows))
    pad = np.concatenate([np.arange(len(rows)), np.full(size - len(rows), len(rows) - 1)])
    params = {n: np.asarray(rows[n].to_numpy()[pad], np.float64) for n in spec.param_names}
    rollout = batched_rollout(dataclasses.replace(spec, step="reference"), mesh=sharding.mesh)
    cols = jax.device_get(rollout(jax.device_put(params, sharding)))
    decoded = mt.decode({k: np.asarray(v)[: len(rows)] for k, v in cols.items()}, spec.plant)
    out = rows.reset_index(drop=True).copy()
    for key in ("status", "t_fail", "fail_var", *mt.metric_names(spec.plant, spec.controller)):
        out[key] = decoded[key]
    return out


def cached(path: Path | None, make) -> pd.DataFrame:
    if path is not None and path.exists():
        return pd.read_parquet(path)
    frame = make()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        frame.to_parquet(path)
    return frame


def largest(metrics) -> str:
    checked = [d for d in metrics if d.checked and d.max_rel is not None]
    worst = max(checked, key=lambda d: d.max_rel)
    return f"{worst.max_rel:.2g} (`{worst.metric}`, sample {worst.sample_id})"


def main() -> None:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--ref-dt", type=float, default=2.5e-4)
    ap.add_argument("--ref-projection", default="frozen", help="the fine reference's projection")
    ap.add_argument(
        "--runs",
        default="rk4/frozen@float32:1e-3,rk4/frozen@float64:8e-4,rk4/located@float64:1.6e-3",
    )
    ap.add_argument("--cache", type=Path, default=None, help="keep each run's rows here")
    a = ap.parse_args()
    cfg = with_samples(load_config(CONFIG), a.samples)
    rows = sample_table(cfg)
    tol = cfg.simulation.audit_tol
    key = lambda name: None if a.cache is None else a.cache / f"{name}.parquet"  # noqa: E731
    suffix = "" if a.ref_projection == "frozen" else f"_{a.ref_projection}"
    ref_name = f"ref_{a.ref_dt:g}{suffix}"
    ref = cached(key(ref_name), lambda: reference_rows(cfg, rows, a.ref_dt, a.ref_projection))
    print(
        f"{a.samples} samples of {CONFIG}, 40 s, {cfg.simulation.dtype} fast path; fine "
        f"reference: plain RK4 step, {a.ref_projection} projection, float64, "
        f"dt = {a.ref_dt:g}; tolerance {tol:g}\n"
    )
    print(
        "| step | dtype | dt | largest difference against the fine reference | samples "
        "flagged | status changed (ok <-> failed) | the 32-sample audit | passes |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for run in a.runs.split(","):
        step, dt, label, c = parse_run(cfg, run)
        got = cached(key(label),
                     lambda c=c: run_chunk(c.spec(), rows, len(rows)))  # fmt: skip
        fine = compare(got, ref, c, tol)
        audit = run_audit(c, got)
        passes = not fine["flagged_ids"] and not audit.flagged
        verdict = "**flagged**" if audit.flagged else "passes"
        changed = f"{100 * fine['status_changed']:.1f} % ({100 * fine['outcome_changed']:.1f} %)"
        print(f"| {step} | {c.simulation.dtype} | {dt} | {largest(fine['metrics'])} | "
              f"{len(fine['flagged_ids'])} | {changed} | {verdict}: {largest(audit.metrics)} | "
              f"{'**yes**' if passes else 'no'} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
