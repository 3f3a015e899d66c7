"""`iblf probability`: how likely the `[sweep.vary]` box is to fail, and which samples fail.

The failure event is the search's (`iblf_jax.failure`): a sample fails when it crosses
a constraint (its status is not `ok`) or its `[search]` objective is at or below the
search's threshold, so `robustness` (any constraint crossed), `tracking` with `z1_bound`
(the paper's specification) and `metric` mean here what they mean to `iblf search`.
Without a `[search]` table the objective is `robustness` at threshold 0: a failure is a
sample that crosses a bound. `search.require_ok = true` (the worst *feasible* sample) is
refused: a crossed constraint is a failure of every event.

The inputs are uniform on the `[sweep.vary]` box (log-uniform on log ranges); a
parameter named in `[probability.normal]` is normal with that mean and standard
deviation, truncated to its range. The estimators see the unit cube (`subset`,
`subset-is`, `ce`, `montecarlo`); `limit_state` maps it to parameters and runs the
rollout in batches of `[probability] batch`.

What is written to `results/NAME/probability/` (owned like a sweep's folder: the
owner lock of `sweep.store.Store` is held while anything is written or deleted):
`config.toml` (the resolved config with its `[probability]` table), `meta.json`,
`levels.parquet` (per level: threshold, conditional probability, samples, new
simulations, acceptance rate, correlation factor, c.o.v.), `failures.parquet` (every
failure sample found, all its parameters and its objective, and the `iblf simulate`
line that re-runs it), `probability.md` and `probability.png`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import socket
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax import failure as ob
from iblf_jax.config import Config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.failure import Box, Evaluator, objective_of
from iblf_jax.files import beside, shell_line, simulate_line, write_atomic, write_text_atomic
from iblf_jax.probability.crossentropy import CrossEntropyResult, cross_entropy
from iblf_jax.probability.inputs import input_map
from iblf_jax.probability.mixture import MixtureResult, subset_importance
from iblf_jax.probability.montecarlo import (
    MonteCarloResult,
    cov_of,
    montecarlo,
    samples_for_cov,
)
from iblf_jax.probability.subset import SubsetResult, subset_simulation
from iblf_jax.schema.probability import Probability
from iblf_jax.schema.search import Search
from iblf_jax.sweep.store import (
    DAMAGED_RE,
    Store,
    config_diff,
    fingerprint,
    new_invocation_id,
    now_iso,
)

OUTPUTS = ("config.toml", "meta.json", "levels.parquet", "failures.parquet",
           "probability.md", "probability.png", "progress.npz")  # fmt: skip
PROGRESS = "progress.npz"  # the state of a run at its last level (removed when complete)
LOCK = ".lock"


# ---------------------------------------------------------------- the failure event


def failure_event(cfg: Config) -> tuple[ob.Objective, float, Search]:
    """`(objective, threshold in objective units, the [search] settings used)`; refuses
    an event with no threshold, and one of feasible samples only (`require_ok`)."""
    search = cfg.search or Search()
    if not math.isfinite(search.target):
        raise IblfError(
            "search.threshold: missing; iblf probability with objective = 'metric' needs a "
            "threshold (a failure is a value at or beyond it)"
        )
    if search.require_ok:
        raise IblfError(
            f"search.require_ok = true: iblf probability counts every sample that crosses a "
            f"constraint as a failure, so an event of feasible samples only is not one it "
            f"estimates (with objective = {search.objective!r} it could "
            f"{'never fail' if search.objective == 'robustness' else 'miss every crossing'});"
            " leave require_ok out, or --set search.require_ok=false"
        )
    obj = objective_of(replace(cfg, search=search))
    return obj, float(search.target), search


@dataclass
class LimitState:
    """`g(w)`: the objective of unit points `w` of the input law, `batch` rollouts a call."""

    ev: Evaluator
    to_box: object
    batch: int
    simulations: int = 0
    wall_s: float = 0.0

    def __call__(self, w: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        x = self.to_box(np.atleast_2d(w))
        out = np.empty(len(x))
        for i in range(0, len(x), self.batch):
            part = x[i : i + self.batch]
            m = len(part)
            pad = np.concatenate([part, np.repeat(part[-1:], self.batch - m, axis=0)])
            out[i : i + m] = self.ev.values(pad)[0][:m]  # always one batch size: one compile
        self.simulations += len(x)
        self.wall_s += time.perf_counter() - t0
        return out


def limit_state(cfg: Config) -> LimitState:
    """The batched limit state of a config's box and failure event (validates both)."""
    if cfg.sweep is None:
        raise IblfError("iblf probability: the inputs are the [sweep.vary] box; no [sweep]")
    settings = cfg.probability or Probability()
    obj, _, _ = failure_event(cfg)
    box = Box.from_vary(cfg.sweep.vary)
    ev = Evaluator(cfg.spec(), dict(cfg.params), box, obj, settings.batch,
                   names=cfg.param_names)  # fmt: skip
    return LimitState(ev, input_map(box, settings), settings.batch)


