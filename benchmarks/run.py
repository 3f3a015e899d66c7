"""Speed benchmark: the project's Case 1 rollout against NumPy, scipy and diffrax peers.

    python benchmarks/run.py [--quick] [--steps N] [--batches 256,1024,4096,16384]
                             [--out benchmarks/results.md]

Every configuration (one table row) runs in a fresh subprocess of this script
(``--one KEY``), so that its peak resident memory (``ru_maxrss``) is its own and no
compile cache is shared between rows. The parent collects one JSON line from each child
and prints one markdown table (also written to ``--out``). See ``benchmarks/README.md``
for the columns. A benchmark reports figures; it asserts nothing about time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import resource
import subprocess
import sys
import time
from datetime import datetime
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # `from peers import ...` when run as a file or imported
    sys.path.insert(0, str(HERE))

DT = 1e-3
HORIZON_S = 40.0  # the project's Case 1 horizon: 40 s = 40000 fixed steps at dt = 1e-3
HORIZON_STEPS = round(HORIZON_S / DT)
RESULT_TAG = "BENCH-RESULT "
DTYPES = {"f32": "float32", "f64": "float64"}
FMA_UNITS_ASSUMED = 2  # FMA units per core: assumed, /proc/cpuinfo does not say


# ------------------------------------------------------------------------ the machine


def cpu_info() -> dict:
    """CPU model, usable cores, max clock, SIMD lanes and the nominal peak FLOP/s."""
    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    model = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
    mhz = [float(m) for m in re.findall(r"^cpu MHz\s*:\s*([\d.]+)$", text, re.M)]
    flags_line = re.search(r"^flags\s*:\s*(.+)$", text, re.M)
    flags = set(flags_line.group(1).split()) if flags_line else set()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if "avx512f" in flags:
        simd, lanes32 = "avx512f", 16
    elif "avx2" in flags:
        simd, lanes32 = "avx2", 8
    else:
        simd, lanes32 = "sse (assumed)", 4
    fma = 2 if "fma" in flags else 1
    clock_hz = max(mhz) * 1e6 if mhz else float("nan")
    per_lane = cores * clock_hz * fma * FMA_UNITS_ASSUMED
    return {
        "model": model.group(1).strip() if model else platform.processor() or "unknown",
        "cores": cores,
        "mhz": max(mhz) if mhz else float("nan"),
        "simd": simd,
        "fma": fma == 2,
        "lanes32": lanes32,
        "peak_gflops": {
            "float32": per_lane * lanes32 / 1e9,
            "float64": per_lane * (lanes32 // 2) / 1e9,
        },
    }


def _version(pkg: str) -> str:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "not installed"


# ------------------------------------------------------------------------ rows (keys)


def row_keys(batches: list[int], peer_batch: int, scipy_samples: int) -> list[str]:
    """Every configuration of the table, in table order."""
    keys = [f"iblf-fast-{d}-{b}" for d in DTYPES for b in batches]
    keys.append(f"iblf-ref-f32-{peer_batch}")
    keys += [f"numpy-{d}-{peer_batch}" for d in DTYPES]
    keys.append(f"scipy-f64-{scipy_samples}")
    keys += [f"diffrax-{d}-{peer_batch}" for d in DTYPES]
    return keys


def parse_key(key: str) -> tuple[str, str, int]:
    """`impl-dtype-batch` (impl may itself hold a dash: `iblf-fast`) -> parts."""
    m = re.fullmatch(r"(iblf-fast|iblf-ref|numpy|scipy|diffrax)-(f32|f64)-(\d+)", key)
    if m is None:
        raise ValueError(
            f"--one {key!r}: expected IMPL-f32|f64-BATCH, IMPL one of "
            "iblf-fast, iblf-ref, numpy, scipy, diffrax"
        )
    return m.group(1), DTYPES[m.group(2)], int(m.group(3))


# ------------------------------------------------------------------------ timing helpers


def _time_steady(call, min_time: float):
    """Time `call()`: the first call, then calls until they add up to >= min_time.

    Returns (first call s, mean steady call s, steady calls, the last call's value).
    """
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    times: list[float] = []
    while not times or sum(times) < min_time:
        t0 = time.perf_counter()
        value = call()
        times.append(time.perf_counter() - t0)
    return first, sum(times) / len(times), len(times), value


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _params_np(batch: int, dtype: str, seed: int | None) -> dict:
    from peers import case1_numpy

    return case1_numpy.case1_params(batch, dtype=dtype, seed=seed)


def _jax_setup_like_the_project() -> None:
    """For the diffrax peer: the process setup of `iblf_jax.setup()` (one CPU device per
    core unless XLA_FLAGS says otherwise, float64 enabled), without importing the project
    into the peer's process."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        count = os.environ.get("IBLF_CPU_DEVICES", str(cores))
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}"
    import jax

    jax.config.update("jax_enable_x64", True)


