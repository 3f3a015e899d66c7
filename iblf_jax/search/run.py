"""`iblf search`: run every method of `[search]` for its trials, write traces and tables.

Each trial of each method gets the same budget of simulations; a batch of points is one
vmapped rollout (`rollout.Evaluator`). What is written to `results/NAME/search/`:

- `history.parquet`: per method, trial and simulation (1-based, in the order run) the
  objective and the best-so-far, also in the quantity's own units (`value`);
- `table.md`, `table.parquet`: per method, in ARCH-COMP terms, the fraction of trials
  that reached the threshold within the budget, the mean and median simulations they
  needed, the best value (median over trials, and overall), the median best-so-far at
  budgets 256, 1024, 4096, 16384 (those within the budget) and the wall time;
- `worst.json`, `worst.md`: the worst case found, all its parameters, its metrics when
  re-run alone, and the `iblf simulate` command that re-runs it (into `DIR-worst`,
  beside the search folder);
- `best_so_far.png`: best-so-far against simulations, median and interquartile band;
- `config.toml`: the resolved config with its `[search]` table (a valid `iblf simulate`
  config: simulate ignores the table);
- `trials/METHOD-TRIAL.parquet`: each trial as it ends, with its proof (`trials.py`), so
  an interrupted search loses only the trials it was running and `resume` completes it.

The search owns its folder as a sweep does (the owner lock of `sweep.store.Store`, taken
before anything is written or deleted); `overwrite` deletes only the files listed here.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax import failure as ob
from iblf_jax.config import Config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.estimate import mem_available as _mem_available  # tests patch it here
from iblf_jax.failure import Box, Evaluator, objective_of
from iblf_jax.files import beside, shell_line, simulate_line, write_atomic, write_text_atomic
from iblf_jax.schema.execution import Execution
from iblf_jax.search import trials as tf
from iblf_jax.search.methods import make_method
from iblf_jax.search.trials import Planned, Trial
from iblf_jax.sweep.store import Store, fingerprint, owned_output

OUTPUTS = ("config.toml", "history.parquet", "table.md", "table.parquet",
           "worst.json", "worst.md", "best_so_far.png", tf.PATTERN)  # fmt: skip
BUDGET_MARKS = (256, 1024, 4096, 16384)
ROW_BYTES = 256  # host memory per history row at its peak (benchmarks/search_memory.py)

# A peer: (evaluator, seed, budget, target, stop) -> (objective per simulation, units).
Peer = Callable[[Evaluator, int, int, float, bool], tuple[np.ndarray, np.ndarray]]


def _names(cfg: Config) -> tuple[str, ...]:
    from iblf_jax.params import param_names

    return tuple(getattr(cfg, "param_names", None) or param_names(cfg.plant_model))


def evaluator(cfg: Config) -> Evaluator:
    """The batched evaluator of a config's search box and objective."""
    if cfg.search is None:
        raise IblfError("the config has no [search] table: nothing to search")
    if cfg.sweep is None:
        raise IblfError("search: the box comes from [sweep.vary]; the config has no [sweep]")
    box = Box.from_vary(cfg.sweep.vary)
    return Evaluator(cfg.spec(), dict(cfg.params), box, objective_of(cfg), cfg.search.batch,
                     smooth=cfg.search.smooth, names=_names(cfg))  # fmt: skip


def method_of(cfg: Config, name: str, dim: int):
    s = cfg.search
    if name == "gradient":
        return make_method(name, dim, s.batch, starts=s.starts, sobol=s.sobol_starts,
                           learning_rate=s.learning_rate)  # fmt: skip
    return make_method(name, dim, s.batch)


