"""Figures of a sweep: worst cases against each varied parameter, scatters, heatmaps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax.config import Config
from iblf_jax.designs.vary import Range
from iblf_jax.report import save, subplots
from iblf_jax.status import OK_LABEL, StatusCode

COLOURS = {StatusCode.OK: "tab:green", StatusCode.STATE_VIOLATION: "tab:red",
           StatusCode.INPUT_VIOLATION: "tab:orange", StatusCode.INFEASIBLE: "tab:purple",
           StatusCode.NONFINITE: "black", StatusCode.MAX_STEPS: "tab:gray"}  # fmt: skip


# Fixed layouts (iblf_jax.report.MARGINS, inches): room for a suptitle above the titles,
# for a colour bar's ticks and label right of an axes, for long labels of log axes.
_SUPTITLED = {"top": 0.65}
_COLOURBAR = {"right": 0.9, "wgap": 1.5}


def _by_status(ax, rows, x, y, **kw):
    for status in StatusCode:
        g = rows[rows["status"] == status.label]
        if len(g):
            ax.scatter(g[x], g[y], s=6, alpha=0.6, color=COLOURS[status],
                       label=f"{status.label} ({len(g)})", **kw)  # fmt: skip


def _bin_worst(ax, b: pd.DataFrame, mid, metric: str) -> None:
    """The worst value of each bin as a horizontal bar across the bin."""
    ax.hlines(b[metric], b["bin_low"], b["bin_high"], color="k", lw=1.4, label="worst per bin")
    ax.plot(mid, b[metric], "k_", ms=10)


def _log_axis(cfg: Config, name: str) -> bool:
    spec = cfg.sweep.vary[name]
    return isinstance(spec, Range) and spec.scale == "log"


def worst_vs_parameter(rows: pd.DataFrame, bins: pd.DataFrame, cfg: Config, name: str):
    """Feasible fraction, worst relative margin and tail tracking error against one
    varied parameter."""
    fig, (ax_f, ax_m, ax_e) = subplots(1, 3, figsize=(15, 3.8),
                                       margins={**_SUPTITLED, "wgap": 1.3})  # fmt: skip
    b = bins[bins["parameter"] == name]
    mid = 0.5 * (b["bin_low"] + b["bin_high"])
    ax_f.hlines(b["ok_fraction"], b["bin_low"], b["bin_high"], color="tab:green", lw=2.5)
    ax_f.plot(mid, b["ok_fraction"], "o", color="tab:green", ms=4)
    ax_f.set(xlabel=name, ylabel="fraction of samples ok", ylim=(-0.03, 1.03),
             title="feasible fraction per bin")  # fmt: skip
    _by_status(ax_m, rows, name, "margin_rel_min")
    _bin_worst(ax_m, b, mid, "margin_rel_min")
    ax_m.axhline(0, color="0.5", lw=0.6)
    ax_m.set(xlabel=name, ylabel="margin_rel_min (worst relative margin)")
    ax_m.legend(fontsize=7, loc="best")
    ok = rows[rows["status"] == OK_LABEL]
    green = COLOURS[StatusCode.OK]
    ax_e.scatter(ok[name], ok["z1_tail_max"], s=6, alpha=0.6, color=green, label=OK_LABEL)
    _bin_worst(ax_e, b, mid, "z1_tail_max")
    ax_e.set(xlabel=name, ylabel="z1_tail_max (max |z1|, t >= settle)")
    if (ok["z1_tail_max"] > 0).any():
        ax_e.set_yscale("log")
    ax_e.legend(fontsize=7, loc="best")
    for ax in (ax_f, ax_m, ax_e):
        if _log_axis(cfg, name):
            ax.set_xscale("log")
    fig.suptitle(f"{cfg.name}: worst cases against {name}")
    return fig


def scatter_pair(rows: pd.DataFrame, cfg: Config, a: str, b: str):
    """Two parameters against each other, coloured by status and by the relative margin."""
    fig, (ax_s, ax_m) = subplots(1, 2, figsize=(11, 4.2),
                                 margins={**_SUPTITLED, **_COLOURBAR})  # fmt: skip
    _by_status(ax_s, rows, a, b)
    ax_s.legend(fontsize=7, loc="best")
    sc = ax_m.scatter(rows[a], rows[b], c=rows["margin_rel_min"], s=6, cmap="viridis")
    fig.colorbar(sc, ax=ax_m, label="margin_rel_min")
    for ax in (ax_s, ax_m):
        ax.set(xlabel=a, ylabel=b)
        if _log_axis(cfg, a):
            ax.set_xscale("log")
        if _log_axis(cfg, b):
            ax.set_yscale("log")
    ax_s.set_title("status")
    ax_m.set_title("worst relative margin")
    fig.suptitle(f"{cfg.name}: {a} against {b}")
    return fig


def grid_heatmap(rows: pd.DataFrame, cfg: Config, a: str, b: str):
    """A 2-D grid sweep as heatmaps of the margin and the tail error; failed cells hatched."""
    fig, axes = subplots(1, 2, figsize=(11, 4.4), margins={**_SUPTITLED, **_COLOURBAR})
    xs, ys = np.sort(rows[a].unique()), np.sort(rows[b].unique())

    def grid(values: pd.Series) -> np.ndarray:  # every cell, NaN where a metric is undefined
        table = rows.assign(v=values).pivot_table(index=b, columns=a, values="v",
                                                  aggfunc="first", dropna=False)  # fmt: skip
        return table.reindex(index=ys, columns=xs).to_numpy(dtype=float)

    ok = grid((rows["status"] == OK_LABEL).astype(float)) > 0
    for ax, metric in zip(axes, ("margin_rel_min", "z1_tail_max"), strict=True):
        shown = grid(rows[metric])
        if metric != "margin_rel_min":
            shown = np.where(ok, shown, np.nan)
        im = ax.pcolormesh(xs, ys, shown, shading="nearest")
        fig.colorbar(im, ax=ax, label=metric)
        fail = np.ma.masked_where(ok, np.ones(ok.shape))
        ax.pcolormesh(xs, ys, fail, shading="nearest", cmap="Greys",
                      vmin=0, vmax=2, alpha=0.6, hatch="xx")  # fmt: skip
        ax.set(xlabel=a, ylabel=b, title=f"{metric} (grey: failed)")
    fig.suptitle(f"{cfg.name}: grid over {a} and {b}")
    return fig


def _safe(problems: list[str], name: str, make) -> Path | None:
    """Draw one figure; a figure with nothing to show is skipped and named, never fatal."""
    try:
        return make()
    except Exception as err:  # matplotlib raises many kinds on degenerate data
        problems.append(f"{name}: {type(err).__name__}: {str(err).splitlines()[0][:120]}")
        return None


def sweep_figures(rows: pd.DataFrame, bins: pd.DataFrame, cfg: Config, out: Path) -> list[str]:
    """All sweep figures into `out`, from the rows and the summary's bin table.

    Returns the problems of the figures that had to be skipped (empty when all were drawn).
    """
    out = Path(out)
    varied = list(cfg.sweep.vary)
    problems: list[str] = []
    jobs = [(f"worst_vs_{name}.png", worst_vs_parameter, (rows, bins, cfg, name))
            for name in varied]  # fmt: skip
    if len(varied) >= 2:
        a, b = varied[0], varied[1]
        jobs.append((f"scatter_{a}_{b}.png", scatter_pair, (rows, cfg, a, b)))
        if cfg.sweep.method == "grid" and len(varied) == 2:
            jobs.append((f"heatmap_{a}_{b}.png", grid_heatmap, (rows, cfg, a, b)))
    for file, draw, args in jobs:
        _safe(problems, file, lambda draw=draw, args=args, file=file: save(draw(*args), out / file))
    return problems