def _shard(params: dict, batch: int):
    """Put `(batch,)` arrays on every local device, split along the batch."""
    import jax
    import numpy as np

    devices = jax.local_devices()
    if batch % len(devices):
        raise ValueError(f"batch {batch} is not a multiple of {len(devices)} devices")
    mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    return jax.device_put(params, sharding), len(devices)


# ------------------------------------------------------------------------ XLA cost analysis


def _pick(cost) -> dict:
    if isinstance(cost, (list, tuple)):  # older jax: one dict per module
        cost = cost[0] if cost else {}
    cost = cost or {}
    return {
        k: float(cost.get(k, float("nan"))) for k in ("flops", "bytes accessed", "transcendentals")
    }


def loop_body_cost(compiled) -> tuple[dict, str]:
    """XLA cost of ONE trip of the rollout's time loop, and how it was obtained.

    XLA's `HloCostAnalysis` counts a while loop's body once, whatever its trip count, so
    the whole module's figures are (one step + one-time setup). Here the loop body of the
    entry computation is cut out of the optimised HLO as a module of its own and analysed
    alone. This goes through jaxlib internals (`hlo_module_from_text`,
    `hlo_module_cost_analysis`); if they are missing, it falls back to the whole module.
    """
    whole = _pick(compiled.cost_analysis())
    try:
        import jax
        import jaxlib._hlo as hlo
        from jax._src.lib import xla_client

        text = compiled.as_text()
        lines = text.split("\n")
        start = next(i for i, ln in enumerate(lines) if ln.startswith("ENTRY "))
        end = next(i for i in range(start, len(lines)) if lines[i].startswith("}"))
        bodies = re.findall(r"\bwhile\(.*?\bbody=%?([\w.\-]+)", "\n".join(lines[start:end]))
        n_while = len(re.findall(r"\bwhile\(", text))
        if len(bodies) != 1:
            return whole, f"whole module ({len(bodies)} loops at top level: not split)"
        body = bodies[0]
        out = ["HloModule loop_body"]
        for ln in lines[1:]:
            if ln.startswith("ENTRY "):
                ln = ln[len("ENTRY ") :]
            if ln.startswith((f"%{body} ", f"{body} ")):
                ln = "ENTRY " + ln
            out.append(ln)
        module = hlo.hlo_module_from_text("\n".join(out))
        client = jax.local_devices()[0].client
        cost = _pick(xla_client._xla.hlo_module_cost_analysis(client, module))
        how = "loop body" if n_while == 1 else f"loop body ({n_while - 1} inner loops once)"
        return cost, how
    except Exception as exc:  # private API moved: say so, keep the whole-module figure
        return whole, f"whole module (split failed: {type(exc).__name__})"


# ------------------------------------------------------------------------ one configuration


def run_one(key: str, steps: int, min_time: float, scipy_horizon: float, seed: int | None):
    impl, dtype, batch = parse_key(key)
    res: dict = {"key": key, "impl": impl, "dtype": dtype, "batch": batch}
    if impl.startswith("iblf"):
        res.update(_run_iblf(impl == "iblf-fast", dtype, batch, steps, min_time, seed))
    elif impl == "numpy":
        res.update(_run_numpy(dtype, batch, steps, min_time, seed))
    elif impl == "scipy":
        res.update(_run_scipy(batch, scipy_horizon, seed))
    else:
        res.update(_run_diffrax(dtype, batch, steps, min_time, seed))
    res["maxrss_mib"] = _maxrss_mib()
    return res


