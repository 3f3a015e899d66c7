"""Start-up, compilation cache and figures of the `iblf` command, timed as a user meets them.

    python benchmarks/startup.py                    # this checkout, the main job
    python benchmarks/startup.py --quick            # --set simulation.t_final=2
    python benchmarks/startup.py --source DIR       # another checkout's iblf_jax (PYTHONPATH)
    python benchmarks/startup.py --sweep CONFIG     # the sweep run twice (configs/smoke.toml)

Prints one markdown table: the wall time of `iblf --help`, `iblf sweep --help` and a
config refused at its top level, one of a built-in plant refused in `[params]` (no JAX)
and one of a user's plant refused there (its module imports JAX), and of `import jax`
alone (median of `--repeats` fresh processes), then `iblf simulate
CONFIG` twice into fresh folders with a fresh compilation cache (`IBLF_CACHE_DIR` in a
temporary folder): the first run compiles, the second reads the cache. JAX's compile
log (`JAX_LOG_COMPILES=1`) gives, for each run, the programs compiled, those read from
the cache and the seconds XLA spent, and the programs traced; then `iblf sweep --sweep`
twice the same way (a sweep's batches are kept whole as a single run is). The cache's
size is measured after the runs. Last,
the four figures of the run are drawn and saved in this process twice each: at their
fixed layout (as `iblf simulate` draws them) and under the constrained layout with a
tight bounding box (as they were drawn before), the best of three.
"""

from __future__ import annotations

import argparse
import io
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BAD = 'name = "bad"\nplant = "case1"\n[params]\nkk1 = 0.4\n'  # a built-in plant: no JAX
TOP = 'name = "top"\nplant = "case1"\nsweeep = {}\n'  # refused before JAX is imported
OWN = 'name = "own"\nplant = "own_plant:PLANT"\n[params]\nkk1 = 0.4\n'  # its module: JAX
OWN_PLANT = "import jax\nfrom iblf_jax.plants.case1 import CASE1 as PLANT\n"
VERSIONS = (
    "import importlib.metadata as m\nprint(', '.join(f'{p} {m.version(p)}' for p in "
    "('jax', 'jaxlib', 'ml_dtypes', 'numpy', 'matplotlib')))"
)


def iblf(args, env, cwd) -> tuple[float, subprocess.CompletedProcess]:
    exe = Path(sys.executable).with_name("iblf")
    t0 = time.perf_counter()
    done = subprocess.run([str(exe), *args], env=env, cwd=cwd, capture_output=True, text=True)
    return time.perf_counter() - t0, done


def python(args, env, cwd) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *args], env=env, cwd=cwd, capture_output=True, check=True)
    return time.perf_counter() - t0


def compile_log(stderr: str) -> tuple[int, int, float, int]:
    """Programs compiled (or read), cache hits, seconds of XLA compilation and seconds
    of tracing, in the log."""
    traced = sum(map(float, re.findall(r"^Finished tracing \S+ for jit in ([0-9.e-]+) sec",
                                       stderr, re.M)))  # fmt: skip
    wanted = len(re.findall(r"^Compiling \S+ with global shapes", stderr, re.M))
    hits = len(re.findall(r"^Persistent compilation cache hit for", stderr, re.M))
    secs = sum(map(float, re.findall(r"^Finished XLA compilation of \S+ in ([0-9.e-]+) sec",
                                     stderr, re.M)))  # fmt: skip
    return wanted, hits, secs, traced


