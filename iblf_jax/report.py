"""Figures of single runs (the paper's Figs. 1-13). No numerics here."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from iblf_jax.config import Config
from iblf_jax.files import write_atomic


def subplots(nrows: int = 1, ncols: int = 1, *, figsize=None, layout=None, **kw):
    """`pyplot.subplots` without pyplot: a `Figure` of its own (no global backend, no
    figure manager), so drawing never touches the process's matplotlib state."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(nrows, ncols, **kw)


def save(fig, path: Path) -> Path:
    """Save a figure atomically as PNG (a `Figure` needs no closing: nothing holds it)."""
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110, bbox_inches="tight"))
    return path


def _title(cfg: Config, what: str) -> str:
    return f"{cfg.name}: {what}"


def tracking_error_figure(traj: pd.DataFrame, cfg: Config):
    """z_1 = x_1 - y_d against t (paper Figs. 1, 6, 8, 12)."""
    fig, ax = subplots(figsize=(7, 3.2), layout="constrained")
    ax.plot(traj["t"], traj["z1"], lw=1.2)
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.axvline(cfg.simulation.settle_time, color="0.6", ls=":", lw=0.8, label="settle_time")
    ax.set(xlabel="t (s)", ylabel="$z_1 = x_1 - y_d$", title=_title(cfg, "tracking error"))
    ax.legend(loc="upper right", fontsize=8)
    return fig


def states_figure(traj: pd.DataFrame, cfg: Config):
    """x_i and u with their constraint lines (paper Figs. 2, 7, 9, 13)."""
    n = cfg.plant_model.order
    fig, axes = subplots(n + 1, 1, figsize=(7, 2.2 * (n + 1)), sharex=True, layout="constrained")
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
    fig, axes = subplots(
        len(learned), 2, figsize=(11, 2.8 * len(learned)), squeeze=False, layout="constrained"
    )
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
    fig, axes = subplots(
        len(learned), 1, figsize=(7, 2.4 * len(learned)), squeeze=False, layout="constrained"
    )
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
    fig, ax = subplots(figsize=(7, 3.2), layout="constrained")
    for i in cfg.plant_model.learned:
        ax.plot(traj["t"], traj[f"f{i}"] - traj[f"fhat{i}"], lw=1.0, label=rf"$\tilde f_{i}$")
    ax.axvline(cfg.simulation.settle_time, color="0.6", ls=":", lw=0.8)
    ax.set(xlabel="t (s)", ylabel=r"$f_i - \hat f_i$", title=_title(cfg, "NN estimation errors"))
    ax.legend(loc="upper right", fontsize=8)
    return fig


def estimate_figure(traj: pd.DataFrame, cfg: Config, i: int):
    """One uncertainty f_i and its NN estimate fhat_i (Figs. 4, 5, 11)."""
    fig, ax = subplots(figsize=(7, 3.2), layout="constrained")
    ax.plot(traj["t"], traj[f"f{i}"], lw=1.2, label=f"$f_{i}$")
    ax.plot(traj["t"], traj[f"fhat{i}"], lw=1.0, ls="--", label=rf"$\hat f_{i}$")
    ax.set(xlabel="t (s)", ylabel=f"f{i}", title=_title(cfg, f"f{i} and its NN estimate"))
    ax.legend(loc="upper right", fontsize=8)
    return fig
