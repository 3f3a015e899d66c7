"""Worst-case tables of a sweep folder: `DIR/summary.md`, `summary.parquet`, `summary_bins.parquet`.

Works on a partly finished sweep: it reads whatever parts are on disk.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.config import Config, load_config
from iblf_jax.files import write_atomic, write_text_atomic
from iblf_jax.sweep.runner import read_rows, sample_count
from iblf_jax.sweep.sampling import Choice, Range

N_BINS = 8


@dataclass(frozen=True)
class Summary:
    markdown: str
    worst: pd.DataFrame  # one row per metric: its worst value and the sample behind it
    bins: pd.DataFrame  # per varied parameter and bin: counts, feasibility, worst values
    rows: pd.DataFrame  # the sample rows read


def is_margin(metric: str) -> bool:
    """Margins are worst at their minimum, over all samples; errors at their maximum, over
    the samples that stayed `ok` (a failed sample's tracking error says little)."""
    return metric.startswith("margin_")


def worst_table(rows: pd.DataFrame, cfg: Config) -> pd.DataFrame:
    """For every metric: the worst value, the sample that produced it and its parameters."""
    ok = rows["status"] == "ok"
    varied = list(cfg.sweep.vary)
    out = []
    for metric in mt.metric_names(cfg.plant_model):
        pool = rows if is_margin(metric) else rows[ok]
        values = pool[metric].dropna()
        rec = {"metric": metric, "worst": np.nan, "over": "all" if is_margin(metric) else "ok"}
        if len(values):
            idx = values.idxmin() if is_margin(metric) else values.idxmax()
            best = rows.loc[idx]
            rec.update(worst=float(best[metric]), sample_id=int(best["sample_id"]),
                       status=best["status"], fail_var=best["fail_var"])  # fmt: skip
            rec.update({p: float(best[p]) for p in varied})
        out.append(rec)
    return pd.DataFrame(out)


def _edges(spec, values: pd.Series) -> np.ndarray | None:
    if isinstance(spec, Choice) or (isinstance(spec, Range) and spec.count is not None):
        return None  # one bin per distinct value
    if spec.scale == "log":
        return np.geomspace(spec.low, spec.high, N_BINS + 1)
    return np.linspace(spec.low, spec.high, N_BINS + 1)


def bins_table(rows: pd.DataFrame, cfg: Config) -> pd.DataFrame:
    """Per varied parameter and bin: where the controller breaks and how it tracks."""
    out = []
    for name, spec in cfg.sweep.vary.items():
        edges = _edges(spec, rows[name])
        if edges is None:
            keys = rows[name]
            groups = [(v, v, rows[keys == v]) for v in sorted(keys.unique())]
        else:
            which = np.clip(np.searchsorted(edges, rows[name], side="right") - 1, 0, N_BINS - 1)
            groups = [(edges[b], edges[b + 1], rows[which == b]) for b in range(N_BINS)]
        for low, high, g in groups:
            ok = g[g["status"] == "ok"]
            failed = g[g["status"] != "ok"]
            out.append({
                "parameter": name, "bin_low": float(low), "bin_high": float(high),
                "samples": len(g), "ok_fraction": len(ok) / len(g) if len(g) else np.nan,
                "margin_rel_min": g["margin_rel_min"].min(),
                "z1_tail_max": ok["z1_tail_max"].max(), "z1_tail_rms_max": ok["z1_tail_rms"].max(),
                "first_to_fail": failed["fail_var"].mode().iloc[0] if len(failed) else "",
            })  # fmt: skip
    return pd.DataFrame(out)


def _fmt(v) -> str:
    if isinstance(v, float | np.floating):
        return "nan" if not np.isfinite(v) else f"{v:.4g}"
    return str(v)


def _md_table(frame: pd.DataFrame) -> list[str]:
    cols = list(frame.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in frame.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    return lines


def markdown(rows: pd.DataFrame, cfg: Config, worst: pd.DataFrame, bins: pd.DataFrame) -> str:
    total = sample_count(cfg)
    counts = rows["status"].value_counts()
    ok = int(counts.get("ok", 0))
    lines = [f"# Sweep `{cfg.name}`: worst cases", ""]
    if len(rows) < total:
        lines += [f"**Partial sweep: {len(rows)} of {total} samples on disk.**", ""]
    lines += [
        f"{len(rows)} samples, plant `{cfg.plant}`, method `{cfg.sweep.method}`, "
        f"dt = {cfg.simulation.dt:g}, t_final = {cfg.simulation.t_final:g} s, "
        f"settle_time = {cfg.simulation.settle_time:g} s, {cfg.simulation.dtype}.",
        "",
        "| status | samples | fraction |",
        "|---|---|---|",
    ]
    for status in mt.STATUSES:
        c = int(counts.get(status, 0))
        lines.append(f"| {status} | {c} | {c / len(rows):.3f} |")
    lines += ["", f"Feasible (status ok) fraction: **{ok / len(rows):.3f}**.", ""]
    failed = rows[rows["status"] != "ok"]
    if len(failed):
        fv = failed["fail_var"].value_counts()
        lines += ["First quantity to cross, among failed samples: "
                  + ", ".join(f"`{k}` {v}" for k, v in fv.items()) + ".", ""]  # fmt: skip
    lines += [
        "## Worst value of each metric",
        "",
        "Margins (`margin_*`, bound minus |value|) are worst at their minimum over all "
        "samples, up to the failure of a failed one; errors and efforts are worst at their "
        "maximum over the samples that stayed `ok`. Re-run a row alone with "
        "`iblf simulate DIR/config.toml --set NAME=VALUE ...` using its parameters.",
        "",
    ]
    lines += _md_table(worst)
    for name in cfg.sweep.vary:
        lines += ["", f"## By `{name}`", ""]
        lines += _md_table(bins[bins["parameter"] == name].drop(columns="parameter"))
    return "\n".join(lines) + "\n"


def summarize(out: str | Path, figures: bool = True) -> Summary:
    """Worst-case tables (and figures) of the sweep in `out`; works on a partial sweep."""
    out = Path(out)
    if not (out / "config.toml").is_file():
        raise ValueError(f"{out}: not a sweep folder (no config.toml)")
    cfg = load_config(out / "config.toml")
    rows = read_rows(out)
    worst = worst_table(rows, cfg)
    bins = bins_table(rows, cfg)
    text = markdown(rows, cfg, worst, bins)
    write_text_atomic(out / "summary.md", text)
    write_atomic(out / "summary.parquet", lambda f: worst.to_parquet(f, index=False))
    write_atomic(out / "summary_bins.parquet", lambda f: bins.to_parquet(f, index=False))
    if figures:
        from iblf_jax.sweep.figures import sweep_figures

        sweep_figures(rows, cfg, out / "figures")
    return Summary(text, worst, bins, rows)