# ---------------------------------------------------------------- tables and text


def levels_table(result) -> pd.DataFrame:
    if isinstance(result, SubsetResult | CrossEntropyResult | MixtureResult):
        rows = [{"level": j, **lv.__dict__} for j, lv in enumerate(result.levels)]
        frame = pd.DataFrame(rows)
        frame["cumulative_simulations"] = frame["simulations"].cumsum()
        return frame
    return pd.DataFrame([{
        "level": 0, "threshold": np.nan, "probability": result.estimate,
        "samples": result.simulations, "simulations": result.simulations,
        "acceptance": np.nan, "gamma": 0.0, "cov": result.cov,
        "cumulative_simulations": result.simulations,
    }])  # fmt: skip


def rerun_command(out: Path, params: dict, names, index: int) -> str:
    """The `iblf simulate` line of failure `index`, into `DIR-failureN` beside the folder."""
    return simulate_line(out, beside(out, f"-failure{index}"), params, names)


def failures_table(result, lim: LimitState, out: Path) -> pd.DataFrame:
    w = np.asarray(result.failures, dtype=np.float64).reshape(-1, lim.ev.box.dim)
    params = lim.ev.params_of(lim.to_box(w)) if len(w) else []
    rows = []
    for i, (p, v) in enumerate(zip(params, result.failure_values, strict=True)):
        rows.append({"failure": i, "objective": float(v), **p,
                     "command": rerun_command(out, p, lim.ev.box.names, i)})  # fmt: skip
    return pd.DataFrame(rows)


def _what(search: Search, obj: ob.Objective, target: float) -> str:
    kind = search.objective
    if kind == "tracking":
        kind += f" (z1_bound = {search.z1_bound:g})"
    if kind == "metric":
        kind += f" `{search.metric}` ({search.direction})"
    return (f"a crossed constraint (status not ok), or objective `{kind}` at or below "
            f"{target:g} (what `iblf search` calls falsified)")  # fmt: skip


