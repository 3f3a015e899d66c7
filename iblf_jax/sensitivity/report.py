"""The indices as a markdown table and a bar figure with their confidence intervals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax.sensitivity.analysis import CONF_LEVEL, OUTPUTS


def _cell(v: float, conf: float) -> str:
    return "—" if not np.isfinite(v) else f"{v:.3f} ± {conf:.3f}"


def markdown(indices: pd.DataFrame, *, title: str, lines_before: list[str] = ()) -> str:
    """One table per output, parameters by decreasing total index."""
    pct = round(100 * CONF_LEVEL)
    lines = [f"# {title}", "", *lines_before]
    lines += [
        f"First-order `S1` and total `ST` Sobol' indices with {pct} % bootstrap intervals "
        "(`±` half-widths). `S1`: the share of the output's variance a parameter explains "
        "alone; `ST`: with all its interactions. A failed sample counts as: "
        + "; ".join(f"`{k}` {v}" for k, v in OUTPUTS.items())
        + ".",
    ]
    for name, g in indices.groupby("output", sort=False):
        g = g.sort_values("ST", ascending=False)
        head = f"## `{name}` (mean {g['mean'].iloc[0]:.4g}, variance {g['variance'].iloc[0]:.4g})"
        lines += ["", head, ""]
        if g["variance"].iloc[0] == 0:
            lines += ["Constant over the design: no indices.", ""]
            continue
        lines += ["| parameter | S1 | ST |", "|---|---|---|"]
        lines += [f"| {r.parameter} | {_cell(r.S1, r.S1_conf)} | {_cell(r.ST, r.ST_conf)} |"
                  for r in g.itertuples()]  # fmt: skip
        lines += ["", f"Sum of `S1`: {g['S1'].sum():.3f} (1 for a purely additive output)."]
    return "\n".join(lines) + "\n"


def figure(indices: pd.DataFrame, path: Path, *, title: str = "") -> Path:
    """Horizontal bars of `S1` and `ST` per parameter and output, with their intervals."""
    from iblf_jax.files import write_atomic
    from iblf_jax.report import subplots

    outputs = list(dict.fromkeys(indices["output"]))
    params = list(dict.fromkeys(indices["parameter"]))
    size = (3.2 * len(outputs), 0.32 * len(params) + 1.4)
    fig, axes = subplots(1, len(outputs), figsize=size, sharey=True, squeeze=False)
    y = np.arange(len(params))
    for ax, name in zip(axes[0], outputs, strict=True):
        g = indices[indices["output"] == name].set_index("parameter").loc[params]
        ax.barh(y - 0.2, g["S1"], 0.4, xerr=g["S1_conf"], label="first order S1",
                color="tab:blue", error_kw={"lw": 0.8})  # fmt: skip
        ax.barh(y + 0.2, g["ST"], 0.4, xerr=g["ST_conf"], label="total ST",
                color="tab:orange", error_kw={"lw": 0.8})  # fmt: skip
        ax.axvline(0, color="k", lw=0.5)
        ax.set_title(name, fontsize=9)
        ax.set_xlim(-0.1, 1.05)
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(y, params, fontsize=8)
    axes[0][0].invert_yaxis()
    axes[0][-1].legend(fontsize=7, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    return path