def run_trial(method, seed: int, ev: Evaluator, budget: int, target: float, stop: bool) -> Trial:
    """One trial of an ask/tell method on `budget` simulations."""
    t0 = time.perf_counter()
    state = method.init(seed)
    values: list[np.ndarray] = []
    used, best, best_unit = 0, math.inf, None
    while used < budget:
        points, needs_grad, state = method.ask(state)
        if needs_grad:
            v, g = ev.value_and_grad(points)
        else:
            v, g = ev.values(points)[0], None
        take = min(len(v), budget - used)  # a last partial batch: the rest is not counted
        values.append(v[:take])
        used += take
        i = int(np.argmin(v[:take]))
        if v[i] < best:
            best, best_unit = float(v[i]), np.asarray(points[i], dtype=np.float64)
        if stop and best <= target:
            break
        if take == len(v):
            state = method.tell(state, points, v, g)
    info = {"restarts": int(getattr(state, "restarts", 0))}
    return Trial("", 0, np.concatenate(values), best_unit, time.perf_counter() - t0, info)


def plan(cfg: Config, peers: Mapping[str, Peer] | None = None) -> list[Planned]:
    """Every trial a search runs, in order: each method, then each peer, trials seeded
    `seed + trial`."""
    s = cfg.search
    return [Planned(name, t, s.seed + t, s.budget)
            for name in (*s.methods, *(peers or {})) for t in range(s.trials)]  # fmt: skip


def run_methods(cfg: Config, ev: Evaluator, peers: Mapping[str, Peer] | None = None,
                quiet: bool = False, kept: Mapping[Planned, Trial] | None = None,
                done: Callable[[Planned, Trial], object] | None = None) -> list[Trial]:  # fmt: skip
    """Every trial of `plan(cfg, peers)`, in its order; those in `kept` are not run again.

    `done(planned, trial)` is called as each new trial ends (the search writes it there).
    """
    s, kept = cfg.search, kept or {}
    methods = {name: method_of(cfg, name, ev.box.dim) for name in s.methods}
    trials = []
    for planned in plan(cfg, peers):
        if planned in kept:
            trials.append(kept[planned])
            continue
        if planned.method in methods:
            trial = run_trial(methods[planned.method], planned.seed, ev, s.budget, s.target,
                              s.stop_at_threshold)  # fmt: skip
        else:
            t0 = time.perf_counter()
            values, units = peers[planned.method](ev, planned.seed, s.budget, s.target,
                                                  s.stop_at_threshold)  # fmt: skip
            values = np.asarray(values, dtype=np.float64)[: s.budget]
            best = np.asarray(units)[int(np.argmin(values))]
            trial = Trial("", 0, values, best, time.perf_counter() - t0)
        trial.method, trial.trial = planned.method, planned.trial
        trials.append(_report(trial, s.target, quiet))
        if done is not None:
            done(planned, trial)
    return trials


def _report(trial: Trial, target: float, quiet: bool) -> Trial:
    if not quiet:
        n = trial.needed(target)
        print(f"search {trial.method} trial {trial.trial}: best {trial.best:.6g} after "
              f"{len(trial.values)} simulations ({trial.wall_s:.1f} s)"
              + (f", reached {target:g} at {n}" if n else ""), flush=True)  # fmt: skip
    return trial


# ---------------------------------------------------------------- tables


def history(trials: list[Trial], obj: ob.Objective) -> pd.DataFrame:
    frames = []
    for tr in trials:
        best = np.minimum.accumulate(tr.values)
        frames.append(pd.DataFrame({
            "method": tr.method, "trial": tr.trial,
            "simulation": np.arange(1, len(tr.values) + 1, dtype=np.int64),
            "objective": tr.values, "best_so_far": best,
            "value": obj.natural(tr.values), "best_value": obj.natural(best),
        }))  # fmt: skip
    return pd.concat(frames, ignore_index=True)