def subset_table(levels: pd.DataFrame) -> list[str]:
    """The markdown table of subset simulation's levels."""
    lines = ["", "| level | threshold | probability | simulations | acceptance | gamma | "
             "c.o.v. |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for _, r in levels.iterrows():
        lines.append(f"| {int(r.level)} | {r.threshold:.4g} | {r.probability:.3g} | "
                     f"{int(r.simulations)} | {r.acceptance:.2f} | {r.gamma:.2f} | "
                     f"{r['cov']:.3g} |")  # fmt: skip
    return lines


def upper_bound(n: int, level: float = 0.95) -> float:
    """The one-sided upper bound on `P` at `level` when none of `n` i.i.d. samples failed:
    `1 - (1 - level)^(1 / n)` (about 3 / n at 95 %)."""
    return 1.0 - (1.0 - level) ** (1.0 / n)


def plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def no_failure_lines(result, target: float) -> list[str]:
    """What a `subset`, `subset-is` or `ce` run that found no failure says instead of its
    "P = 0, c.o.v. inf": the bound that its first level (i.i.d. samples of the input law)
    gives, how far down the levels came, and what would help."""
    n = result.levels[0].samples
    falling = [lv.threshold for lv in result.levels if lv.threshold > target]
    came = (f"; the levels came down to an objective of {falling[-1]:.4g} "
            f"(the threshold is {target:g})" if falling else "")  # fmt: skip
    last = (f" (the last two: {falling[-2]:.4g}, {falling[-1]:.4g})"
            if len(falling) >= 2 else "")  # fmt: skip
    return [
        f"- **no failure found** in {result.simulations} simulations"
        + (
            ""
            if result.converged
            else " (not converged: no level's quantile reached the threshold)"
        )
        + ": P = 0 is not a "
        f"measurement. The {n} i.i.d. samples of level 0 alone bound it: **P < "
        f"{upper_bound(n):.2g} at 95 %** (one-sided, 1 - 0.05^(1/{n}), about 3 / {n})"
        f"{came}",
        f"- what would help: a tighter bound needs more i.i.d. samples (`--set "
        f"probability.estimator=montecarlo --set probability.samples=M` bounds P by about "
        f"3 / M) or a larger `probability.per_level`; more levels (`max_levels`) help only "
        f"while the levels' thresholds still fall towards the threshold{last}",
    ]


def markdown(cfg: Config, result, lim: LimitState, levels: pd.DataFrame,
             fails: pd.DataFrame, wall_s: float) -> str:  # fmt: skip
    s = cfg.probability or Probability()
    obj, target, search = failure_event(cfg)
    normal = s.normal or {}
    inputs = ", ".join(
        f"`{n}` " + (f"normal({normal[n].mean:g}, {normal[n].std:g}) truncated to "
                     if n in normal else ("log-uniform on " if lg else "uniform on "))
        + f"[{lo:g}, {hi:g}]"
        for n, lo, hi, lg in zip(lim.ev.box.names, lim.ev.box.low, lim.ev.box.high,
                                 lim.ev.box.log, strict=True)
    )  # fmt: skip
    lines = [f"# Probability of failure: `{cfg.name}`", "",
             f"Failure: {_what(search, obj, target)}.", "", f"Inputs: {inputs}.", "",
             f"{cfg.simulation.t_final:g} s horizon, {cfg.simulation.steps}, "
             f"{cfg.simulation.dtype}, controller `{cfg.simulation.controller}`.", ""]  # fmt: skip
    p = result.estimate
    if isinstance(result, MonteCarloResult):
        iv = result.interval
        from iblf_jax.intervals import describe

        lines += [
            f"**Estimator `montecarlo`**: {describe(iv, result.failed, result.simulations)}.",
            "",
            f"- estimate: **{p:.3g}**, c.o.v. {result.cov:.3g}",
            f"- {100 * iv.level:g} % interval ({iv.method}): [{iv.low:.3g}, {iv.high:.3g}]",
            f"- simulations: {result.simulations} ({wall_s:.0f} s)",
        ]
    elif isinstance(result, MixtureResult):
        brute = samples_for_cov(p, result.cov) if p > 0 else math.inf
        sub = result.subset
        lines += [
            f"**Estimator `subset-is`** (subset simulation, p0 = {s.p0:g}, {s.per_level} "
            f"samples per level, move `{s.move}`, seed {s.seed}; then importance sampling "
            f"from a mixture of {len(result.proposal.weights)} Gaussian(s) fitted to its "
            f"{len(result.subset.failures)} failure samples, with a defensive share "
            f"{s.defensive:g} of the input law, {s.final_samples} samples):",
            "",
            f"- estimate: **{p:.3g}**, c.o.v. **{result.cov:.3g}** (the sample c.o.v. of "
            f"the {s.final_samples} importance-sampling terms; effective failure samples "
            f"{result.effective_samples:.0f})",
            f"- subset's own estimate from the first stage: {sub.estimate:.3g}, c.o.v. "
            f"{sub.cov:.3g} (Au-Beck) in {sub.simulations} simulations: the two should agree "
            "within their c.o.v.; an importance-sampling estimate far below it means the "
            "mixture missed part of the failure region",
            f"- simulations: **{result.simulations}** ({sub.simulations} + "
            f"{s.final_samples}; {wall_s:.0f} s)",
            f"- plain Monte Carlo would need about {brute:.3g} simulations for the same "
            f"c.o.v. ({brute / result.simulations:.3g} times as many)",
        ]
        if not result.converged and p > 0:  # (nothing found: no_failure_lines)
            lines += [f"- **the subset stage did not converge**: {s.max_levels} levels did "
                      "not reach the threshold, so the mixture is fitted to samples that do "
                      "not fail; the estimate is unbiased but may have a large c.o.v. (raise "
                      "probability.max_levels)"]  # fmt: skip
        lines += subset_table(levels.iloc[:-1])
        r = levels.iloc[-1]
        lines.append(f"| estimate | {r.threshold:.4g} | {r.probability:.3g} (failing) | "
                     f"{int(r.simulations)} | | | {r['cov']:.3g} |")  # fmt: skip
    elif isinstance(result, CrossEntropyResult):
        brute = samples_for_cov(p, result.cov) if p > 0 else math.inf
        lines += [
            f"**Estimator `ce`** (cross-entropy importance sampling, diagonal Gaussian "
            f"proposal with a defensive share {s.defensive:g} of the input law; elite "
            f"fraction {s.p0:g}, {s.per_level} samples per level, {s.final_samples} for the "
            f"estimate, seed {s.seed}):",
            "",
            f"- estimate: **{p:.3g}**, c.o.v. **{result.cov:.3g}** (the sample c.o.v. of "
            f"the {s.final_samples} importance-sampling terms; effective failure samples "
            f"{result.effective_samples:.0f})",
            f"- levels: {len(result.levels) - 1} and the estimate, simulations: "
            f"**{result.simulations}** ({wall_s:.0f} s)",
            f"- plain Monte Carlo would need about {brute:.3g} simulations for the same "
            f"c.o.v. ({brute / result.simulations:.3g} times as many)",
            "- **check it against `subset`**: where failures lie in regions one Gaussian "
            "cannot span, the proposal follows one of them, and the estimate is low with an "
            "optimistic c.o.v. (on the paper's Case 1 rare box: 4.2e-4 against 8.9e-4)",
        ]
        if not result.converged and p > 0:  # (nothing found: no_failure_lines)
            lines += [f"- **not converged**: {s.max_levels} levels did not bring the "
                      "proposal's quantile to the threshold; the estimate is still "
                      "unbiased but its c.o.v. may be unreliable (raise "
                      "probability.max_levels)"]  # fmt: skip
        lines += ["", "| level | threshold | fraction below | simulations | c.o.v. |",
                  "|---|---|---|---|---|"]  # fmt: skip
        last = len(levels) - 1
        for _, r in levels.iterrows():
            name = "estimate" if int(r.level) == last else str(int(r.level))
            cov = "" if math.isnan(r["cov"]) else f"{r['cov']:.3g}"
            lines.append(f"| {name} | {r.threshold:.4g} | {r.probability:.3g} | "
                         f"{int(r.simulations)} | {cov} |")  # fmt: skip
    else:
        brute = samples_for_cov(p, result.cov) if p > 0 else math.inf
        lines += [
            f"**Estimator `subset`** (subset simulation, Au and Beck 2001; p0 = {s.p0:g}, "
            f"{s.per_level} samples per level, seed {s.seed}):",
            "",
            f"- estimate: **{p:.3g}**, c.o.v. **{result.cov:.3g}** (Au-Beck, with the "
            "chains' correlation; levels taken as independent, so somewhat optimistic)",
            f"- levels: {len(result.levels)}, simulations: **{result.simulations}** "
            f"({wall_s:.0f} s)",
            f"- plain Monte Carlo would need about {brute:.3g} simulations for the same "
            f"c.o.v. ({brute / result.simulations:.3g} times as many)",
        ]
        if not result.converged and p > 0:  # (nothing found: no_failure_lines)
            lines += [f"- **not converged**: {s.max_levels} levels did not reach the "
                      "threshold; the estimate is the last level's fraction times p0 per "
                      "level (raise probability.max_levels)"]  # fmt: skip
        lines += subset_table(levels)
    if p == 0 and not isinstance(result, MonteCarloResult):  # not "P = 0, c.o.v. inf"
        at = next(i for i, line in enumerate(lines) if line.startswith("- estimate: "))
        lines[at : at + 1] = no_failure_lines(result, target)
        lines = [line for line in lines if not line.startswith("- plain Monte Carlo would")]
    lines += ["", f"## Failure samples: {len(fails)}", ""]
    if len(fails):
        lines += [
            "All of them, with every parameter, in `failures.parquet`; each re-runs "
            "alone, e.g. the first:",
            "",
            "```",
            fails["command"].iloc[0],
            "```",
            "",
        ]
        names = ["objective", *lim.ev.box.names]
        lines += ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
        for _, r in fails.head(10).iterrows():
            lines.append("| " + " | ".join(f"{r[n]:.4g}" for n in names) + " |")
    return "\n".join(lines) + "\n"


def important(unit: np.ndarray) -> tuple[int, int]:
    """The two coordinates in which the failure samples depart most from a uniform law
    (shift of the mean plus shrinking of the spread, in units of the uniform's std)."""
    d = unit.shape[1]
    if d < 2:
        return 0, 0
    if len(unit) < 2:
        return 0, 1
    sd = 1 / math.sqrt(12)
    score = np.abs(unit.mean(axis=0) - 0.5) / sd + np.maximum(0.0, 1 - unit.std(axis=0) / sd)
    a, b = np.argsort(-score, kind="stable")[:2]
    return int(a), int(b)


def figure(levels: pd.DataFrame, fails: pd.DataFrame, lim: LimitState, target: float,
           path: Path) -> None:  # fmt: skip
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4.2))
    ax, bx = fig.subplots(1, 2)
    ax.plot(levels["cumulative_simulations"], levels["threshold"], "o-")
    ax.axhline(target, color="k", linestyle=":", linewidth=1, label="failure threshold")
    ax.set_xlabel("simulations")
    ax.set_ylabel("level threshold (objective)")
    ax.set_title("levels" if len(levels) > 1 else "montecarlo")
    ax.legend(fontsize=8)
    names = lim.ev.box.names
    if len(fails) and len(names) >= 2:
        unit = lim.ev.box.to_unit(fails[list(names)].to_numpy())
        i, j = important(unit)
        bx.scatter(fails[names[i]], fails[names[j]], s=8, c=fails["objective"], cmap="viridis")
        bx.set_xlim(lim.ev.box.low[i], lim.ev.box.high[i])
        bx.set_ylim(lim.ev.box.low[j], lim.ev.box.high[j])
        bx.set_xlabel(names[i])
        bx.set_ylabel(names[j])
        if lim.ev.box.log[i]:
            bx.set_xscale("log")
        if lim.ev.box.log[j]:
            bx.set_yscale("log")
    bx.set_title(f"failure samples ({len(fails)}) in the two most telling coordinates")
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))


