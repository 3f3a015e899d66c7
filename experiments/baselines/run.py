"""What does the integral barrier buy? Every controller on the same samples.

Runs the IBLF design and its two baselines (`blf`: log-type barriers on the errors,
`quadratic`: no barrier; docs/baselines.md) through `iblf_jax.sweep.runner.run_sweep`
on the same designs:

- the robustness sweeps of `configs/case1_robustness.toml` and
  `configs/case2_robustness.toml` (same Sobol design, same seed), cut to `--samples`;
- with a fourth variant, `blf-wide`: the BLF with `kb_2 = kc_2`, `kb_3 = uc` (the law
  defined on more of the box, no guarantee left on `x_2` and `u`);
- an initial-state grid for each plant (`experiments/initial_states/config.toml`, with the
  Case 2 box scaled the same way: 97.5 % of `kc_1`, 96 % of `kc_2`), `--grid` points a side.

Gains are comparable by construction: every controller runs the same flat parameters
(gains `k_i`, filters, networks, `p_i`, `c_theta_i`, bounds), and each design's gain on
its errors is 1 at zero error (`beta_i(0) = 1`, `g_i(0) = 1`); the BLF's own bounds `kb_i`
take their default rule (B6). Writes `results/compare/` (one sweep folder per plant,
design and controller, `summary.md`, `maps.png`); `--figures DIR` also copies the maps to
`DIR/compare_maps.png` (the study page's figure: `--figures docs/figures`).

    nice -n 10 .venv/bin/python experiments/baselines/run.py [--samples 512] [--grid 21]
"""

from __future__ import annotations

import argparse
import shutil
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax.config import Config, parse_config
from iblf_jax.params import default_params
from iblf_jax.plants import get_plant
from iblf_jax.sweep import runner

ROOT = Path(__file__).resolve().parents[2]
GRID_CONFIG = ROOT / "experiments" / "initial_states" / "config.toml"
# (label, controller, parameter overrides from the nominal values): `blf-wide` gives the
# BLF the whole state and input bounds for z_2 and z_{n+1} (kb_2 = kc_2, kb_3 = uc), which
# keeps the law defined on more of the box but drops the guarantee on x_2 and u (B6).
VARIANTS = (
    ("iblf", "iblf", {}),
    ("blf", "blf", {}),
    ("blf-wide", "blf", {"kb2": "kc2", "kb3": "uc"}),
    ("quadratic", "quadratic", {}),
)
PLANTS = {"case1": "case1_robustness.toml", "manipulator": "case2_robustness.toml"}
LABEL = {"case1": "Case 1", "manipulator": "Case 2 (manipulator)"}
SHORT = {"case1": "Case 1", "manipulator": "Case 2"}
GRID_FRACTION = (0.975, 0.96)  # of kc_1, kc_2: the box of experiments/initial_states/
STATUS_COLOURS = {
    "ok": "#4daf4a", "state_violation": "#e41a1c", "input_violation": "#ff7f00",
    "infeasible": "#377eb8", "nonfinite": "#000000",
}  # fmt: skip


T_FINAL = None  # --t-final: a shorter horizon for a smoke run of this script


def _params(raw: dict, plant: str, overrides: dict) -> dict:
    nominal = default_params(get_plant(plant))
    return dict(raw.get("params", {}), **{k: nominal[v] for k, v in overrides.items()})


def _simulation(raw: dict, controller: str, **extra) -> dict:
    sim = dict(raw.get("simulation", {}), controller=controller, audit=0, **extra)
    if T_FINAL is not None:
        sim.update(t_final=T_FINAL, settle_time=min(sim["settle_time"], T_FINAL / 2))
    return sim


# The step this study was measured with (docs/studies/baselines.md), kept when the main
# job's own step changed (docs/studies/step-size.md).
STUDY_STEP = dict(dt=1e-3, dtype="float32", projection="frozen", integrator="rk4")


def robustness_config(plant: str, variant: tuple, samples: int) -> Config:
    label, controller, overrides = variant
    raw = tomllib.loads((ROOT / "configs" / PLANTS[plant]).read_text())
    raw["name"] = f"{plant}_robustness_{label}"
    raw["params"] = _params(raw, plant, overrides)
    raw["simulation"] = _simulation(raw, controller, **STUDY_STEP)
    raw["sweep"] = dict(raw["sweep"], samples=samples, chunk_size=samples)
    return parse_config(raw)