def _run_iblf(fast: bool, dtype: str, batch: int, steps: int, min_time: float, seed):
    import jax
    import numpy as np

    import iblf_jax

    # the CPU device count (before any backend starts), float64; no compilation cache:
    # the compile time is measured
    iblf_jax.setup(compilation_cache=False)
    from iblf_jax.batching import batch_sharding, batched_rollout

    names = iblf_jax.param_names(iblf_jax.CASE1)
    notes = []
    if seed is None:
        nominal = iblf_jax.default_params(iblf_jax.CASE1)
        params = {n: np.full(batch, nominal[n], dtype=dtype) for n in names}
        peer = _params_np(1, "float64", None)
        if any(not math.isclose(nominal[n], float(peer[n][0])) for n in names):
            notes.append("nominal params differ from the peers' defaults")
    else:
        params = _params_np(batch, dtype, seed)
        params = {n: params[n] for n in names}
    sharding, padded = batch_sharding(batch)
    if padded != batch:
        raise ValueError(f"batch {batch} is not a multiple of {len(jax.local_devices())} devices")
    params = jax.device_put(params, sharding)
    spec = iblf_jax.Spec(
        iblf_jax.CASE1,
        dt=DT,
        n_steps=steps,
        settle_steps=steps // 2,
        projection="frozen",
        dtype=dtype,
        step="factored" if fast else "reference",
    )
    rollout = batched_rollout(spec)
    first, steady, calls, out = _time_steady(
        lambda: jax.block_until_ready(rollout(params)), min_time
    )
    out = jax.device_get(out)
    n_dev = len(sharding.device_set)
    cost, how = loop_body_cost(rollout.lower(params).compile())  # cached: no new compile
    per_dev = batch // n_dev  # the compiled module is one device's shard
    ok = np.asarray(out["status"]) == 0 if "status" in out else None  # 0: metrics.OK
    if ok is not None and not ok.all():
        notes.append(f"{int((~ok).sum())} samples failed")
    return {
        "steps": steps,
        "first_s": first,
        "steady_s": steady,
        "calls": calls,
        "ns": steady * 1e9 / (batch * steps),
        "compile_s": first - steady,
        "flops": cost["flops"] / per_dev,
        "bytes": cost["bytes accessed"] / per_dev,
        "transcendentals": cost["transcendentals"] / per_dev,
        "cost_how": how,
        "projection": "frozen",
        "cores": n_dev,
        "jax": jax.__version__,
        "devices": str(jax.local_devices()),
        "notes": notes,
    }