def folder_mib(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 2**20


def figure_times(out: Path, config: Path) -> list[tuple[str, float, float]]:
    """Per figure: the best of three saves at the fixed layout and at the former one."""
    import pandas as pd

    from iblf_jax import report
    from iblf_jax.config import load_config

    traj, cfg = pd.read_parquet(out / "trajectory.parquet"), load_config(config)
    rows = []
    for name, make in report.FIGURES.items():
        fixed, former = [], []
        for _ in range(3):
            fig = make(traj, cfg)
            t0 = time.perf_counter()
            fig.savefig(io.BytesIO(), format="png", dpi=110)
            fixed.append(time.perf_counter() - t0)
            fig = make(traj, cfg)
            fig.set_layout_engine("constrained")
            t0 = time.perf_counter()
            fig.savefig(io.BytesIO(), format="png", dpi=110, bbox_inches="tight")
            former.append(time.perf_counter() - t0)
        rows.append((name, min(fixed), min(former)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs/case1_paper.toml"))
    ap.add_argument("--sweep", default=str(REPO / "configs/smoke.toml"), help="the sweep")
    ap.add_argument("--quick", action="store_true", help="the run to 2 s (not the main job)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--source", help="time this checkout's iblf_jax instead (PYTHONPATH)")
    a = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    if a.source:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [a.source, env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory(prefix="iblf-startup-") as tmp:
        tmp = Path(tmp)
        (tmp / "bad.toml").write_text(BAD)
        (tmp / "top.toml").write_text(TOP)
        (tmp / "own.toml").write_text(OWN)
        (tmp / "own_plant.py").write_text(OWN_PLANT)
        env = {**env, "IBLF_CACHE_DIR": str(tmp / "cache"), "JAX_LOG_COMPILES": "1"}
        lines = [
            "| what | wall s | programs | cache hits | XLA compile s | tracing s |",
            "|---|---|---|---|---|---|",
        ]
        quick_lines = (("iblf --help", ["--help"]), ("iblf sweep --help", ["sweep", "--help"]),
                       ("config refused at its top level", ["sweep", "top.toml"]),
                       ("config refused in [params]", ["sweep", "bad.toml"]),
                       ("a user's plant refused in [params]", ["sweep", "own.toml"]))  # fmt: skip
        for label, args in quick_lines:
            times = [iblf(args, env, tmp)[0] for _ in range(a.repeats)]
            lines.append(f"| {label} | {statistics.median(times):.2f} | | | | |")
        for module in ("jax", "ml_dtypes"):
            times = [python(["-c", f"import {module}"], env, tmp) for _ in range(a.repeats)]
            label = f"`python -c 'import {module}'` alone"
            lines.append(f"| {label} | {statistics.median(times):.2f} | | | | |")
        short = ["--set", "simulation.t_final=2", "--set", "simulation.settle_time=1"]
        runs = [
            (
                "simulate",
                run,
                ["simulate", a.config, "--out", str(tmp / run), *(short if a.quick else [])],
            )
            for run in ("first", "second")
        ]
        runs += [("sweep", run, ["sweep", a.sweep, "--out", str(tmp / f"sweep-{run}"), "--quiet"])
                 for run in ("first", "second")]  # fmt: skip
        for command, run, args in runs:
            wall, done = iblf(args, env, tmp)
            if done.returncode:
                sys.exit(done.stderr)
            wanted, hits, secs, traced = compile_log(done.stderr)
            lines.append(f"| {command}, {run} run | {wall:.1f} | {wanted} | {hits} | {secs:.1f} "
                         f"| {traced:.1f} |")  # fmt: skip
        cache = tmp / "cache"
        size = f"{folder_mib(cache):.1f} MiB" if cache.exists() else "no cache"
        kept = list(cache.glob("*/executables"))
        size += f", of which whole executables {folder_mib(kept[0]):.1f} MiB" if kept else ""
        lines.append(f"\ncompilation cache after the four runs: {size}\n")
        lines += ["| figure | fixed layout s | constrained + tight s |", "|---|---|---|"]
        for name, fixed, former in figure_times(tmp / "first", Path(a.config)):
            lines.append(f"| {name} | {fixed:.2f} | {former:.2f} |")
    versions = subprocess.run([sys.executable, "-c", VERSIONS], env=env, capture_output=True,
                              text=True, check=True).stdout.strip()  # fmt: skip
    print(f"{versions}\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