def table(trials: list[Trial], obj: ob.Objective, target: float, budget: int) -> pd.DataFrame:
    """Per method: ARCH-COMP falsification rate and simulations needed, best values."""
    rows = []
    for method in dict.fromkeys(t.method for t in trials):
        ts = [t for t in trials if t.method == method]
        needed = [n for t in ts if (n := t.needed(target)) is not None]
        best = np.array([t.best for t in ts])
        row = {
            "method": method, "trials": len(ts), "reached": len(needed) / len(ts),
            "sims_mean": float(np.mean(needed)) if needed else math.nan,
            "sims_median": float(np.median(needed)) if needed else math.nan,
            "best_median": float(np.median(obj.natural(best))),
            "best": float(obj.natural(best.min())),
        }  # fmt: skip
        for mark in BUDGET_MARKS:
            if mark <= budget:
                at = [np.min(t.values[:mark]) for t in ts]
                row[f"best_at_{mark}"] = float(np.median(obj.natural(np.asarray(at))))
        row["wall_s_mean"] = float(np.mean([t.wall_s for t in ts]))
        rows.append(row)
    return pd.DataFrame(rows)


def table_markdown(tab: pd.DataFrame, cfg: Config, target: float) -> str:
    s = cfg.search
    what = s.objective + (f" {s.metric} ({s.direction})" if s.objective == "metric" else "")
    thr = s.threshold if s.threshold is not None else 0.0
    lines = [
        f"# Search: {cfg.name}",
        "",
        f"Objective `{what}`"
        + (", feasible samples only" if s.require_ok else "")
        + f"; threshold {thr:g} (reached when the {'value >=' if ob.Objective(s.objective, direction=s.direction).sign < 0 else 'value <='} it);"  # noqa: E501
        + (" a sample that crossed a constraint reaches it too;" if objective_of(cfg).event else "")
        + f" budget {s.budget} simulations per trial, {s.trials} trial{'s' * (s.trials != 1)} per method.",  # noqa: E501
        "",
        "| " + " | ".join(tab.columns) + " |",
        "|" + "---|" * len(tab.columns),
    ]
    for _, row in tab.iterrows():
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- worst case


def worst_folder(out: Path) -> Path:
    """Where the re-run line of `worst.md` writes: beside the search folder, never inside."""
    return beside(out, "-worst")


def _command(out: Path, params: Mapping[str, float], names) -> str:
    return simulate_line(out, worst_folder(out), params, names)


def worst_case(trials: list[Trial], ev: Evaluator, obj: ob.Objective, out: Path) -> dict:
    """The best point over every trial, re-run alone (one more simulation, not counted)."""
    top = min(trials, key=lambda t: t.best)
    params = ev.params_of(top.best_unit)[0]
    value, rows = ev.values(top.best_unit[None])
    row = {k: (v[0].item() if hasattr(v[0], "item") else v[0]) for k, v in rows.items()}
    return {
        "method": top.method,
        "trial": top.trial,
        "objective": top.best,
        "value": float(obj.natural(top.best)),
        "rerun_objective": float(value[0]),
        "params": params,
        "varied": list(ev.box.names),
        "metrics": {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in row.items()
        },
        "command": _command(out, params, ev.box.names),
    }


def _worst_md(w: dict) -> str:
    lines = [
        "# Worst case found",
        "",
        f"By `{w['method']}` (trial {w['trial']}): objective {w['objective']:.6g} "
        f"(value {w['value']:.6g}); re-run alone: objective {w['rerun_objective']:.6g}, "
        f"status {w['metrics']['status']}.",
        "",
        "Re-run it alone:",
        "",
        "```",
        w["command"],
        "```",
        "",
        "| parameter | value |",
        "|---|---|",
    ]
    lines += [f"| {k}{' (varied)' if k in w['varied'] else ''} | {v!r} |"
              for k, v in w["params"].items()]  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(hist: pd.DataFrame, obj: ob.Objective, path: Path, target: float | None) -> None:
    from iblf_jax.report import subplots

    fig, ax = subplots(figsize=(7, 4.5))
    # a best-so-far that is still a failed sample under require_ok is not drawn
    hist = hist.assign(best_value=hist.best_value.where(hist.best_so_far < ob.FAIL_VALUE))
    for method, g in hist.groupby("method", sort=False):
        wide = g.pivot(index="simulation", columns="trial", values="best_value").ffill()
        x = wide.index.to_numpy()
        with warnings.catch_warnings():  # all-NaN columns before the first feasible sample
            warnings.simplefilter("ignore", RuntimeWarning)
            q = np.nanpercentile(wide.to_numpy(), [25, 50, 75], axis=1)
        (line,) = ax.plot(x, q[1], label=f"{method} (median)")
        ax.fill_between(x, q[0], q[2], color=line.get_color(), alpha=0.2, linewidth=0)
    if target is not None:
        ax.axhline(obj.natural(target), color="k", linestyle=":", linewidth=1, label="threshold")
    ax.set_xscale("log")
    if obj.kind == "metric" and (hist.best_value.dropna() > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel("simulations")
    ax.set_ylabel(f"best so far ({obj.metric or obj.kind})")
    ax.set_title("best so far per method: median and interquartile range over trials")
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=120))


