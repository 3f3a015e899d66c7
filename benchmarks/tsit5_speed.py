"""The error-controlled step (`integrator = "tsit5"`) against the main job's located RK4
step, side by side in one process (docs/studies/step-size.md, "An error-controlled
step").

Runs the first `--samples` points of `configs/case1_robustness.toml` (over `--t-final`
seconds, settle time scaled with it) with each run of `--runs`, each timed after a
warm-up compile, one batch sharded over the CPU devices (`batching.batched_rollout`'s
`shard_map`); for tsit5 it also counts the attempted steps of every sample (7
right-hand sides each) and compares its rows with `--ref` by the audit's rule
(`sweep.audit.compare`: every margin and `z1_tail_max` within `audit_tol`, no sample
moving between ok and failed):

    nice -n 10 python benchmarks/tsit5_speed.py [--samples 1024] [--t-final 40] \\
        [--runs rk4/located@float64:1.25e-3,tsit5@float64:1.25e-3~1e-6] \\
        [--ref rk4/located@float64:3.125e-4]

A run is `dt_study.py`'s `INTEGRATOR[/PROJECTION][@DTYPE]:DT[~TOL]` (`~TOL`: tsit5's
`rtol = atol`; its `DT` is the output grid of the rows). Not a test: the numbers depend
on the machine and its load (print `uptime` with them). `tsit5+pool@...` times what a
sweep's chunk runs (`batching.run_padded`: the pool of lanes refilled as samples finish,
`lane_pool`), where `tsit5@...` is the one vmapped loop, per device.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time

import jax
import numpy as np
import pandas as pd
from dt_study import parse_run

from iblf_jax import adaptive
from iblf_jax import metrics as mt
from iblf_jax.batching import batch_sharding, batched_rollout, run_padded
from iblf_jax.config import load_config, with_samples
from iblf_jax.sweep.audit import compare
from iblf_jax.sweep.chunks import sample_table

CONFIG = "configs/case1_robustness.toml"


def shorter(cfg, t_final: float):
    """`cfg` over `t_final` seconds, the tail starting at the same fraction."""
    s = cfg.simulation
    settle = s.settle_time * t_final / s.t_final
    return dataclasses.replace(cfg, simulation=dataclasses.replace(
        s, t_final=t_final, settle_time=settle))  # fmt: skip


def counted(spec, mesh):
    """`adaptive.evaluations` over a batch, per device as `batched_rollout` runs it."""
    axis = jax.sharding.PartitionSpec("batch")
    run = jax.vmap(functools.partial(adaptive.evaluations, spec=spec))
    return jax.jit(jax.shard_map(run, mesh=mesh, in_specs=axis, out_specs=axis,
                                 check_vma=False))  # fmt: skip


def timed(fn):
    """`(first call s, second call s, second call's CPU s, output)`: the CPU seconds of
    the process (every device's thread) are what a run costs on a shared machine."""
    t0 = time.perf_counter()
    fn()  # compile and warm up
    first = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return first, time.perf_counter() - t0, time.process_time() - c0, out


def as_rows(table: pd.DataFrame, cols: dict, spec) -> pd.DataFrame:
    n = len(table)
    decoded = mt.decode({k: np.asarray(v)[:n] for k, v in cols.items()
                         if k not in ("attempts", "accepted")}, spec.plant)  # fmt: skip
    out = table.reset_index(drop=True).copy()
    for key in ("status", "t_fail", "fail_var", *mt.metric_names(spec.plant, spec.controller)):
        out[key] = decoded[key]
    return out


def main() -> None:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--t-final", type=float, default=40.0)
    ap.add_argument(
        "--runs",
        default="rk4/located@float64:1.25e-3,tsit5@float64:1.25e-3~1e-6,"
        "tsit5+pool@float64:1.25e-3~1e-6",
    )
    ap.add_argument("--ref", default="rk4/located@float64:3.125e-4")
    a = ap.parse_args()
    cfg = shorter(with_samples(load_config(CONFIG), a.samples), a.t_final)
    table = sample_table(cfg)
    sharding, size = batch_sharding(a.samples)
    pad = np.concatenate([np.arange(len(table)), np.full(size - len(table), len(table) - 1)])

    def run_of(run: str):
        step, dt, _, c = parse_run(cfg, run.replace("+pool", ""))
        step += "+pool" if "+pool" in run else ""
        spec = c.spec()
        params = {n: np.asarray(table[n].to_numpy()[pad], spec.jnp_dtype)
                  for n in spec.param_names}  # fmt: skip
        params = jax.device_put(params, sharding)
        if step.endswith("+pool"):  # what a sweep's chunk runs (`lane_pool`)
            host = {n: np.asarray(table[n].to_numpy(), spec.jnp_dtype) for n in spec.param_names}
            return step, dt, c, spec, lambda: run_padded(spec, host, size)
        if spec.integrator == "tsit5":
            fn = counted(spec, sharding.mesh)
        else:
            fn = batched_rollout(spec, mesh=sharding.mesh)
        return step, dt, c, spec, lambda: jax.device_get(fn(params))

    _, _, _, ref_spec, ref_fn = run_of(a.ref)
    ref = as_rows(table, ref_fn(), ref_spec)
    print(f"{a.samples} samples of {CONFIG} over {a.t_final:g} s, "
          f"{len(jax.local_devices())} CPU devices; reference {a.ref}\n")  # fmt: skip
    print("| step | dt (output grid), tol | first call, s | s | CPU s | samples/s | failed | "
          "RHS evaluations per sample: median, slowest | largest audit difference "
          "against the reference | ok <-> failed | passes |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for run in a.runs.split(","):
        step, dt, c, spec, fn = run_of(run)
        first, seconds, cpu, cols = timed(fn)
        rows = as_rows(table, cols, spec)
        if "attempts" in cols:
            evals = 7 * np.asarray(cols["attempts"])[: len(table)]
            ev = f"{np.median(evals):.0f}, {evals.max():.0f}"
        elif spec.integrator == "tsit5":
            ev = "those of the loop above"  # the same steps, lane by lane
        else:
            ev = f"{4 * spec.n_steps} (+ split steps)"
        numbers = compare(rows, ref, c, c.simulation.audit_tol)
        checked = [m for m in numbers["metrics"] if m.checked and m.max_rel is not None]
        top = max(checked, key=lambda m: m.max_rel)
        passes = not numbers["flagged_ids"]
        failed = int(np.sum(rows["status"] != "ok"))
        print(f"| {step} | {dt} | {first:.1f} | {seconds:.1f} | {cpu:.1f} | "
              f"{len(table) / seconds:.1f} | "
              f"{failed} | {ev} | {top.max_rel:.1e} (`{top.metric}`, sample {top.sample_id}) "
              f"| {numbers['outcome_changed']:.1%} | {'yes' if passes else 'no'} |",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