# ---------------------------------------------------------------- the folder


def _prepare(store: Store, overwrite: bool) -> None:
    """Under the lock: an empty folder, or (with `overwrite`) one holding only our files."""
    out = store.out
    present = [p for p in out.rglob("*") if (p.is_file() or p.is_symlink()) and p.name != LOCK]
    if not present:
        return
    if not overwrite:
        hint = "--resume to go on with the interrupted run in it, or " if (
            out / PROGRESS).is_file() else ""  # fmt: skip
        raise IblfError(f"{out} is not empty; use {hint}--overwrite to replace what iblf "
                         "probability wrote there")  # fmt: skip
    ours = set(OUTPUTS)
    foreign = [str(p.relative_to(out)) for p in present
               if not (p.parent == out and (p.name in ours or DAMAGED_RE.fullmatch(p.name) or
                       (p.name.startswith(".") and p.name.endswith(".tmp"))))]  # fmt: skip
    if foreign:
        raise IblfError(f"--overwrite: {out} holds files iblf probability did not write: "
                         f"{sorted(foreign)[:5]}; nothing was deleted")  # fmt: skip
    for p in present:
        p.unlink()


def _meta(cfg: Config, started: str, wall_s: float, result, lim: LimitState) -> dict:
    import jax

    meta = {
        "command": "iblf probability", "name": cfg.name, "plant": cfg.plant,
        "estimator": (cfg.probability or Probability()).estimator,
        "started": started, "finished": now_iso(), "wall_s": wall_s,
        "rollout_s": lim.wall_s, "simulations": result.simulations,
        "estimate": result.estimate, "cov": result.cov,
        "versions": {"python": platform.python_version(), "jax": jax.__version__},
        "backend": jax.default_backend(),
    }  # fmt: skip
    if isinstance(result, MonteCarloResult):
        meta |= {
            "failed": result.failed,
            "interval": list(result.interval[1:3]),
            "interval_method": result.interval.method,
            "level": result.interval.level,
        }
    elif isinstance(result, CrossEntropyResult):
        meta |= {"levels": len(result.levels) - 1, "converged": result.converged,
                 "effective_samples": result.effective_samples}  # fmt: skip
    elif isinstance(result, MixtureResult):
        meta |= {"levels": len(result.levels) - 1, "converged": result.converged,
                 "effective_samples": result.effective_samples,
                 "components": len(result.proposal.weights),
                 "subset_estimate": result.subset.estimate, "subset_cov": result.subset.cov,
                 "subset_simulations": result.subset.simulations}  # fmt: skip
    else:
        meta |= {"levels": len(result.levels), "converged": result.converged}
    if result.estimate == 0 and not isinstance(result, MonteCarloResult):
        meta["upper_bound_95"] = upper_bound(result.levels[0].samples)  # one-sided
    return meta


