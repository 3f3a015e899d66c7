"""`iblf sensitivity`: a Saltelli design run as a sweep, then its Sobol' indices.

The design (`iblf_jax.designs.saltelli`) is a sweep method of its own, `"saltelli"`, so
the study is `run_sweep` of a derived config (the same parts, progress, resume,
executors and step-size audit as `iblf sweep`) into `results/NAME/sensitivity/`, then
the analysis of its rows: `sensitivity.parquet`, `sensitivity.md`, `sensitivity.png`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import pandas as pd

from iblf_jax.config import Config, load_config
from iblf_jax.designs.saltelli import rows_per_base
from iblf_jax.designs.vary import Range
from iblf_jax.errors import IblfError
from iblf_jax.files import write_atomic, write_text_atomic
from iblf_jax.schema.sensitivity import Sensitivity
from iblf_jax.sensitivity import report
from iblf_jax.sensitivity.analysis import output_table, sobol_indices
from iblf_jax.status import OK_LABEL
from iblf_jax.sweep.store import Store

FILES = ("sensitivity.parquet", "sensitivity.md", "sensitivity.png")


@dataclass(frozen=True)
class SensitivityResult:
    out: Path
    indices: pd.DataFrame  # output, parameter, S1, S1_conf, ST, ST_conf, mean, variance
    markdown: str


def sensitivity_config(cfg: Config) -> Config:
    """The sweep of a config's Saltelli design over its `[sweep.vary]` box.

    `[sensitivity]` (or its defaults) sets the base count `N` and the seed; a grid axis
    is taken as its range (`count` dropped), a list of values as a discrete input.
    """
    if cfg.sweep is None or not cfg.sweep.vary:
        raise IblfError("iblf sensitivity needs a [sweep.vary] table: the box to analyse")
    sens = cfg.sensitivity or Sensitivity()
    vary = {k: replace(v, count=None) if isinstance(v, Range) else v
            for k, v in cfg.sweep.vary.items()}  # fmt: skip
    samples = sens.base * rows_per_base(len(vary))
    sweep = replace(cfg.sweep, method="saltelli", samples=samples, seed=sens.seed, vary=vary)
    return replace(cfg, sweep=sweep, sensitivity=sens)


def analyse(out: str | Path) -> SensitivityResult:
    """Indices, table and figure from the rows of a finished sensitivity sweep in `out`,
    written under the folder's owner lock."""
    store = Store(out)
    if not store.exists():
        raise IblfError(f"{store.out}: not a sensitivity sweep folder (no config.toml)")
    with store.lock("write a sensitivity analysis"):
        return _analyse(store)


def _analyse(store: Store) -> SensitivityResult:
    out = store.out
    cfg = load_config(store.config_path)
    if cfg.sweep is None or cfg.sweep.method != "saltelli" or cfg.sensitivity is None:
        raise IblfError(f"{out}: not a sensitivity sweep (sweep.method is not 'saltelli')")
    rows = store.read_rows()
    if len(rows) != cfg.sweep.samples:
        raise IblfError(
            f"{out}: {len(rows)} of {cfg.sweep.samples} design rows on disk; finish the sweep "
            "with `iblf sensitivity CONFIG --resume` first"
        )
    sens = cfg.sensitivity
    values = output_table(rows, sens.outputs)
    params = list(cfg.sweep.vary)
    indices = sobol_indices(values, params, resamples=sens.resamples, seed=sens.seed)
    failed = float(values["failed"].mean()) if "failed" in values else float(
        (rows["status"] != OK_LABEL).mean())  # fmt: skip
    intro = [
        f"Saltelli design over {len(params)} parameters of `{cfg.name}` (plant `{cfg.plant}`): "
        f"N = {sens.base} base points, {len(rows)} runs of {cfg.simulation.t_final:g} s at "
        f"{cfg.simulation.steps} ({cfg.simulation.dtype}); {failed:.1%} of the runs failed; "
        f"{sens.resamples} bootstrap resamples.",
        "",
    ]
    audit = _audit_line(store)
    if audit:
        intro += [audit + ".", ""]
    text = report.markdown(indices, title=f"Sensitivity of `{cfg.name}`", lines_before=intro)
    write_atomic(out / FILES[0], lambda f: indices.to_parquet(f, index=False))
    write_text_atomic(out / FILES[1], text)
    report.figure(indices, out / FILES[2],
                  title=f"{cfg.name}: Sobol' indices, N = {sens.base}")  # fmt: skip
    return SensitivityResult(out, indices, text)


def _audit_line(store: Store) -> str | None:
    audit = store.read_meta().get("audit")
    if not audit:
        return None
    from iblf_jax.sweep.audit import verdict

    return verdict(audit)


def sensitivity(
    cfg: Config,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    quiet: bool = False,
) -> SensitivityResult:
    """`iblf sensitivity`: run the Saltelli design of `cfg` as a sweep, then its indices.

    `out` defaults to `results/NAME/sensitivity`. `resume` completes an interrupted
    study; `overwrite` replaces one. Returns the indices and the markdown table.
    """
    from iblf_jax.sweep.runner import run_sweep

    derived = sensitivity_config(cfg)
    out = Path(out) if out is not None else Path("results") / cfg.name / "sensitivity"
    run_sweep(derived, out, resume=resume, overwrite=overwrite, quiet=quiet, report=False,
              also_owned=FILES, command="sensitivity")  # fmt: skip
    result = analyse(out)
    if not quiet:
        print(result.markdown)
    return result
