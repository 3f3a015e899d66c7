"""`iblf reproduce`: the paper's four runs, Figs. 1-13 and the claim table (docs/design.md §2.4)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from iblf_jax import report
from iblf_jax.config import Config, parse_config
from iblf_jax.files import write_text_atomic
from iblf_jax.run import OUTPUTS, simulate_into
from iblf_jax.status import OK_LABEL
from iblf_jax.sweep.store import owned_output

# The plants' defaults are the paper's values, so each run only names what differs.
PAPER_RUNS = {
    "case1": {"plant": "case1", "params": {}, "simulation": {"settle_time": 15.0}},
    "case1_disturbed": {
        "plant": "case1",
        "params": {"d_amp": 0.2, "d_freq": 0.2, "d_phase": 0.0},
        "simulation": {"settle_time": 15.0},
    },
    "case2": {"plant": "manipulator", "params": {}, "simulation": {"settle_time": 2.0}},
    "case2_disturbed": {
        "plant": "manipulator",
        "params": {"d_amp": -0.5, "d_freq": 0.2, "d_phase": 0.0},
        "simulation": {"settle_time": 2.0},
    },
}


def paper_config(run: str) -> Config:
    """The config of one of the paper's runs (`case1`, `case1_disturbed`, `case2`, ...)."""
    raw = PAPER_RUNS[run]
    return parse_config({"name": run, **raw, "simulation": {"t_final": 40.0, **raw["simulation"]}})


# (figure number, run, kind, argument): the paper's Figs. 1-13, same quantities and axes.
PAPER_FIGURES = [
    (1, "case1", "z1", None), (2, "case1", "states", None), (3, "case1", "nn_error", None),
    (4, "case1", "estimate", 1), (5, "case1", "estimate", 2),
    (6, "case1_disturbed", "z1", None), (7, "case1_disturbed", "states", None),
    (8, "case2", "z1", None), (9, "case2", "states", None), (10, "case2", "nn_error", None),
    (11, "case2", "estimate", 2),
    (12, "case2_disturbed", "z1", None), (13, "case2_disturbed", "states", None),
]  # fmt: skip

_MAKERS = {
    "z1": report.tracking_error_figure,
    "states": report.states_figure,
    "nn_error": report.nn_error_figure,
    "estimate": report.estimate_figure,
}


@dataclass(frozen=True)
class Claim:
    run: str
    text: str  # the paper's claim
    measured: str
    holds: bool


def _constraints(row: dict) -> tuple[str, bool]:
    holds = row["status"] == OK_LABEL and row["margin_rel_min"] > 0
    text = f"status {row['status']}, smallest relative margin {row['margin_rel_min']:.3f}"
    return text, holds


def claims(rows: dict[str, dict]) -> list[Claim]:
    """Each claim of docs/design.md §2.4 beside its measured value. Nothing is tuned towards it."""
    out = []
    for run, bound_z, bound_f, settle in (("case1", 0.015, 0.01, 15), ("case2", 0.03, 0.12, 2)):
        r = rows[run]
        out.append(Claim(run, f"|z1| < {bound_z} for t >= {settle} s",
                         f"max |z1| over t >= {settle} s = {r['z1_tail_max']:.4g}",
                         r["z1_tail_max"] < bound_z))  # fmt: skip
        out.append(Claim(run, "constraints hold", *_constraints(r)))
        errs = {k: v for k, v in r.items() if k.startswith("f_err") and k.endswith("_tail_max")}
        worst = max(errs.values())
        out.append(Claim(run, f"NN errors <= {bound_f} for t >= {settle} s",
                         ", ".join(f"max |f{k[5:-9]} - fhat{k[5:-9]}| = {v:.4g}"
                                   for k, v in errs.items()),
                         worst <= bound_f))  # fmt: skip
        d = rows[f"{run}_disturbed"]
        text, holds = _constraints(d)
        out.append(Claim(f"{run}_disturbed", "tracks without violating constraints",
                         f"{text}; max |z1| over t >= {settle} s = {d['z1_tail_max']:.4g} "
                         f"(judged against the nominal bound {bound_z})",
                         holds and d["z1_tail_max"] < bound_z))  # fmt: skip
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def claims_markdown(items: list[Claim], timings: dict[str, float]) -> str:
    lines = [
        "# Claims of the paper, as measured by `iblf reproduce`",
        "",
        "Fixed-step RK4, dt = 1e-3, float64, frozen projection (docs/design.md §1.9); 40 s each.",
        "'NN error' is f_i - fhat_i along the trajectory. A claim that does not reproduce",
        "is reported as such.",
        "",
        "| run | claim in the paper | measured | reproduced |",
        "|---|---|---|---|",
    ]
    for c in items:
        verdict = "yes" if c.holds else "**no**"
        lines.append(f"| {c.run} | {_cell(c.text)} | {_cell(c.measured)} | {verdict} |")
    lines += ["", "Wall time per run (s), compile included: "
              + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()), ""]  # fmt: skip
    return "\n".join(lines)


def reproduce(out: str | Path = "results/reproduce", quiet: bool = False, *,
              overwrite: bool = False) -> Path:  # fmt: skip
    """Run the paper's four simulations; write per-run outputs, Figs. 1-13, `claims.md`.

    The command owns `out` while it writes (the owner lock `out/.lock`). A non-empty `out`
    needs `overwrite`, which replaces only what `reproduce` writes.
    """
    outputs = ("claims.md", "figures/*.png", *(f"{run}/{p}" for run in PAPER_RUNS for p in OUTPUTS))
    with owned_output(out, outputs, overwrite, "iblf reproduce", "reproduce the paper's runs"):
        return _reproduce(Path(out), quiet)


def _reproduce(out: Path, quiet: bool) -> Path:
    rows, trajs, cfgs, timings = {}, {}, {}, {}
    for run in PAPER_RUNS:
        cfg = paper_config(run)
        start = time.perf_counter()
        result = simulate_into(cfg, out / run)
        rows[run], trajs[run] = result.metrics, result.trajectory
        timings[run] = time.perf_counter() - start
        cfgs[run] = cfg
        if not quiet:
            print(f"{run}: {rows[run]['status']}, max |z1| tail {rows[run]['z1_tail_max']:.4g}"
                  f" ({timings[run]:.1f} s)")  # fmt: skip
    figdir = out / "figures"
    for number, run, kind, arg in PAPER_FIGURES:
        make = _MAKERS[kind]
        fig = make(trajs[run], cfgs[run], arg) if arg is not None else make(trajs[run], cfgs[run])
        fig.axes[0].set_title(f"Fig. {number}: " + fig.axes[0].get_title())
        report.save(fig, figdir / f"fig{number:02d}_{run}_{kind}{arg or ''}.png")
    items = claims(rows)
    path = write_text_atomic(out / "claims.md", claims_markdown(items, timings))
    if not quiet:
        print(path.read_text())
    return out
