"""Figures of single runs (the paper's Figs. 1-13). No numerics here."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from iblf_jax.config import Config
from iblf_jax.files import write_atomic

# Margins and gaps between axes, in inches: a fixed layout, set once when the figure is
# made. Constrained layout searched every text's extent at each draw (and `bbox_inches=
# "tight"` drew twice), which cost more than the drawing itself.
MARGINS = {"left": 0.8, "right": 0.2, "bottom": 0.55, "top": 0.4, "wgap": 0.85, "hgap": 0.6}
SCILIMITS = (-3, 4)  # tick labels outside 1e-3..1e4 in scientific notation: they fit the margins


def subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, layout=None, margins=None, **kw):
    """`pyplot.subplots` without pyplot: a `Figure` of its own (no global backend, no
    figure manager), so drawing never touches the process's matplotlib state. `margins`
    (inches, the keys of `MARGINS`, `{}` for all the defaults) fixes the layout."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout=layout)
    axes = fig.subplots(nrows, ncols, **kw)
    if margins is not None:
        fixed_layout(fig, nrows, ncols, **{**MARGINS, **margins})
        for ax in fig.axes:  # short tick labels: 1e-4 as "1" and an offset "1e-4", not "0.0001"
            ax.ticklabel_format(scilimits=SCILIMITS)
    return fig, axes


def fixed_layout(fig, nrows, ncols, *, left, right, bottom, top, wgap, hgap) -> None:
    """Place a grid of `nrows x ncols` axes with margins and gaps given in inches."""
    width, height = fig.get_size_inches()
    axes_w = (width - left - right - (ncols - 1) * wgap) / ncols
    axes_h = (height - bottom - top - (nrows - 1) * hgap) / nrows
    fig.subplots_adjust(left=left / width, right=1 - right / width, bottom=bottom / height,
                        top=1 - top / height, wspace=wgap / axes_w,
                        hspace=hgap / axes_h)  # fmt: skip


def save(fig, path: Path) -> Path:
    """Save a figure atomically as PNG, drawn once at its fixed layout (a `Figure` needs
    no closing: nothing holds it)."""
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    return path


def _title(cfg: Config, what: str) -> str:
    return f"{cfg.name}: {what}"


def tracking_error_figure(traj: pd.DataFrame, cfg: Config):
    """z_1 = x_1 - y_d against t (paper Figs. 1, 6, 8, 12)."""
    fig, ax = subplots(figsize=(7, 3.2), margins={})
    ax.plot(traj["t"], traj["z1"], lw=1.2)
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.axvline(cfg.simulation.settle_time, color="0.6", ls=":", lw=0.8, label="settle_time")
    ax.set(xlabel="t (s)", ylabel="$z_1 = x_1 - y_d$", title=_title(cfg, "tracking error"))
    ax.legend(loc="upper right", fontsize=8)
    return fig


def states_figure(traj: pd.DataFrame, cfg: Config):
    """x_i and u with their constraint lines (paper Figs. 2, 7, 9, 13)."""
    n = cfg.plant_model.order
    fig, axes = subplots(n + 1, 1, figsize=(7, 2.2 * (n + 1)), sharex=True,
                         margins={"hgap": 0.15})  # fmt: skip
    for i in range(n + 1):
        ax = axes[i]
        col, bound = (f"x{i + 1}", cfg.params[f"kc{i + 1}"]) if i < n else ("u", cfg.params["uc"])
        ax.plot(traj["t"], traj[col], lw=1.2, label=col)
        if i == 0:
            ax.plot(traj["t"], traj["yd"], lw=1.0, ls="--", label="$y_d$")
        for s in (-1, 1):
            ax.axhline(s * bound, color="tab:red", lw=0.9, ls="--")
        ax.set_ylabel(col)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title(_title(cfg, "states and input with their constraints"))
    axes[-1].set_xlabel("t (s)")
    return fig


