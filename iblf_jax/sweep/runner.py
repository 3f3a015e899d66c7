"""`iblf sweep`: config -> chunk tasks -> an executor -> verified parts (no numerics here).

The run owns its result folder for its whole life (`Store.lock`), checks every part on
disk against its plan and its config fingerprint (invalid parts are named and re-run),
hands the missing chunks to an executor (`executors.py`: in-process or Dask) and keeps
`meta.json` up to date, so an interrupted or killed sweep resumes without losing or
duplicating rows. Nothing here holds the table of all samples: a chunk's samples are
generated where it runs (`chunks.py`).
"""

from __future__ import annotations

import contextlib
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.config import Config
from iblf_jax.designs.sampling import design_bytes
from iblf_jax.errors import IblfError
from iblf_jax.estimate import mem_available as _mem_available  # tests patch it here
from iblf_jax.files import shell_line
from iblf_jax.process import require_x64
from iblf_jax.schema.execution import parse_scheduler
from iblf_jax.sweep.chunks import ChunkTask, run_chunk, sample_table
from iblf_jax.sweep.executors import LocalExecutor, make_executor
from iblf_jax.sweep.plan import SweepPlan, sample_count
from iblf_jax.sweep.store import Store, config_diff, fingerprint, new_invocation_id, now_iso

__all__ = [
    "IncompleteSweep",
    "read_rows",
    "run_chunk",
    "run_sweep",
    "sample_count",
    "sample_table",
]


class IncompleteSweep(IblfError):
    """Some chunks failed on every try; the others were written and `--resume` retries."""


def read_rows(out: str | Path) -> pd.DataFrame:
    """All rows written so far under `DIR/samples`, sorted by `sample_id`."""
    return Store(out).read_rows()


def host_bytes(plan: SweepPlan) -> int:
    """Host memory a sweep needs beyond the interpreter: the design a method must hold
    whole (LHS only), one chunk's tables and buffers, and the per-part bookkeeping."""
    cfg = plan.cfg
    columns = (
        len(cfg.param_names) + len(mt.metric_names(cfg.plant_model, cfg.spec().controller)) + 4
    )
    sw = cfg.sweep
    per_part = 600  # its plan entry, its check on resume, its task description
    chunk = 16 * 8 * plan.chunk_size * columns  # the chunk's tables, buffers and padding
    return design_bytes(dict(sw.vary), sw.method, sw.samples) + chunk + per_part * plan.n_parts


def check_size(plan: SweepPlan) -> None:
    """Refuse, before allocating anything, a sweep whose host-side tables cannot fit."""
    need, have = host_bytes(plan), _mem_available()
    if have is not None and need > 0.8 * have:
        cfg, sw = plan.cfg, plan.cfg.sweep
        if sw.method == "saltelli":  # a sensitivity study: its design is fixed
            what = f"sensitivity.base = {cfg.sensitivity.base} ({plan.samples} runs)"
            advice = "use a smaller sensitivity.base or a smaller sweep.chunk_size"
        else:
            what = f"sweep.samples = {plan.samples}"
            advice = "use fewer samples, a smaller chunk_size" + (
                ", or method sobol/random (which never hold the whole design)"
                if sw.method == "lhs"
                else ""
            )
        raise IblfError(
            f"{what}: needs about {need / 2**30:.1f} GiB of host memory ({sw.method} design, "
            f"chunk_size {sw.chunk_size}), {have / 2**30:.1f} GiB available; {advice}"
        )


def _precheck(store: Store, resume: bool, overwrite: bool, also=()) -> None:
    """The refusals `_prepare` would make, checked before the lock file is created, so a
    refused sweep leaves nothing behind (`_prepare` repeats them under the lock)."""
    if store.out.exists() and not store.out.is_dir():
        raise IblfError(f"output folder {str(store.out)!r} is a file, not a folder")
    store.check_shape()
    if (other := store.other_command()) is not None and (resume or overwrite):
        raise IblfError(f"{store.out} is an `iblf {other}` result folder, not a sweep's: "
                        f"resume it with `iblf {other} CONFIG --resume --out DIR`, or give "
                        "the sweep another --out")  # fmt: skip
    if resume and not store.ever_owned():
        raise IblfError(f"--resume: {store.out} holds no sweep (no config.toml); run without it")
    if not resume and not overwrite and store.contents():
        raise IblfError(
            f"{store.out} is not empty; use --resume to complete the sweep in it, "
            "or --overwrite to replace it"
        )
    if overwrite:
        store.refuse_foreign(also)