def _run_numpy(dtype: str, batch: int, steps: int, min_time: float, seed):
    from peers import case1_numpy

    params = _params_np(batch, dtype, seed)
    case1_numpy.rk4_rollout(params, DT, 2)  # warm-up (first-call costs, caches)

    def call():
        return case1_numpy.rk4_rollout(params, DT, steps, settle_time=(steps // 2) * DT)

    _, steady, calls, _ = _time_steady(call, min_time)
    return {
        "steps": steps,
        "steady_s": steady,
        "calls": calls,
        "ns": steady * 1e9 / (batch * steps),
        "projection": "frozen",
        "cores": 1,
        "notes": [],
    }


def _run_scipy(samples: int, horizon: float, seed):
    import numpy as np
    from peers import case1_scipy

    params = _params_np(samples, "float64", seed)
    rows = [{n: float(v[i]) for n, v in params.items()} for i in range(samples)]
    case1_scipy.solve_one(rows[0], 0.01)  # warm-up
    times, nfev, accepted, bad = [], [], [], 0
    for row in rows:
        t0 = time.perf_counter()
        sol = case1_scipy.solve_one(row, horizon)
        times.append(time.perf_counter() - t0)
        nfev.append(sol["nfev"])
        accepted.append(sol["n_steps"])
        bad += sol["status"] != 0
    per_sample = float(np.mean(times))
    fixed_steps = round(horizon / DT)
    notes = [
        f"{samples} sample(s) x {horizon:g} s, {per_sample:.3g} s each; "
        f"denominator {fixed_steps} fixed steps (horizon/dt), not scipy's "
        f"{int(np.mean(accepted))} accepted steps ({int(np.mean(nfev))} f-evals)"
    ]
    if bad:
        notes.append(f"{bad} solve(s) did not reach t_final")
    return {
        "steps": f"{horizon:g} s adaptive",
        "steady_s": per_sample,
        "per_sample_s": per_sample,
        "ns": per_sample * 1e9 / fixed_steps,
        "projection": "pointwise",
        "cores": 1,
        "notes": notes,
    }


def _run_diffrax(dtype: str, batch: int, steps: int, min_time: float, seed):
    _jax_setup_like_the_project()
    import jax
    from peers import case1_diffrax

    params, n_dev = _shard(_params_np(batch, dtype, seed), batch)
    rollout = case1_diffrax.make_diffrax_rollout(DT, steps)
    first, steady, calls, out = _time_steady(
        lambda: jax.block_until_ready(rollout(params)), min_time
    )
    out = jax.device_get(out)
    notes = [] if bool(out["ok"].all()) else [f"{int((~out['ok']).sum())} samples not ok"]
    return {
        "steps": steps,
        "first_s": first,
        "steady_s": steady,
        "calls": calls,
        "ns": steady * 1e9 / (batch * steps),
        "compile_s": first - steady,
        "projection": "pointwise",
        "cores": n_dev,
        "jax": jax.__version__,
        "notes": notes,
    }


# ------------------------------------------------------------------------ the table


def _fmt(x, spec: str = ".3g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return format(x, spec)


def _fmt_int(x) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:,.0f}"


def build_table(results: list[dict], cpu: dict, peer_batch: int) -> str:
    fast = {
        (r["dtype"], r["batch"]): r["ns"] for r in results if r["impl"] == "iblf-fast" and "ns" in r
    }
    head = [
        "implementation", "projection", "dtype", "batch", "steps", "cores",
        "ns / sample-step", "samples/s (40 s run)", "compile s", "peak RSS MiB",
        "project speed-up", "flops / sample-step", "bytes / sample-step",
        "transc. / sample-step", "GFLOP/s", "% of peak",
    ]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    names = {
        "iblf-fast": "iblf_jax (fast)",
        "iblf-ref": "iblf_jax (reference step)",
        "numpy": "NumPy RK4, vectorised",
        "scipy": "scipy solve_ivp DOP853, loop",
        "diffrax": "diffrax RK4, vmap",
    }
    for r in results:
        name = names[r["impl"]]
        batch = f"{r['batch']} sample(s)" if r["impl"] == "scipy" else str(r["batch"])
        if "error" in r:
            cells = [name, "", r["dtype"], batch, "—", "—", "failed (see notes)"]
            cells += ["—"] * (len(head) - len(cells))
            lines.append("| " + " | ".join(cells) + " |")
            continue
        ns = r["ns"]
        speedup = "—"
        if r["impl"] != "iblf-fast":
            base = fast.get((r["dtype"], peer_batch))
            speedup = f"{ns / base:.3g}x" if base else "—"
        is_iblf = r["impl"].startswith("iblf")
        gflops = r["flops"] / ns if is_iblf else None
        peak = cpu["peak_gflops"][r["dtype"]]
        cells = [
            name,
            r["projection"],
            r["dtype"],
            batch,
            str(r["steps"]),
            str(r["cores"]),
            _fmt(ns),
            _fmt(1e9 / (ns * HORIZON_STEPS)),
            _fmt(r.get("compile_s"), ".2f"),
            _fmt(r["maxrss_mib"], ".0f"),
            speedup,
            _fmt_int(r["flops"]) if is_iblf else "—",
            _fmt_int(r["bytes"]) if is_iblf else "—",
            _fmt_int(r["transcendentals"]) if is_iblf else "—",
            _fmt(gflops),
            _fmt(100.0 * gflops / peak if gflops is not None else None, ".2g"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def build_report(results, cpu, args, peer_batch, wall) -> str:
    devices = next((r["devices"] for r in results if "devices" in r), "?")
    cost_how = sorted({r["cost_how"] for r in results if "cost_how" in r})
    notes = [
        f"- `{r['key']}`: "
        + "; ".join(([f"FAILED: {r['error']}"] if "error" in r else []) + r.get("notes", []))
        for r in results
        if r.get("notes") or "error" in r
    ]
    p32, p64 = cpu["peak_gflops"]["float32"], cpu["peak_gflops"]["float64"]
    drawn = (
        "Case 1 nominal values, every sample alike"
        if args.seed is None
        else f"the NumPy peer's seeded draw (`case1_params(batch, seed={args.seed})`)"
    )
    lines = [
        "# iblf_jax speed benchmark, Case 1, dt = 1e-3",
        "",
        f"- date: {datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"- command: `{' '.join(['python', *sys.argv])}`" + (" (quick mode)" if args.quick else ""),
        f"- machine: {cpu['model']}, {cpu['cores']} cores usable, {cpu['mhz']:.0f} MHz "
        f"(max 'cpu MHz'), {cpu['simd']}{', fma' if cpu['fma'] else ''}; {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}",
        f"- software: jax {_version('jax')}, jaxlib {_version('jaxlib')}, numpy "
        f"{_version('numpy')}, scipy {_version('scipy')}, diffrax {_version('diffrax')}",
        f"- JAX devices: {devices}",
        f"- parameters: {drawn}; steps per timed call {args.steps}, settle = steps // 2; "
        f"steady time = mean of the calls after the first, repeated until >= "
        f"{args.min_time:g} s",
        f"- peak: cores x clock x {cpu['lanes32']} fp32 lanes ({cpu['lanes32'] // 2} fp64) x "
        f"{2 if cpu['fma'] else 1} (FMA) x {FMA_UNITS_ASSUMED} FMA units per core "
        f"(ASSUMED, not read from the CPU) = {p32:.1f} GFLOP/s fp32, {p64:.1f} GFLOP/s fp64",
        f"- work per sample-step: XLA cost analysis of the compiled rollout ({', '.join(cost_how)}"
        ") divided by the samples in one device's shard",
        f"- ratios (`project speed-up`): this row's ns / iblf_jax fast ns at the same dtype, "
        f"batch {peer_batch}",
        f"- total wall time {wall:.0f} s",
        "",
        build_table(results, cpu, peer_batch),
        "",
    ]
    if notes:
        lines += ["Notes:", "", *notes, ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------ command line


def _child(key: str, args, timeout: float | None) -> dict:
    cmd = [
        sys.executable, str(Path(__file__).resolve()), "--one", key,
        "--steps", str(args.steps), "--min-time", str(args.min_time),
        "--scipy-horizon", str(args.scipy_horizon),
    ]  # fmt: skip
    if args.seed is not None:
        cmd += ["--seed", str(args.seed)]
    impl, dtype, batch = parse_key(key)
    base = {"key": key, "impl": impl, "dtype": dtype, "batch": batch}
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {**base, "error": f"timed out after {timeout:g} s"}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG) :])
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return {**base, "error": f"rc {proc.returncode}: {tail[:200]}"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="batches 256,1024, 200 steps, scipy 1 sample of 2 s"
    )
    ap.add_argument("--steps", type=int, help="steps per timed call (default 2000; quick 200)")
    ap.add_argument("--batches", help="project batch sizes (default 256,1024,4096,16384)")
    ap.add_argument(
        "--peer-batch",
        type=int,
        help="batch of the peers and the reference row (default 4096 if in "
        "--batches, else the largest)",
    )
    ap.add_argument("--min-time", type=float, help="min steady timing, s (1; quick 0.2)")
    ap.add_argument("--scipy-samples", type=int, help="scipy samples (3; quick 1)")
    ap.add_argument("--scipy-horizon", type=float, help="scipy horizon, s (40; quick 2)")
    ap.add_argument("--seed", type=int, help="use the NumPy peer's seeded parameter draw")
    ap.add_argument("--out", help="markdown file (benchmarks/results.md; quick: results-quick.md)")
    ap.add_argument("--child-timeout", type=float, default=3600.0, help="per row, s")
    ap.add_argument("--one", metavar="KEY", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    q = args.quick
    args.steps = args.steps or (200 if q else 2000)
    args.min_time = args.min_time if args.min_time is not None else (0.2 if q else 1.0)
    args.scipy_samples = args.scipy_samples or (1 if q else 3)
    args.scipy_horizon = args.scipy_horizon or (2.0 if q else HORIZON_S)

    if args.one:
        res = run_one(args.one, args.steps, args.min_time, args.scipy_horizon, args.seed)
        print(RESULT_TAG + json.dumps(res), flush=True)
        return 0

    default_batches = "256,1024" if q else "256,1024,4096,16384"
    batches = [int(b) for b in (args.batches or default_batches).split(",")]
    peer_batch = args.peer_batch or (4096 if 4096 in batches else max(batches))
    if peer_batch not in batches:
        batches.append(peer_batch)  # the ratios need the project's row at the peer batch
    out = Path(args.out or HERE / ("results-quick.md" if q else "results.md"))
    cpu = cpu_info()
    keys = row_keys(batches, peer_batch, args.scipy_samples)
    t_start = time.perf_counter()
    results = []
    for i, key in enumerate(keys, 1):
        t0 = time.perf_counter()
        res = _child(key, args, args.child_timeout)
        status = res.get("error") or f"{res['ns']:.4g} ns/sample-step"
        print(
            f"[{i}/{len(keys)}] {key}: {status} ({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
        results.append(res)
    report = build_report(results, cpu, args, peer_batch, time.perf_counter() - t_start)
    print(report)
    out.write_text(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