def estimates_figure(traj: pd.DataFrame, cfg: Config):
    """f_i against fhat_i (Figs. 4, 5, 11) and the NN errors f_i - fhat_i (Figs. 3, 10)."""
    learned = cfg.plant_model.learned
    fig, axes = subplots(len(learned), 2, figsize=(11, 2.8 * len(learned)), squeeze=False,
                         margins={})  # fmt: skip
    for row, i in enumerate(learned):
        ax, ax_err = axes[row]
        ax.plot(traj["t"], traj[f"f{i}"], lw=1.2, label=f"$f_{i}$")
        ax.plot(traj["t"], traj[f"fhat{i}"], lw=1.0, ls="--", label=rf"$\hat f_{i}$")
        ax.set(ylabel=f"f{i}", xlabel="t (s)")
        ax.legend(loc="upper right", fontsize=8)
        ax_err.plot(traj["t"], traj[f"f{i}"] - traj[f"fhat{i}"], lw=1.0)
        ax_err.axvline(cfg.simulation.settle_time, color="0.6", ls=":", lw=0.8)
        ax_err.set(ylabel=rf"$f_{i} - \hat f_{i}$", xlabel="t (s)")
    axes[0, 0].set_title(_title(cfg, "uncertainty and NN estimate"))
    axes[0, 1].set_title("NN estimation error")
    return fig


def weights_figure(traj: pd.DataFrame, cfg: Config):
    """|theta_i| against its projection bound c_theta_i."""
    learned = cfg.plant_model.learned
    fig, axes = subplots(len(learned), 1, figsize=(7, 2.4 * len(learned)), squeeze=False,
                         margins={"hgap": 0.35})  # fmt: skip
    for row, i in enumerate(learned):
        ax = axes[row, 0]
        ax.plot(traj["t"], traj[f"theta{i}_norm"], lw=1.2, label=rf"$|\hat\theta_{i}|$")
        ax.axhline(cfg.params[f"c_theta{i}"], color="tab:red", ls="--", lw=0.9,
                   label=rf"$c_{{\theta {i}}}$")  # fmt: skip
        ax.set(ylabel=f"|theta{i}|")
        ax.legend(loc="lower right", fontsize=8)
    axes[0, 0].set_title(_title(cfg, "weight norms and their bounds"))
    axes[-1, 0].set_xlabel("t (s)")
    return fig


FIGURES = {
    "tracking_error": tracking_error_figure,
    "states_input": states_figure,
    "nn_estimates": estimates_figure,
    "weights": weights_figure,
}


def single_run_figures(traj: pd.DataFrame, cfg: Config, out: Path) -> list[Path]:
    """All four figures of one run as `out/NAME.png`."""
    paths = []
    for name, make in FIGURES.items():
        if name in ("nn_estimates", "weights") and not cfg.plant_model.learned:
            continue
        paths.append(save(make(traj, cfg), Path(out) / f"{name}.png"))
    return paths


def nn_error_figure(traj: pd.DataFrame, cfg: Config):
    """The NN estimation errors f_i - fhat_i of every learned step (Figs. 3, 10)."""
    fig, ax = subplots(figsize=(7, 3.2), margins={})
    for i in cfg.plant_model.learned:
        ax.plot(traj["t"], traj[f"f{i}"] - traj[f"fhat{i}"], lw=1.0, label=rf"$\tilde f_{i}$")
    ax.axvline(cfg.simulation.settle_time, color="0.6", ls=":", lw=0.8)
    ax.set(xlabel="t (s)", ylabel=r"$f_i - \hat f_i$", title=_title(cfg, "NN estimation errors"))
    ax.legend(loc="upper right", fontsize=8)
    return fig


def estimate_figure(traj: pd.DataFrame, cfg: Config, i: int):
    """One uncertainty f_i and its NN estimate fhat_i (Figs. 4, 5, 11)."""
    fig, ax = subplots(figsize=(7, 3.2), margins={})
    ax.plot(traj["t"], traj[f"f{i}"], lw=1.2, label=f"$f_{i}$")
    ax.plot(traj["t"], traj[f"fhat{i}"], lw=1.0, ls="--", label=rf"$\hat f_{i}$")
    ax.set(xlabel="t (s)", ylabel=f"f{i}", title=_title(cfg, f"f{i} and its NN estimate"))
    ax.legend(loc="upper right", fontsize=8)
    return fig