def _prepare(store: Store, text: str, resume: bool, overwrite: bool, also=()) -> None:
    """Refuse to mix sweeps: a non-empty DIR needs `--resume` (same config) or `--overwrite`."""
    store.check_shape()
    if resume:
        if not store.exists():
            raise IblfError(
                f"--resume: {store.out} holds no sweep (no config.toml); run without it"
            )
        old = store.read_config_text()
        edit = store.config_edit(fingerprint(old))
        if old != text and edit is not None and edit.written == fingerprint(text):
            diff = config_diff(text, old, ("written", "edited to"))
            print(f"iblf sweep: {store.config_path} was changed after its parts were written "
                  f"({diff}); the given config, which wrote them, is put back",
                  file=sys.stderr)  # fmt: skip
            store.write_config(text)
        elif old != text:
            raise IblfError(
                f"--resume: the config differs from the one in {store.config_path}: "
                f"{config_diff(old, text)}. Resume with the same config, or use --overwrite "
                "to start again"
            )
        elif edit is not None:  # resuming would re-run every part under the edited config
            raise IblfError(f"--resume: {edit.describe()}")
        return
    others = store.contents()
    if others and not overwrite:
        raise IblfError(
            f"{store.out} is not empty; use --resume to complete the sweep in it, "
            "or --overwrite to replace it"
        )
    if others:
        store.clear(also)
    store.write_config(text)


def _write_expect(store: Store, cfg: Config) -> None:
    """The config's `[expect]` rules beside its `config.toml` (outside the fingerprint:
    a rule judges the results, so adding one re-runs nothing), or none."""
    if cfg.expect is None:
        store.expect_path.unlink(missing_ok=True)
        return
    from iblf_jax.files import write_text_atomic
    from iblf_jax.schema.expect import expect_toml

    write_text_atomic(store.expect_path, expect_toml(cfg.expect))


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    def ver(pkg):
        try:
            return version(pkg)
        except PackageNotFoundError:
            return None

    return {
        "iblf-jax": ver("iblf-jax"),
        "jax": jax.__version__,
        "jaxlib": ver("jaxlib"),
        "numpy": np.__version__,
        "pandas": pd.__version__,
        "python": platform.python_version(),
    }


def _scheduler(cfg: Config, given: str | None) -> tuple[str | None, str]:
    """The scheduler a sweep runs on (`--scheduler`, else `execution.scheduler`) and the
    name its errors give it; a given one is checked before anything is written."""
    if given is None:  # the config's, validated when the config was loaded
        return cfg.execution.scheduler, "execution.scheduler"
    parse_scheduler(given, "--scheduler")
    return given, "--scheduler"


@contextlib.contextmanager
def _progress(plan: SweepPlan, done: set[int], quiet: bool):
    """A progress bar over all samples, starting at those of the parts already done."""
    if quiet:
        yield None
        return
    from tqdm import tqdm

    initial = sum(b - a for i, a, b in plan.parts() if i in done)
    with tqdm(total=plan.samples, initial=initial, unit="sample", unit_scale=True,
              smoothing=0.1, desc="sweep", dynamic_ncols=True, file=sys.stderr) as bar:  # fmt: skip
        yield bar


def _valid_parts(store: Store, plan: SweepPlan, quiet: bool) -> set[int]:
    """The parts on disk that prove their contents; the others are removed (and re-run)."""
    done = set()
    for check in store.check_parts(list(plan.parts()), plan.fingerprint):
        if check.problem is None:
            done.add(check.index)
            continue
        if not quiet:
            print(f"{check.path}: {check.problem}; running it again", file=sys.stderr)
        store.remove_part(check.index)
    return done


def _valid_rows(store: Store, plan: SweepPlan) -> int:
    """The rows of the parts on disk that prove their contents."""
    checks = store.check_parts(list(plan.parts()), plan.fingerprint)
    return sum(c.proof.rows for c in checks if c.problem is None)


def _tasks(plan: SweepPlan, out: Path, invocation: str, done: set[int],
           max_parts: int | None) -> list[ChunkTask]:  # fmt: skip
    """The chunk tasks of the parts not done (the first `max_parts` of them)."""
    todo = [p for p in plan.parts() if p[0] not in done][:max_parts]
    return [ChunkTask(str(out), plan.fingerprint, i, a, b, plan.chunk_size, invocation)
            for i, a, b in todo]  # fmt: skip


def _incomplete(failed: list, tried: int, out: Path) -> IncompleteSweep:
    names = ", ".join(f"{o.task.describe()}: {o.error}" for o in failed[:3])
    return IncompleteSweep(
        f"{len(failed)} of {tried} chunks failed on every try ({names}"
        f"{', ...' if len(failed) > 3 else ''}); the other parts are written and "
        f"`{shell_line(['iblf', 'sweep', 'CONFIG', '--resume', '--out', out])}` retries "
        "the failed ones"
    )


def _meta(plan: SweepPlan, store: Store, meta: dict, complete: bool, failed) -> dict:
    cfg, spec = plan.cfg, plan.cfg.spec()
    store.reconcile_invocations(meta)
    invs = meta.get("invocations", [])
    wall = sum(i.get("wall_time_s", 0.0) for i in invs)
    ran = sum(i.get("samples_run", 0) for i in invs)
    meta.update({
        "name": cfg.name, "plant": cfg.plant, "versions": _versions(),
        "devices": [str(d) for d in jax.devices()], "backend": jax.default_backend(),
        "dtype": spec.dtype, "dt": spec.dt, "t_final": spec.t_final,
        "n_steps": spec.steps_total,
        "projection": spec.projection, "controller": spec.controller,
        "samples": plan.samples, "chunk_size": cfg.sweep.chunk_size,
        "fingerprint": plan.fingerprint, "config_toml": plan.text, "complete": complete,
        "start_time": invs[0]["start_time"] if invs else now_iso(), "end_time": now_iso(),
        "wall_time_s": wall, "invocations": invs, "samples_run": ran,
        "samples_per_second": ran / wall if wall > 0 and ran else None,
        "failed_parts": [{"part": o.task.index, "samples": [o.task.start, o.task.stop - 1],
                          "error": o.error} for o in failed],
        "status_counts": store.status_counts(),
    })  # fmt: skip
    if cfg.simulation.coarse_dt is not None:  # a graded step (docs/design.md §3.7)
        meta.update(coarse_dt=cfg.simulation.coarse_dt, coarse_from=cfg.simulation.coarse_from)
    return meta


