"""Are a refactor's result rows the same bit for bit? Run the same sweeps on two checkouts.

    python benchmarks/same_rows.py --base /path/to/checkout-of-main [--keep DIR]

Each sweep below runs twice through `iblf sweep` in a fresh process (no compilation
cache): once with this checkout's `iblf_jax`, once with the `--base` checkout's
(`PYTHONPATH`), same interpreter. The rows of each pair are compared with
`pandas.testing.assert_frame_equal(check_exact=True)` (NaN equal to NaN), and the
step-size audit's record in `meta.json` (the re-run at `dt / 2`) number for number.
Prints one line per sweep and exits 1 if any pair differs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd

HERE = Path(__file__).resolve().parents[1]

# (label, config, extra arguments): the smoke sweep (frozen, float64, with its audit), the
# main job's located projection on a short horizon, the search box in float32, and the
# main job with the error-controlled step (its audit at a tenth of the tolerances), and
# its chunk of 128 on a pool of 32 lanes, refilled and shrunk (`lane_pool`).
SWEEPS = (
    ("smoke", "configs/smoke.toml", []),
    ("located", "configs/case1_robustness.toml",
     ["--samples", "32", "--set", "simulation.t_final=1.0", "--set", "simulation.settle_time=0.5",
      "--set", "simulation.audit=16"]),
    ("frozen-f32", "configs/case1_search.toml",
     ["--samples", "32", "--set", "simulation.t_final=1.0", "--set", "simulation.settle_time=0.5",
      "--set", "sweep.chunk_size=32", "--set", "simulation.audit=8"]),
    ("tsit5", "configs/case1_robustness.toml",
     ["--samples", "16", "--set", "simulation.t_final=1.0", "--set", "simulation.settle_time=0.5",
      "--set", "simulation.integrator=tsit5", "--set", "simulation.audit=4"]),
    ("tsit5-pool", "configs/case1_robustness.toml",
     ["--samples", "128", "--set", "simulation.t_final=1.0", "--set", "simulation.settle_time=0.5",
      "--set", "simulation.integrator=tsit5", "--set", "sweep.chunk_size=128",
      "--set", "simulation.audit=8"]),
)  # fmt: skip


def run_sweep(code: Path, config: str, extra: list[str], out: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(code), "JAX_COMPILATION_CACHE_DIR": ""}
    env["IBLF_CACHE_DIR"] = "off"
    cmd = [sys.executable, "-c", "import sys; from iblf_jax.cli import main; sys.exit(main())",
           "sweep", str(HERE / config), "--out", str(out), "--quiet", "--yes", "--overwrite",
           *extra]  # fmt: skip
    subprocess.run(cmd, env=env, check=True, cwd=out.parent, stdout=subprocess.DEVNULL)


def rows(out: Path) -> pd.DataFrame:
    parts = sorted((out / "samples").glob("part-*.parquet"))
    frame = pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)
    return frame.sort_values("sample_id").reset_index(drop=True)


def audit(out: Path) -> dict | None:
    record = json.loads((out / "meta.json").read_text()).get("audit")
    if record:
        for key in ("wall_time_s", "fingerprint"):
            record.pop(key, None)
    return record


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="checkout to compare with")
    ap.add_argument(
        "--keep", type=Path, help="keep the result folders here (a base folder kept is reused)"
    )
    ap.add_argument("--only", help="comma-separated labels of SWEEPS")
    ap.add_argument(
        "--base-only",
        action="store_true",
        help="run the base's sweeps only (into --keep), compare nothing",
    )
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="same-rows-"))
    root.mkdir(parents=True, exist_ok=True)
    only = set(args.only.split(",")) if args.only else None
    bad = 0
    for label, config, extra in SWEEPS:
        if only and label not in only:
            continue
        folders = {}
        sides = (("base", args.base.resolve()), ("this", HERE))
        for side, code in sides[:1] if args.base_only else sides:
            folders[side] = root / f"{label}-{side}"
            if side == "base" and (folders[side] / "summary.md").exists():
                continue  # kept from an earlier run with --keep: the base does not change
            run_sweep(code, config, extra, folders[side])
        if args.base_only:
            continue
        a, b = rows(folders["base"]), rows(folders["this"])
        try:
            pd.testing.assert_frame_equal(a, b, check_exact=True)
            same_audit = audit(folders["base"]) == audit(folders["this"])
        except AssertionError as err:
            print(f"{label}: rows DIFFER: {str(err).splitlines()[0:6]}")
            bad += 1
            continue
        print(f"{label}: {len(a)} rows x {a.shape[1]} columns bit-identical; "
              f"audit record {'identical' if same_audit else 'DIFFERS'}")  # fmt: skip
        bad += not same_audit
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