@dataclass(frozen=True)
class SearchResult:
    out: Path
    table: pd.DataFrame
    markdown: str
    worst: dict


class SearchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a search; the message says which trials were kept and how to resume."""


def check_size(cfg: Config, peers: Mapping[str, Peer] | None = None) -> None:
    """Refuse a search whose history (budget x trials x methods rows) cannot fit in the
    memory available, before anything is computed or written."""
    s = cfg.search
    n_methods = len(s.methods) + len(peers or {})
    rows = s.budget * s.trials * n_methods
    need, have = rows * ROW_BYTES, _mem_available()
    if have is not None and need > 0.8 * have:
        fits = max(int(0.8 * have) // (ROW_BYTES * s.trials * n_methods), 0)
        raise IblfError(
            f"search.budget = {s.budget}: its history of budget x trials x methods = "
            f"{s.budget} x {s.trials} x {n_methods} = {rows:.3g} rows needs about "
            f"{need / 2**30:.1f} GiB of host memory, {have / 2**30:.1f} GiB available; "
            f"allowed here: search.budget <= {fits} with {s.trials} trials of {n_methods} methods"
        )


def _warn_execution(cfg: Config) -> None:
    if cfg.execution != Execution():
        print("iblf search: warning: [execution] is ignored: a search runs in this process "
              "(its batches are vmapped on this process's devices); only sweeps and "
              "sensitivity studies use a scheduler", file=sys.stderr)  # fmt: skip


def _first_difference(old: str, new: str) -> str:
    a = [line for line in old.splitlines() if line.strip()]
    b = [line for line in new.splitlines() if line.strip()]
    for x, y in zip(a, b, strict=False):
        if x != y:
            return f"{x!r} there, {y!r} now"
    return "one has more lines than the other"


@contextlib.contextmanager
def _owned(out: Path, text: str, overwrite: bool, resume: bool) -> Iterator[Path]:
    """The search folder, locked for this process, with this config's `config.toml`."""
    if not resume:
        with owned_output(out, OUTPUTS, overwrite, "iblf search", "run a search",
                          "use --resume to complete the search in it, or ") as out:  # fmt: skip
            Store(out).write_config(text)
            yield out
        return
    store = Store(out)
    if not store.ever_owned():
        raise IblfError(f"--resume: {out} holds no search (no config.toml); run without it")
    with store.lock("run a search"):
        if not store.exists():
            raise IblfError(f"--resume: {out} holds no search (no config.toml); run without it")
        old = store.read_config_text()
        written = tf.fingerprints(out)
        edited = len(set(written)) == 1 and written[0] != fingerprint(old)  # by hand
        if old != text and edited and written[0] == fingerprint(text):
            print(f"iblf search: {store.config_path} was changed after its trials were written "
                  f"({_first_difference(text, old)}); the given config, which wrote them, is "
                  "put back", file=sys.stderr)  # fmt: skip
            store.write_config(text)
        elif old != text:
            raise IblfError(
                f"--resume: the config differs from the one in {store.config_path}: "
                f"{_first_difference(old, text)}; resume with the same config, or use "
                "--overwrite to start again"
            )
        elif edited:  # resuming would run every trial again under the edited config
            line = shell_line(["iblf", "search", "CONFIG", "--out", out, "--resume"])
            raise IblfError(
                f"--resume: {store.config_path} was changed after its trials were written: "
                f"the {len(written)} trial(s) all prove the config with SHA-256 "
                f"{written[0][:12]}, config.toml's is {fingerprint(old)[:12]}; `{line}` with "
                "the config the search was run with puts it back; --overwrite starts the "
                "search again under the edited config"
            )
        yield out


