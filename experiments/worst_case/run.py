"""The worst-case study of the main job's box: searches against a random reference sweep.

Reads the reference sweep (`iblf sweep configs/case1_search.toml`) and the search folders
of the two objectives (docs/studies/worst-case.md shows the `iblf search` lines), prints
the comparison in markdown and draws the figure into `--out` (and `--figures DIR`, the
study page's figure: `--figures docs/figures`):

    python experiments/worst_case/run.py --ref results/case1_search_ref40 \
        --margin results/case1_search/margin40_cmaes results/case1_search/margin40_gradient \
        --tail results/case1_search/tail40_cmaes results/case1_search/tail40_gradient

Random's best-so-far at `n` simulations is the median, over the disjoint blocks of `n`
samples of the reference (in sample order), of each block's worst feasible value: what a
random search of budget `n` finds, without running one.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax.search.objective import FAIL_VALUE
from iblf_jax.sweep.store import Store

MARKS = (256, 1024, 4096, 16384)
STUDIES = {  # objective column, its direction, the figure's label
    "margin": ("margin_rel_min", "min", "smallest margin_rel_min among ok samples"),
    "tail": ("z1_tail_max", "max", "largest tail max|z1| among ok samples"),
}


def reference(folder: Path) -> pd.DataFrame:
    """The reference rows (status and both metrics), in sample order."""
    cols = ["sample_id", "status", "margin_rel_min", "z1_tail_max"]
    rows = Store(folder).read_rows(columns=cols)
    return rows.sort_values("sample_id", ignore_index=True)


def worst_feasible(rows: pd.DataFrame, metric: str, direction: str) -> np.ndarray:
    """Per sample, the value to minimise (negated for `max`); failed samples are `inf`."""
    sign = 1.0 if direction == "min" else -1.0
    v = sign * rows[metric].to_numpy(np.float64)
    return np.where(rows.status.to_numpy() == "ok", v, np.inf)


def random_curve(values: np.ndarray, n: int) -> np.ndarray:
    """Per disjoint block of `n` samples, its best value (minimised)."""
    k = len(values) // n
    return values[: k * n].reshape(k, n).min(axis=1)


def search_history(folders) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(Path(f) / "history.parquet") for f in folders])


def study_table(name, ref_values, hist, direction) -> list[str]:
    sign = 1.0 if direction == "min" else -1.0
    target = ref_values.min()
    first = int(np.argmin(ref_values)) + 1
    lines = [
        f"### {name}: reference worst {sign * target:.4g} (first at random sample {first} "
        f"of {len(ref_values)})",
        "",
        "| method | "
        + " | ".join(f"at {m}" for m in MARKS)
        + " | reached | sims needed (per trial) |",
        "|---|" + "---|" * (len(MARKS) + 2),
    ]
    cells = []
    for m in MARKS:
        blocks = random_curve(ref_values, m)
        cells.append(f"{sign * np.median(blocks):.4g} ({len(blocks)} blocks)")
    lines.append("| random (reference blocks) | " + " | ".join(cells) + " | | |")
    for method, g in hist.groupby("method", sort=False):
        trials = [t.objective.to_numpy() for _, t in g.groupby("trial")]
        needed = [int(np.flatnonzero(t <= target)[0]) + 1 if (t <= target).any() else None
                  for t in trials]  # fmt: skip
        cells = []
        for m in MARKS:
            # a trial that stopped on reaching the target keeps its value; one whose
            # budget ended before m says nothing about m
            stopped = [n is not None and len(t) < m for t, n in zip(trials, needed, strict=True)]
            if any(len(t) < m and not s for t, s in zip(trials, stopped, strict=True)):
                cells.append("-")
                continue
            at = [t[:m].min() for t in trials]
            cells.append(f"{sign * np.median(at):.4g}" + (" (stopped)" if any(stopped) else ""))
        reached = sum(n is not None for n in needed)
        per = ", ".join(str(n) if n else "-" for n in needed)
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {reached}/{len(trials)} | {per} |")
    return lines


def figure(studies, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(studies), figsize=(11, 4.2))
    for ax, (name, (values, hist)) in zip(axes, studies.items(), strict=True):
        _, direction, label = STUDIES[name]
        sign = 1.0 if direction == "min" else -1.0
        ns = np.unique(np.geomspace(16, len(values) // 4, 40).astype(int))
        q = np.array([np.percentile(random_curve(values, n), [25, 50, 75]) for n in ns])
        (line,) = ax.plot(ns, sign * q[:, 1], "k", label="random (blocks of the reference)")
        ax.fill_between(ns, sign * q[:, 0], sign * q[:, 2], color="k", alpha=0.15, lw=0)
        for method, g in hist.groupby("method", sort=False):
            # a best-so-far that is still a failed sample is not drawn
            g = g.assign(best_so_far=g.best_so_far.where(g.best_so_far < FAIL_VALUE))
            wide = g.pivot(index="simulation", columns="trial", values="best_so_far").ffill()
            with warnings.catch_warnings():  # all-NaN rows before the first feasible sample
                warnings.simplefilter("ignore", RuntimeWarning)
                qq = np.nanpercentile(wide.to_numpy(), [25, 50, 75], axis=1)
            x = wide.index.to_numpy()
            (line,) = ax.plot(x, sign * qq[1], label=f"{method} (median of trials)")
            ax.fill_between(x, sign * qq[0], sign * qq[2], color=line.get_color(), alpha=0.2, lw=0)
        ax.axhline(sign * values.min(), color="k", ls=":", lw=1, label="worst of 10^5 random")
        ax.set_xscale("log")
        if direction == "min":
            ax.set_yscale("log")
        ax.set_xlabel("simulations")
        ax.set_title(label, fontsize=10)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", type=Path, required=True)
    ap.add_argument("--margin", nargs="+", required=True)
    ap.add_argument("--tail", nargs="+", required=True)
    ap.add_argument("--out", type=Path, default=Path("results/case1_search"),
                    help="where the figure case1_search.png is drawn")  # fmt: skip
    ap.add_argument("--figures", type=Path, default=None,
                    help="also copy the figure to DIR/case1_search.png")  # fmt: skip
    args = ap.parse_args(argv)
    rows = reference(args.ref)
    ok = (rows.status == "ok").mean()
    print(f"reference: {len(rows)} samples, {ok:.1%} ok")
    studies = {}
    for name, folders in (("margin", args.margin), ("tail", args.tail)):
        metric, direction, _ = STUDIES[name]
        values, hist = worst_feasible(rows, metric, direction), search_history(folders)
        print("\n".join(["", *study_table(name, values, hist, direction)]))
        studies[name] = (values, hist)
    args.out.mkdir(parents=True, exist_ok=True)
    figure(studies, args.out / "case1_search.png")
    print(f"\nwrote {args.out / 'case1_search.png'}")
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.out / "case1_search.png", args.figures / "case1_search.png")
        print(f"copied it to {args.figures / 'case1_search.png'}")


if __name__ == "__main__":
    try:
        main()
    except (ValueError, OSError, KeyError) as err:  # a missing folder or file: one line, 2
        text = str(err)
        if isinstance(err, OSError) and err.filename is not None:
            text = f"{err.filename}: {err.strerror}"
        elif isinstance(err, FileNotFoundError):
            text = f"no such file: {err}"
        print(f"experiments/worst_case/run.py: error: {text}", file=sys.stderr)
        sys.exit(2)