@dataclass(frozen=True)
class ProbabilityResult:
    out: Path
    estimate: float
    cov: float
    simulations: int
    result: object  # SubsetResult, MixtureResult, CrossEntropyResult or MonteCarloResult
    levels: pd.DataFrame
    failures: pd.DataFrame
    markdown: str


def save_progress(path: Path, state: dict, fp: str) -> None:
    """The estimator's state at a level (`subset_simulation`'s or `cross_entropy`'s
    `save`), with the config's fingerprint: arrays as arrays, the rest as JSON."""
    arrays = {k: v for k, v in state.items() if isinstance(v, np.ndarray)}
    rest = {k: v for k, v in state.items() if k not in arrays}
    blob = json.dumps({"fingerprint": fp, "state": rest})
    write_atomic(path, lambda f: np.savez(f, __json__=np.array(blob), **arrays))


def load_progress(path: Path, fp: str) -> dict:
    """The state `save_progress` wrote, refused when it belongs to another config."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "__json__"}
            head = json.loads(str(z["__json__"]))
    except (OSError, ValueError, KeyError) as err:
        raise IblfError(f"--resume: {path} cannot be read ({err}); use --overwrite to start "
                         "again") from None  # fmt: skip
    if head.get("fingerprint") != fp:
        raise IblfError(f"--resume: {path} belongs to another config; use --overwrite to "
                         "start again")  # fmt: skip
    return {**head["state"], **arrays}


def estimate(cfg: Config, lim: LimitState, quiet: bool = True, save=None, resume=None):
    """Run the config's estimator on `lim`: a `SubsetResult`, `MixtureResult`,
    `CrossEntropyResult` or `MonteCarloResult`. `save` and `resume` (all but
    `montecarlo`): the level checkpoints of `subset_simulation`, `subset_importance` and
    `cross_entropy`."""
    s = cfg.probability or Probability()
    _, target, _ = failure_event(cfg)
    dim = lim.ev.box.dim
    t0 = time.perf_counter()
    if s.estimator == "montecarlo":
        step = max(s.batch, s.samples // 10)

        def progress(done, failed):
            if not quiet and (done % step < s.batch or done == s.samples):
                print(f"probability montecarlo: {done}/{s.samples} simulated, {failed} failed "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip

        return montecarlo(lim, dim, s.samples, threshold=target, seed=s.seed, batch=s.batch,
                          level=s.level, method=s.interval, progress=progress)  # fmt: skip

    def ce_line(lv):
        if not quiet:
            # only the estimate stage states a c.o.v. (inf when nothing failed), levels NaN
            what = f"level threshold {lv.threshold:.4g}" if math.isnan(lv.cov) else "estimate"
            print(f"probability ce: {what}, fraction below {lv.probability:.3g}, "
                  f"{lim.simulations} simulations ({time.perf_counter() - t0:.0f} s)",
                  flush=True)  # fmt: skip

    def level_line(lv):
        if not quiet:
            print(f"probability subset: level threshold {lv.threshold:.4g}, p {lv.probability:.3g},"
                  f" acceptance {lv.acceptance:.2f}, {lim.simulations} simulations "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip

    if s.estimator == "subset-is":

        def mixture_line(lv):  # subset's levels, then the estimate stage (gamma NaN)
            if not quiet and math.isnan(lv.gamma):
                print(f"probability subset-is: estimate from {lv.samples} importance samples,"
                      f" {lv.probability:.3g} of them failing, c.o.v. {lv.cov:.3g}, "
                      f"{lim.simulations} simulations ({time.perf_counter() - t0:.0f} s)",
                      flush=True)  # fmt: skip
            elif not quiet:
                level_line(lv)

        return subset_importance(lim, dim, threshold=target, n=s.per_level, p0=s.p0,
                                 seed=s.seed, proposal_std=s.proposal_std,
                                 max_levels=s.max_levels, move=s.move, final=s.final_samples,
                                 defensive=s.defensive,
                                 progress=mixture_line, save=save, resume=resume)  # fmt: skip
    if s.estimator == "ce":
        return cross_entropy(lim, dim, threshold=target, n=s.per_level, rho=s.p0,
                             final=s.final_samples, defensive=s.defensive, seed=s.seed,
                             max_levels=s.max_levels, progress=ce_line, save=save,
                             resume=resume)  # fmt: skip
    return subset_simulation(lim, dim, threshold=target, n=s.per_level, p0=s.p0, seed=s.seed,
                             proposal_std=s.proposal_std, max_levels=s.max_levels, move=s.move,
                             progress=level_line, save=save,
                             resume=resume)  # fmt: skip


def _require_run(out: Path) -> None:
    if not Store(out).exists():
        raise IblfError(f"--resume: {out} holds no iblf probability run (no config.toml); "
                         "run without --resume")  # fmt: skip


def _progress_fingerprint(store: Store) -> str | None:
    """The fingerprint of the config whose run `progress.npz` holds (None: none there)."""
    try:
        with np.load(store.out / PROGRESS, allow_pickle=False) as z:
            return json.loads(str(z["__json__"])).get("fingerprint")
    except (OSError, EOFError, ValueError, KeyError, AttributeError):  # not a progress file
        return None


def _check_resume(store: Store, text: str) -> None:
    """Under the lock: `--resume` needs this config's unfinished run in the folder."""
    _require_run(store.out)
    if store.read_config_text() != text and _progress_fingerprint(store) == fingerprint(text):
        print(f"iblf probability: {store.config_path} was changed after the run started "
              f"({config_diff(text, store.read_config_text(), ('written', 'now'))}); its "
              f"{PROGRESS} proves the given config, which is put back",
              file=sys.stderr)  # fmt: skip
        store.write_config(text)
    if store.read_config_text() != text:
        raise IblfError(f"--resume: the config differs from the one in {store.config_path} "
                        f"({config_diff(store.read_config_text(), text)}); resume with the "
                        "config the run was started with, or use --overwrite to start "
                        "again")  # fmt: skip
    if store.read_meta().get("state") == "complete":
        raise IblfError(f"--resume: the run in {store.out} is complete; nothing to resume "
                         "(use --overwrite to run it again)")  # fmt: skip
    if not (store.out / PROGRESS).is_file():
        raise IblfError(f"--resume: {store.out} holds no {PROGRESS} (the run stopped before "
                         "its first level was evaluated); use --overwrite to start "
                         "again")  # fmt: skip