class _Tally:
    """What the executor reported so far: samples run, failed chunks, how the run ended."""

    def __init__(self):
        self.ran, self.failed, self.state = 0, [], "interrupted"

    def drain(self, outcomes, bar, quiet: bool) -> None:
        for outcome in outcomes:
            if outcome.result is None:
                self.failed.append(outcome)
                if not quiet:
                    print(f"{outcome.task.describe()} failed: {outcome.error}", file=sys.stderr)
                continue
            self.ran += 0 if outcome.result.reused else outcome.result.rows
            if bar is not None:
                bar.update(outcome.result.rows)
        self.state = "incomplete" if self.failed else "finished"


def run_sweep(
    cfg: Config,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    quiet: bool = False,
    max_parts: int | None = None,
    report: bool = True,
    scheduler: str | None = None,
    executor=None,
    also_owned: tuple[str, ...] = (),
    command: str = "sweep",
) -> Path:
    """`iblf sweep`: run every missing chunk of a sweep and write its results to `out`.

    `out` defaults to `results/NAME`. `scheduler` runs the chunks on Dask (`local:N` or
    a scheduler address; `None` runs them in this process); `executor` passes one
    directly. `max_parts` stops after that many new parts (for tests and for splitting
    long sweeps by hand); the folder is then resumable. `quiet` hides the progress bar
    and the notes about re-run parts. Raises `IncompleteSweep` (after writing every
    other part and `meta.json`) when some chunks failed on every try. `also_owned`:
    top-level files the calling command writes beside the sweep, which `overwrite` may
    delete with the sweep's own (under the lock); `command`: the command an interrupted
    run's resume line names (`sensitivity` runs its design through here). Returns the
    folder.
    """
    if resume and overwrite:
        raise IblfError("--resume and --overwrite exclude each other")
    out = Path(out) if out is not None else Path("results") / cfg.name
    plan = SweepPlan.of(cfg)  # the design check, the fingerprint and the chunks, once
    check_size(plan)
    require_x64(cfg.simulation.dtype)
    if cfg.simulation.audit:  # the audit re-runs samples in float64: refuse now, not after
        require_x64("float64")
    scheduler, where = _scheduler(cfg, scheduler)
    store = Store(out)
    _precheck(store, resume, overwrite, also_owned)
    own = executor is None  # connect (or start a LocalCluster) before writing anything
    executor = executor or make_executor(scheduler, cfg.execution.retries, where)
    with contextlib.ExitStack() as outer:
        if own:
            outer.callback(executor.close)
        outer.enter_context(store.lock("run a sweep"))
        _prepare(store, plan.text, resume, overwrite, also_owned)
        _write_expect(store, cfg)
        done = _valid_parts(store, plan, quiet)  # a part on disk is trusted once verified
        inv = new_invocation_id()
        tasks = _tasks(plan, out, inv, done, max_parts)
        meta, record = store.start_invocation(inv, scheduler or getattr(executor, "name", "custom"))
        store.write_meta(_meta(plan, store, meta, False, []))
        tally, t0 = _Tally(), time.perf_counter()
        try:
            with _progress(plan, done, quiet) as bar:
                tally.drain(executor.run(tasks), bar, quiet)
        finally:
            if own and tally.state != "finished":  # no worker of ours writes a part
                executor.close()  # after this (a finished run has none in flight)
            record.update(state=tally.state, end_time=now_iso(),
                          wall_time_s=time.perf_counter() - t0)  # fmt: skip
            rows = _valid_rows(store, plan)  # the parts now on disk, verified again
            complete = rows == plan.samples
            store.write_meta(_meta(plan, store, meta, complete, tally.failed))
            if tally.state == "interrupted":
                line = shell_line(["iblf", command, "CONFIG", "--resume", "--out", out])
                print(f"interrupted: {out} is resumable with `{line}`", file=sys.stderr)
        if tally.failed:
            raise _incomplete(tally.failed, len(tasks), out)
        if complete:  # the step-size audit (simulation.audit samples at dt / 2, float64)
            from iblf_jax.sweep.audit import audit_sweep

            audit_sweep(cfg, store, call=getattr(executor, "call", None))  # where chunks ran
        if complete and report:
            from iblf_jax.sweep.summary import write_summary

            write_summary(store, plan, rows, figures=True)  # the parts verified above
    return out


__all__ += ["LocalExecutor"]
