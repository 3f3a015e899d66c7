"""The figures of a run and of a sweep, drawn at a fixed layout (no layout search per draw).

Each figure is written as a PNG of exactly its size in inches times the dpi (nothing
cropped), and its layout holds: every piece of text (titles, labels, tick labels,
legends, colour bars) lies inside the canvas and outside every other axes. The data are
synthetic (no simulation): long-labelled log axes, negative values, failed samples.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from iblf_jax import report
from iblf_jax.config import load_config, parse_config
from iblf_jax.designs.sampling import draw_samples
from iblf_jax.sweep import figures
from iblf_jax.sweep.summary import bins_table

REPO = Path(__file__).resolve().parents[1]
DPI = 110  # report.save


def trajectory(cfg, points: int = 4001) -> pd.DataFrame:
    """A trajectory table with every column the run figures draw, over 40 s."""
    t = np.linspace(0.0, 40.0, points)
    n = cfg.plant_model.order
    cols = {"t": t, "yd": 0.5 * np.sin(0.2 * t), "u": -3.0 + 0.01 * t**2}
    for i in range(1, n + 1):
        cols[f"x{i}"] = 0.5 * np.sin(0.2 * t + i) * np.exp(-t / 30)
        cols[f"f{i}"] = 1e3 * np.cos(t / i)
        cols[f"fhat{i}"] = 1e3 * np.cos(t / i) + 50 * np.sin(3 * t)
        cols[f"theta{i}_norm"] = 1 - np.exp(-t)
    for i in range(1, n + 2):
        cols[f"z{i}"] = 1e-4 * np.sin(t)
    return pd.DataFrame(cols)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


def check_layout(fig, path: Path) -> None:
    """Written at its full size; each axes with all it draws (labels, tick labels, title,
    legend) on the canvas and off every other axes, the figure's title too (boxes in
    figure fractions, after a draw on an Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.transforms import Bbox

    width, height = (round(v * DPI) for v in fig.get_size_inches())
    assert png_size(path) == (width, height), path.name
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer, to_fraction = canvas.get_renderer(), fig.transFigure.inverted()
    drawn = {ax: ax.get_tightbbox(renderer).transformed(to_fraction) for ax in fig.axes}
    px = Bbox([[1 / width, 1 / height], [-1 / width, -1 / height]])  # one pixel in, each side
    frames = {ax: Bbox(ax.get_window_extent(renderer).transformed(to_fraction).get_points()
                       + px.get_points()) for ax in fig.axes}  # fmt: skip
    titles = [t.get_window_extent(renderer).transformed(to_fraction) for t in fig.texts]
    for i, box in enumerate([*drawn.values(), *titles]):
        assert box.x0 >= -1e-3 and box.y0 >= -1e-3, (path.name, i, box)
        assert box.x1 <= 1 + 1e-3 and box.y1 <= 1 + 1e-3, (path.name, i, box)
    for ax, box in drawn.items():
        for other, frame in frames.items():
            assert other is ax or not box.overlaps(frame), (path.name, ax.get_ylabel(), "on",
                                                            other.get_ylabel())  # fmt: skip
    for title in titles:
        assert not any(title.overlaps(box) for box in drawn.values()), path.name


@pytest.fixture
def saved(monkeypatch):
    """Every figure saved through `report.save` (the run's and the sweep's), with its path."""
    figs, original = [], report.save

    def save(fig, path):
        figs.append((fig, original(fig, path)))
        return path

    monkeypatch.setattr(report, "save", save)  # single_run_figures calls it by this name
    monkeypatch.setattr(figures, "save", save)  # sweep_figures by its own import
    return figs


@pytest.mark.parametrize("config", ["case1_paper", "case2_paper"])
def test_the_run_figures_are_written_whole_at_their_fixed_layout(tmp_path, config, saved):
    cfg = load_config(REPO / "configs" / f"{config}.toml")
    written = report.single_run_figures(trajectory(cfg), cfg, tmp_path)
    names = sorted(f"{name}.png" for name in report.FIGURES)  # both plants learn: all four
    assert sorted(p.name for p in written) == sorted(p.name for p in tmp_path.iterdir()) == names
    assert [path for _, path in saved] == written
    for fig, path in saved:
        check_layout(fig, path)


def sweep_rows(cfg, seed: int = 0) -> pd.DataFrame:
    """Rows of the config's grid sweep, a third of them failed (NaN tail metrics)."""
    rng = np.random.default_rng(seed)
    grid = draw_samples(dict(cfg.sweep.vary), "grid", None, seed)
    n = len(next(iter(grid.values())))
    status = np.where(np.arange(n) % 3 == 2, "state_violation", "ok")
    tail = np.where(status == "ok", 10.0 ** rng.uniform(-1.15, -0.95, n), np.nan)  # 9e-2 labels
    fail_var = np.where(status == "ok", "", "x1")
    return pd.DataFrame({"sample_id": np.arange(n), **grid, "status": status, "fail_var": fail_var,
                         "margin_rel_min": rng.uniform(-0.2, 0.9, n),
                         "z1_tail_max": tail, "z1_tail_rms": tail / 2})  # fmt: skip


def test_the_sweep_figures_are_written_whole_at_their_fixed_layout(tmp_path, saved):
    raw = {"name": "grid", "plant": "case1", "params": {"yd_amp": 0.2},
           "simulation": {"t_final": 1.0, "settle_time": 0.5},
           "sweep": {"method": "grid", "vary": {"kc1": {"values": [0.5, 0.8, 1.2]},
                                                "tau1": {"low": 1e-3, "high": 1.0, "count": 4,
                                                         "scale": "log"}}}}  # fmt: skip
    cfg = parse_config(raw)
    rows = sweep_rows(cfg)
    bins = bins_table(rows, cfg)
    assert figures.sweep_figures(rows, bins, cfg, tmp_path) == []
    names = ["worst_vs_kc1.png", "worst_vs_tau1.png", "scatter_kc1_tau1.png",
             "heatmap_kc1_tau1.png"]  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)
    assert [path.name for _, path in saved] == names
    for fig, path in saved:
        check_layout(fig, path)