def kept_trials(out: Path, planned: list[Planned], fp: str, quiet: bool) -> dict[Planned, Trial]:
    """The finished trials on disk that this config would compute again; any other trial
    file is named (unless `quiet`) and removed, to be run again. The caller owns `out`."""
    tf.remove_temporaries(out)
    kept = {}
    for p in planned:
        path = tf.path_of(out, p)
        if not path.exists():
            continue
        got = tf.read_trial(out, p, fp)
        if isinstance(got, Trial):
            kept[p] = got
            continue
        if not quiet:
            print(f"{path}: {got}; running it again", file=sys.stderr)
        path.unlink()
    return kept


def search(
    cfg: Config,
    out: str | Path | None = None,
    *,
    overwrite: bool = False,
    resume: bool = False,
    quiet: bool = False,
    peers: Mapping[str, Peer] | None = None,
) -> SearchResult:
    """`iblf search`: run `[search]` over the `[sweep.vary]` box; write to `out`.

    `out` defaults to `results/NAME/search`; a non-empty folder is refused unless
    `overwrite` (which deletes only what a search writes) or `resume` (which keeps the
    finished trials that this config would compute again and runs the others; the
    result equals that of an uninterrupted search). `peers` adds other optimisers
    (name -> `Peer`) on the same evaluator, budget and objective: they appear in the
    same table (`benchmarks/search_peer.py`). Ctrl-C raises `SearchInterrupted`, saying
    what was kept.
    """
    if resume and overwrite:
        raise IblfError("--resume and --overwrite exclude each other")
    ev = evaluator(cfg)  # validates before anything is written
    out = Path(out) if out is not None else Path("results") / cfg.name / "search"
    check_size(cfg, peers)
    _warn_execution(cfg)
    # Every refusal above this line leaves nothing behind: nothing has been written yet.
    text = to_toml(cfg)
    fp = fingerprint(text)
    planned = plan(cfg, peers)
    with _owned(out, text, overwrite, resume):

        def done(p: Planned, trial: Trial) -> None:
            tf.write_trial(out, p, trial, fp)

        try:
            kept = kept_trials(out, planned, fp, quiet) if resume else {}
            trials = run_methods(cfg, ev, peers, quiet, kept, done)
            result = _write_results(cfg, ev, trials, out)
        except KeyboardInterrupt:
            on_disk = sum(tf.path_of(out, p).is_file() for p in planned)
            raise SearchInterrupted(
                f"{on_disk} of {len(planned)} trials kept in {out}; "
                f"{shell_line(['iblf', 'search', 'CONFIG', '--out', out, '--resume'])} "
                "completes it"
            ) from None
    if not quiet:
        print(result.markdown)
        print(f"worst case: {result.worst['command']}")
    return result


def _write_results(cfg: Config, ev: Evaluator, trials: list[Trial], out: Path) -> SearchResult:
    """The history, the tables, the worst case and the figure of a search's trials."""
    obj, s = ev.obj, cfg.search
    hist = history(trials, obj)
    tab = table(trials, obj, s.target, s.budget)
    md = table_markdown(tab, cfg, s.target)
    worst = worst_case(trials, ev, obj, out)
    write_atomic(out / "history.parquet", lambda f: hist.to_parquet(f, index=False))
    write_atomic(out / "table.parquet", lambda f: tab.to_parquet(f, index=False))
    write_text_atomic(out / "table.md", md)
    write_text_atomic(out / "worst.json", json.dumps(worst, indent=2))
    write_text_atomic(out / "worst.md", _worst_md(worst))
    figure(hist, obj, out / "best_so_far.png", s.target if s.threshold is not None else None)
    return SearchResult(out, tab, md, worst)