def grid_config(plant: str, variant: tuple, count: int) -> Config:
    label, controller, overrides = variant
    raw = tomllib.loads(GRID_CONFIG.read_text())
    case = tomllib.loads((ROOT / "configs" / PLANTS[plant]).read_text())
    raw["name"] = f"{plant}_initial_states_{label}"
    raw["plant"] = plant
    raw["params"] = _params(raw, plant, overrides)
    raw["simulation"] = _simulation(
        {"simulation": dict(raw["simulation"], settle_time=case["simulation"]["settle_time"])},
        controller,
    )
    nominal = default_params(get_plant(plant))
    vary = {}
    for i, frac in enumerate(GRID_FRACTION, start=1):
        edge = round(frac * nominal[f"kc{i}"], 6)
        vary[f"x{i}_0"] = {"low": -edge, "high": edge, "count": count}
    raw["sweep"] = dict(raw["sweep"], vary=vary, chunk_size=count * count)
    return parse_config(raw)


REPORT_ONLY = False  # --report-only: rebuild the tables from the sweep folders on disk


def run(cfg: Config, out: Path) -> pd.DataFrame:
    t0 = time.perf_counter()
    if not REPORT_ONLY:
        runner.run_sweep(cfg, out, quiet=True, overwrite=True, report=False)
    rows = pd.read_parquet(out / "samples").sort_values("sample_id").reset_index(drop=True)
    if not REPORT_ONLY:
        print(f"  {out.name}: {len(rows)} samples in {time.perf_counter() - t0:.0f} s", flush=True)
    return rows


# ---------------------------------------------------------------- tables


def _fmt(v: float, spec: str = ".3g") -> str:
    return "-" if v is None or not np.isfinite(v) else format(v, spec)


def _failures(rows: pd.DataFrame) -> str:
    failed = rows[rows.status != "ok"]
    if failed.empty:
        return "-"
    at_start = failed.t_fail == 0
    parts = []
    for var, count in failed.fail_var.value_counts().head(3).items():
        start = int((at_start & (failed.fail_var == var)).sum())
        parts.append(f"{var} {count}" + (f" ({start} at t=0)" if start else ""))
    return ", ".join(parts)


def robustness_table(results: dict[str, pd.DataFrame]) -> str:
    """One row per controller: feasibility, how they fail, margins, tracking, effort."""
    head = (
        "| controller | feasible | started inside the domain: feasible "
        "| state / input / infeasible | first to cross (most often) "
        "| worst `margin_rel_min` | median `margin_rel_min` (ok) | worst `z1_tail_max` (ok) "
        "| median `z1_tail_rms` (ok) | max `u_abs_max` (ok) | median `u_rms` (ok) |"
    )
    lines = [head, "|" + "---|" * 11]
    for c, rows in results.items():
        ok = rows[rows.status == "ok"]
        counts = rows.status.value_counts()
        by = " / ".join(
            str(int(counts.get(s, 0))) for s in ("state_violation", "input_violation", "infeasible")
        )
        started = int((rows.t_fail != 0).sum())  # NaN (ok) counts as started
        lines.append(
            f"| `{c}` | {len(ok) / len(rows):.1%} ({len(ok)}/{len(rows)}) "
            f"| {len(ok) / max(started, 1):.1%} ({len(ok)}/{started}) | {by} "
            f"| {_failures(rows)} | {_fmt(rows.margin_rel_min.min())} "
            f"| {_fmt(ok.margin_rel_min.median())} | {_fmt(ok.z1_tail_max.max())} "
            f"| {_fmt(ok.z1_tail_rms.median())} | {_fmt(ok.u_abs_max.max())} "
            f"| {_fmt(ok.u_rms.median())} |"
        )
    return "\n".join(lines)


def overlap_table(results: dict[str, pd.DataFrame]) -> str:
    """Sample by sample: how many the IBLF keeps feasible and another does not, and back."""
    ok = {c: rows.status.to_numpy() == "ok" for c, rows in results.items()}
    lines = ["| samples | count |", "|---|---|"]
    a = "iblf"
    for b in results:
        if b != a:
            lines.append(f"| `{a}` ok, `{b}` not | {int((ok[a] & ~ok[b]).sum())} |")
            lines.append(f"| `{b}` ok, `{a}` not | {int((ok[b] & ~ok[a]).sum())} |")
    lines.append(f"| all ok | {int(np.logical_and.reduce(list(ok.values())).sum())} |")
    return "\n".join(lines)


def grid_area(rows: pd.DataFrame, cfg: Config) -> tuple[float, float]:
    """`(feasible fraction, feasible area)` of the grid's box (cells of equal size)."""
    frac = float((rows.status == "ok").mean())
    box = 1.0
    for spec in cfg.sweep.vary.values():
        box *= spec.high - spec.low
    return frac, frac * box