def start_record(store: Store, resume: bool) -> tuple[str | None, list[dict], dict]:
    """Under the lock: `(started, invocations, this one's record)` for `meta.json`.

    On `resume` the earlier invocations are `meta.json`'s (one still `running` was
    killed: we hold the lock); a damaged `meta.json` is kept aside as
    `meta.json.damaged-TIME` and named in a one-line warning, and the record says that
    the earlier invocations are not known (nothing else holds them).
    """
    earlier, started = [], now_iso()
    if resume:
        problem = store.meta_problem()
        meta = store.read_meta() if problem is None else {}
        if problem is not None or not meta:
            aside = store.set_aside_meta() if problem is not None else None
            what = (f"was damaged ({problem}) and is kept as {aside.name}" if aside
                    else "was missing")  # fmt: skip
            print(f"iblf probability: warning: {store.meta_path} {what}; the invocations "
                  "before this one are not known", file=sys.stderr)  # fmt: skip
            note = f"meta.json {what}: the invocations up to here are not known"
            earlier = [{"id": None, "state": "unknown", "note": note}]
            started = None
        else:
            started = meta.get("started")
            earlier = meta.get("invocations") or [  # a record from before invocations
                {"id": None, "start_time": started, "end_time": meta.get("ended"),
                 "state": meta.get("state")}]  # fmt: skip
            for inv in earlier:
                if inv.get("state") == "running":  # its process is gone: we hold the lock
                    inv["state"] = "killed"
    record = {"id": new_invocation_id(), "pid": os.getpid(), "host": socket.gethostname(),
              "start_time": now_iso(), "state": "running", "simulations": 0,
              "wall_s": 0.0}  # fmt: skip
    return started, [*earlier, record], record


