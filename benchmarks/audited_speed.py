"""Samples per second of the main job at audited accuracy: each step at its own
largest passing `dt` (docs/studies/step-size.md), side by side in one process,
and (`--segments`) the saving of dropping failed lanes between segments
(`segments.py`, what `sweep.drop_failed` runs) alone.

Runs the first `--samples` points of `configs/case1_robustness.toml` (40 s, factored
fast path, one batch sharded over the CPU devices, as a sweep chunk runs), each timed
after a warm-up compile, and prints the figures. A run is
`INTEGRATOR[/PROJECTION][@DTYPE]:DT[>FROM:COARSE_DT]` (defaults: the main job's; the
graded step as in `benchmarks/dt_study.py`):

    nice -n 10 python benchmarks/audited_speed.py [--samples 1024] \\
        [--runs rk4/frozen@float64:5e-4,rk4/located@float64:1e-3] [--repeats 1] [--segments]

Not a test: the numbers depend on the machine and its load (print `uptime` with them).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from dt_study import parse_run

from iblf_jax.batching import batch_sharding, batched_rollout
from iblf_jax.config import load_config, with_samples
from iblf_jax.segments import segmented_rollout
from iblf_jax.sweep.chunks import sample_table

CONFIG = "configs/case1_robustness.toml"


def timed(fn, repeats: int) -> tuple[float, float, dict]:
    t0 = time.perf_counter()
    out = fn()  # compile and warm up
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def _one_scan(spec, params, sharding):
    rollout = batched_rollout(spec, mesh=sharding.mesh)
    return lambda: jax.device_get(rollout(jax.device_put(params, sharding)))


def _segmented(spec, params):
    return lambda: segmented_rollout(spec, params, batch_sharding)


def main() -> None:
    import iblf_jax

    iblf_jax.setup(compilation_cache=False)  # x64, CPU devices; compiles are timed: no cache
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--runs", default="rk4:1e-3,etd4:1e-3")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--segments", action="store_true", help="also time segments.py")
    a = ap.parse_args()
    cfg = with_samples(load_config(CONFIG), a.samples)
    rows = sample_table(cfg)
    sharding, size = batch_sharding(a.samples)
    print(
        f"{a.samples} samples of {CONFIG} (40 s, fast path), "
        f"{len(jax.local_devices())} CPU devices; best of {a.repeats} after a warm-up\n"
    )
    print("| step | dtype | dt | rollout | first call (compile), s | s | samples/s | failed |")
    print("|---|---|---|---|---|---|---|---|")
    for run in a.runs.split(","):
        step, dt, _, c = parse_run(cfg, run)
        spec = c.spec()
        pad = np.concatenate([np.arange(len(rows)), np.full(size - len(rows), len(rows) - 1)])
        params = {n: np.asarray(rows[n].to_numpy()[pad], spec.jnp_dtype)
                  for n in spec.param_names}  # fmt: skip
        ways = {"one scan": _one_scan(spec, params, sharding)}
        if a.segments:
            ways["segments, failed lanes dropped"] = _segmented(spec, params)
        for label, fn in ways.items():
            first, seconds, cols = timed(fn, a.repeats)
            failed = int(np.sum(np.asarray(cols["status"])[: len(rows)] != 0))
            print(
                f"| {step} | {spec.dtype} | {dt} | {label} | {first:.1f} | {seconds:.1f} | "
                f"{len(rows) / seconds:.1f} | {failed} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