def maps_figure(maps: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    statuses = list(STATUS_COLOURS)
    cmap = ListedColormap([STATUS_COLOURS[s] for s in statuses])
    fig, axes = plt.subplots(len(maps), len(VARIANTS), figsize=(13, 3.2 * len(maps)),
                             squeeze=False, constrained_layout=True)  # fmt: skip
    for r, (plant, per) in enumerate(maps.items()):
        for c, (label, _, _) in enumerate(VARIANTS):
            rows, cfg = per[label]
            ax = axes[r][c]
            x1 = np.sort(rows.x1_0.unique())
            x2 = np.sort(rows.x2_0.unique())
            code = rows.status.map({s: i for i, s in enumerate(statuses)})
            grid = (
                pd.DataFrame({"a": rows.x1_0, "b": rows.x2_0, "v": code})
                .pivot(index="b", columns="a", values="v")
                .reindex(index=x2, columns=x1)
            )
            dx1, dx2 = (x1[1] - x1[0]) / 2, (x2[1] - x2[0]) / 2
            ax.imshow(grid.to_numpy(), origin="lower", cmap=cmap, vmin=-0.5,
                      vmax=len(statuses) - 0.5, aspect="auto", interpolation="nearest",
                      extent=(x1[0] - dx1, x1[-1] + dx1, x2[0] - dx2, x2[-1] + dx2))  # fmt: skip
            frac, area = grid_area(rows, cfg)
            ax.set_title(f"{SHORT[plant]}, {label}: {frac:.0%} ok (area {area:.2f})",
                         fontsize=9)  # fmt: skip
            ax.set_xlabel("x1(0)", fontsize=8)
            ax.set_ylabel("x2(0)", fontsize=8)
            ax.tick_params(labelsize=7)
    handles = [Patch(color=STATUS_COLOURS[s], label=s) for s in statuses]
    fig.legend(handles=handles, loc="lower center", ncol=len(statuses), fontsize=8,
               bbox_to_anchor=(0.5, -0.04))  # fmt: skip
    fig.savefig(path, dpi=72, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=512, help="Sobol samples per plant")
    ap.add_argument("--grid", type=int, default=21, help="initial-state grid points a side")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "compare")
    ap.add_argument("--figures", type=Path, default=None,
                    help="also copy the maps to DIR/compare_maps.png")  # fmt: skip
    ap.add_argument("--t-final", type=float, default=None, help="shorter runs (smoke test)")
    ap.add_argument("--report-only", action="store_true", help="tables from the folders on disk")
    args = ap.parse_args(argv)
    global T_FINAL, REPORT_ONLY
    T_FINAL, REPORT_ONLY = args.t_final, args.report_only
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    md = [
        "# Controllers on the same samples",
        "",
        f"Robustness designs: the first {args.samples} Sobol samples (seed 0) of "
        "`configs/case1_robustness.toml` and `configs/case2_robustness.toml`, 40 s each, "
        f"float32. Initial-state grids: {args.grid} x {args.grid}, 40 s each, float32 (all "
        "runs: dt = 1e-3, frozen projection). Every "
        "controller runs the same parameter values; `blf` adds `kb_i` by rule (B6), "
        "`blf-wide` takes `kb_2 = kc_2`, `kb_3 = uc`. `at t=0`: the initial state is "
        "outside the controller's domain.",
    ]
    maps: dict = {}
    for plant in PLANTS:
        results = {}
        for variant in VARIANTS:
            cfg = robustness_config(plant, variant, args.samples)
            results[variant[0]] = run(cfg, args.out / cfg.name)
        md += ["", f"## {LABEL[plant]}: robustness sweep", "", robustness_table(results)]
        md += ["", "Sample by sample:", "", overlap_table(results)]
        maps[plant] = {}
        for variant in VARIANTS:
            cfg = grid_config(plant, variant, args.grid)
            maps[plant][variant[0]] = (run(cfg, args.out / cfg.name), cfg)
        md += ["", f"## {LABEL[plant]}: initial-state grid", ""]
        md += ["| controller | feasible fraction | feasible area | box | first to cross |",
               "|---|---|---|---|---|"]  # fmt: skip
        for controller, (rows, cfg) in maps[plant].items():
            frac, area = grid_area(rows, cfg)
            box = " x ".join(f"[{s.low:g}, {s.high:g}]" for s in cfg.sweep.vary.values())
            md.append(f"| `{controller}` | {frac:.1%} | {area:.3f} | {box} | {_failures(rows)} |")
    maps_figure(maps, args.out / "maps.png")
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.out / "maps.png", args.figures / "compare_maps.png")
    if not REPORT_ONLY:
        md += ["", f"Wall time {time.perf_counter() - start:.0f} s.", ""]
    text = "\n".join(md)
    (args.out / "summary.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