def probability(cfg: Config, out: str | Path | None = None, *, overwrite: bool = False,
                resume: bool = False, quiet: bool = False) -> ProbabilityResult:  # fmt: skip
    """`iblf probability`: estimate how likely the config's box fails; write to `out`.

    `out` defaults to `results/NAME/probability`; a non-empty folder is refused unless
    `overwrite` (which deletes only what this command writes) or `resume`. The `subset`,
    `subset-is` and `ce` estimators write their state at every level to `progress.npz`;
    `resume` goes on from it and ends with what the uninterrupted run would have written.
    """
    if resume and overwrite:
        raise IblfError("--resume and --overwrite exclude each other")
    cfg = replace(cfg, probability=cfg.probability or Probability())
    if resume and cfg.probability.estimator == "montecarlo":
        raise IblfError("--resume: estimator = 'montecarlo' has no levels to resume; a "
                         "resumable brute force is an iblf sweep with sweep.method = "
                         "'random' (then probability.run.from_sweep)")  # fmt: skip
    lim = limit_state(cfg)  # validates before anything is written
    _, target, _ = failure_event(cfg)
    out = Path(out) if out is not None else Path("results") / cfg.name / "probability"
    if resume:
        _require_run(out)  # before the lock file is created: a refusal leaves nothing
    text, store = to_toml(cfg), Store(out)
    fp = fingerprint(text)
    with store.lock("run iblf probability"):
        if resume:
            _check_resume(store, text)
            state = load_progress(out / PROGRESS, fp)
        else:
            _prepare(store, overwrite)
            state = None
            store.write_config(text)
        started, invs, record = start_record(store, resume)
        t0 = time.perf_counter()
        store.write_meta({"command": "iblf probability", "started": started,
                          "state": "running", "invocations": invs})  # fmt: skip
        save = None
        if cfg.probability.estimator != "montecarlo":
            save = lambda st: save_progress(out / PROGRESS, st, fp)  # noqa: E731
        try:
            result = estimate(cfg, lim, quiet, save=save, resume=state)
        except BaseException as err:  # Ctrl-C or a failure: the record says so, not "running"
            state = "interrupted" if isinstance(err, KeyboardInterrupt) else "failed"
            record.update(state=state, end_time=now_iso(), simulations=lim.simulations,
                          wall_s=time.perf_counter() - t0)  # fmt: skip
            store.write_meta({"command": "iblf probability", "started": started,
                              "state": state, "ended": now_iso(), "invocations": invs})  # fmt: skip
            if (out / PROGRESS).is_file():
                line = shell_line(["iblf", "probability", "CONFIG", "--resume", "--out", out])
                print(f"{state}: {out} is resumable with `{line}`", file=sys.stderr)
            raise
        wall = time.perf_counter() - t0
        levels = levels_table(result)
        fails = failures_table(result, lim, out)
        md = markdown(cfg, result, lim, levels, fails, wall)
        write_atomic(out / "levels.parquet", lambda f: levels.to_parquet(f, index=False))
        write_atomic(out / "failures.parquet", lambda f: fails.to_parquet(f, index=False))
        write_text_atomic(out / "probability.md", md)
        figure(levels, fails, lim, target, out / "probability.png")
        record.update(state="finished", end_time=now_iso(), simulations=lim.simulations,
                      wall_s=wall)  # fmt: skip
        store.write_meta(_meta(cfg, started, wall, result, lim)
                         | {"state": "complete", "invocations": invs})  # fmt: skip
        (out / PROGRESS).unlink(missing_ok=True)
    if not quiet:
        print(md)
    return ProbabilityResult(out, result.estimate, result.cov, result.simulations, result,
                             levels, fails, md)  # fmt: skip


def summary_line(r: ProbabilityResult) -> str:
    """One line for the terminal."""
    res = r.result
    if isinstance(res, MonteCarloResult):
        from iblf_jax.intervals import describe

        what = describe(res.interval, res.failed, res.simulations)
    else:
        n_levels = len(res.levels) - isinstance(res, CrossEntropyResult | MixtureResult)
        what = (f"P = {r.estimate:.3g}, c.o.v. {r.cov:.3g}, {plural(n_levels, 'level')}, "
                f"{r.simulations} simulations")  # fmt: skip
        if r.estimate == 0:
            n = res.levels[0].samples
            what = (f"no failure found ({plural(n_levels, 'level')}, {r.simulations} "
                    f"simulations): P below {upper_bound(n):.2g} at 95 % (one-sided, from "
                    f"level 0's {n} i.i.d. samples)")  # fmt: skip
    return f"probability of failure: {what}; wrote {r.out}/probability.md"


def from_sweep(
    sweep_dir: str | Path, level: float = 0.95, method: str = "clopper-pearson"
) -> tuple[MonteCarloResult, pd.DataFrame]:
    """Plain Monte Carlo from a sweep folder of `method = "random"`: the failure event of
    its config (the `[search]` objective at or below its threshold, as `limit_state`)
    on every row, so a brute-force estimate gets the sweep's parts, `--resume` and Dask.

    Returns the estimate with its interval and the failed rows. Refuses a folder whose
    parts do not prove their contents, and a design that is not i.i.d. (a Sobol or LHS
    sweep's fraction has no binomial interval).
    """
    import tomllib

    from iblf_jax.config import parse_config
    from iblf_jax.intervals import interval
    from iblf_jax.sweep.plan import SweepPlan

    store = Store(sweep_dir)
    if not store.config_path.is_file():
        raise IblfError(f"{store.out}: not a sweep folder (no config.toml)")
    text = store.read_config_text()
    cfg = parse_config(tomllib.loads(text))
    if cfg.sweep is None or cfg.sweep.method != "random":
        method_ = cfg.sweep.method if cfg.sweep else None
        raise IblfError(f"{store.config_path}: sweep.method = {method_!r}: a binomial "
                         "estimate needs i.i.d. samples, sweep.method = 'random'")  # fmt: skip
    plan = SweepPlan.of(cfg, text)  # the parts carry the fingerprint of the text on disk
    bad = [c for c in store.check_parts(list(plan.parts()), plan.fingerprint) if c.problem]
    if bad:
        raise IblfError(f"{store.out}: {len(bad)} part(s) do not hold what they claim "
                         f"({bad[0].path.name}: {bad[0].problem})")  # fmt: skip
    obj, _, _ = failure_event(cfg)
    failed, n, rows = 0, 0, []
    for part in store.iter_parts():
        cols = {k: np.full(len(part), v, dtype=np.float64) for k, v in cfg.params.items()}
        for c in part.columns:
            v = part[c].to_numpy()
            cols[c] = v if v.dtype == object else v.astype(np.float64, copy=False)
        fail = np.asarray(ob.falsified(obj, cols))
        failed, n = failed + int(fail.sum()), n + len(part)
        rows.append(part[fail])
    if n == 0:
        raise IblfError(f"{store.out}: no result parts under {store.samples}")
    p = failed / n
    iv = interval(failed, n, level, method)
    fails = pd.concat(rows, ignore_index=True)
    empty = np.zeros((0, 0))
    return MonteCarloResult(p, cov_of(p, n), failed, n, iv, empty, np.zeros(0)), fails
