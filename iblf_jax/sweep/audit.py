"""Step-size audit of a sweep: re-run a few samples at `dt / 2` in float64 and compare.

A fixed-step RK4 sweep carries a discretisation error nobody sees. The audit re-runs
`simulation.audit` samples of a finished sweep (the worst samples of the main metrics,
the stiffest `ok` samples, then a seeded random draw of the others) with the same rollout
at half the step in float64, and reports, per metric, the largest absolute and relative
difference from the sweep's rows, and the fraction of samples whose `status` or
`fail_var` changed. The sweep is flagged when a margin or the tail tracking error
`z1_tail_max` moves by more than `simulation.audit_tol` (relative), when a sample moves
between `ok` and failed, or when a failed sample changes its failure kind (`status` or
`fail_var`) and its `t_fail` moves by more than `TIE_STEPS` steps of the sweep. A change
of kind within that is a *tie*: two bounds crossed within a step or two of each other,
which of them goes first is below the step's resolution at any `dt`; ties are reported
(`tie_ids`), not flagged. Tables in, a small record out; no files here.

Relative differences: a margin (`margin_x{i}`, `margin_u`, `margin_alpha{i}d`) is
measured against its bound (`kc_i`, `uc`, `kc_{i+1}` or `uc` for `alpha_{n,d}`), the
relative margin `margin_rel_min` as it is, every other metric against its own value.
Metrics are compared over the samples that stay `ok` in both runs: a failed sample's
metrics end at its failure, whose step moves with `dt`; for samples that fail in both,
the shift of `t_fail` is reported instead.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.bounds import state_bounds
from iblf_jax.config import Config
from iblf_jax.errors import IblfError
from iblf_jax.params import Spec
from iblf_jax.status import OK_LABEL

TINY = 1e-12  # floor of a metric's own scale (a zero tail error)
# A failure kind that changes while `t_fail` moves by at most this many steps of the
# sweep is a tie (module docstring). Measured on the main job: ties between `u` and
# `alpha_{2,d}` moved `t_fail` by 0.5-1.4 ms at dt = 1e-3..2e-3, at every dt.
TIE_STEPS = 2


@dataclass(frozen=True)
class MetricDiff:
    metric: str
    max_abs: float | None  # None: no sample stayed ok in both runs
    max_rel: float | None
    sample_id: int | None  # the sample with the largest relative difference
    checked: bool  # margins and tail errors count for the flag


@dataclass(frozen=True)
class Audit:
    samples: int
    dt: float
    dtype: str
    dt_ref: float
    dtype_ref: str
    tol: float
    sample_ids: tuple[int, ...]
    metrics: tuple[MetricDiff, ...]
    status_changed: float  # fraction of the audited samples
    outcome_changed: float  # of those, ok <-> failed (not one failure kind for another)
    fail_var_changed: float
    t_fail_max_shift: float | None  # over samples that fail in both runs
    changed_ids: tuple[int, ...]  # status or fail_var changed
    flagged_ids: tuple[int, ...]  # a checked metric beyond tol, or a status change (not a tie)
    flagged: bool
    wall_time_s: float
    worst: dict = field(default_factory=dict)  # metric -> sample_id of the worst rows picked
    tie_ids: tuple[int, ...] = ()  # failure kind changed within TIE_STEPS steps
    # a graded step (docs/design.md §3.7): (coarse_from, coarse_dt, coarse_dt of the re-run)
    coarse: tuple[float, float, float] | None = None
    # the error-controlled step (docs/design.md §3.9): (rtol, rtol of the re-run)
    rtol: tuple[float, float] | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("coarse", "rtol"):  # a fixed uniform step's record, as before
            if d[key] is None:
                del d[key]
        return d

    @property
    def largest(self) -> MetricDiff | None:
        """The checked metric with the largest relative difference."""
        checked = [m for m in self.metrics if m.checked and m.max_rel is not None]
        return max(checked, key=lambda m: m.max_rel) if checked else None


def checked_metric(name: str) -> bool:
    """Margins and the tail tracking error decide the flag; the rest is reported only.

    Not `z1_tail_rms` nor `z1_iae`: they average or sum over step ends, so the
    quadrature itself moves with `dt` (to first order for the RMS), not only the solution.
    """
    return name.startswith("margin_") or name == "z1_tail_max"


def _worst_ids(rows: pd.DataFrame) -> dict[str, int]:
    """The sample behind the worst value of each main metric (margins: all and ok)."""
    ok = rows[rows["status"] == OK_LABEL]
    picks = {}

    def pick(label, frame, metric, smallest):
        values = frame[metric].dropna()
        if len(values):
            idx = values.idxmin() if smallest else values.idxmax()
            picks[label] = int(frame.loc[idx, "sample_id"])

    pick("margin_rel_min (all)", rows, "margin_rel_min", True)
    for metric in [c for c in rows.columns if c.startswith("margin_")]:
        pick(metric, ok, metric, True)
    for metric in ("z1_tail_max", "z1_tail_rms", "u_abs_max", "udot_abs_max"):
        if metric in rows:
            pick(metric, ok, metric, False)
    return picks


def stiffest_ids(rows: pd.DataFrame, k: int) -> list[int]:
    """The `k` `ok` samples with the smallest filter time constant `min_i tau_i`.

    The step-size error is largest where the dynamics are fastest: in the dt study of the
    main job (docs/studies/step-size.md) the margins that moved most belonged to samples
    with `tau2` near its low end, not to the samples with the worst margins.
    """
    taus = [c for c in rows.columns if c.startswith("tau") and c[3:].isdigit()]
    ok = rows[rows["status"] == OK_LABEL]
    if not taus or k < 1 or not len(ok):
        return []
    fastest = ok[taus].min(axis=1).nsmallest(k).index
    return [int(i) for i in ok.loc[fastest, "sample_id"]]


def audit_ids(rows: pd.DataFrame, n: int, seed: int) -> tuple[np.ndarray, dict[str, int]]:
    """`n` sample ids: the worst samples first, then the stiffest `ok` ones (a quarter of
    `n`), then a seeded random draw of the rest."""
    worst = _worst_ids(rows)
    chosen = list(dict.fromkeys(worst.values()))[:n]
    stiff = [i for i in stiffest_ids(rows, n // 4 + len(chosen)) if i not in chosen]
    chosen += stiff[: max(0, min(n // 4, n - len(chosen)))]
    rest = np.setdiff1d(rows["sample_id"].to_numpy(), chosen)
    extra = np.random.default_rng(seed).permutation(rest)[: max(0, n - len(chosen))]
    ids = np.sort(np.concatenate([np.asarray(chosen, dtype=np.int64), extra]))
    return ids, worst


def reference_spec(cfg: Config) -> Spec:
    """The sweep's rollout (its integrator too) at half its step, in float64 (a graded
    step halves both of its steps, `coarse_from` unchanged); for the error-controlled
    step (`integrator = "tsit5"`) the same output grid at tolerances ten times tighter."""
    s = cfg.simulation
    if s.integrator == "tsit5":
        return replace(cfg.spec(), dtype="float64", rtol=s.rtol / 10, atol=s.atol / 10)
    coarse = s.coarse_dt / 2 if s.coarse_dt is not None else None
    return Spec.from_times(cfg.plant_model, s.t_final, s.dt / 2, s.settle_time,
                           projection=s.projection, dtype="float64",
                           controller=s.controller, integrator=s.integrator,
                           step="factored", coarse_dt=coarse,
                           coarse_from=s.coarse_from)  # fmt: skip


def _scale(metric: str, rows: pd.DataFrame, ref: pd.DataFrame, n: int) -> np.ndarray:
    """What a metric's difference is relative to (see the module docstring)."""
    if metric == "margin_rel_min":
        return np.ones(len(rows))
    bound = {m: b for _, m, b in state_bounds(n)}  # a margin relative to its bound
    if metric in bound:
        return rows[bound[metric]].to_numpy(float)
    return np.maximum(np.abs(ref[metric].to_numpy(float)), TINY)


def within_tie(t: np.ndarray, t_ref: np.ndarray, dt: float, dtype: str) -> np.ndarray:
    """Is each `t_fail` within `TIE_STEPS` steps `dt` of the reference's?

    Both are step counts times a step, rounded: the sweep's `(step + 1) * dt` in its own
    dtype (`integrate.py`), the reference's in float64 at `dt / 2`, so a shift of
    exactly `TIE_STEPS` steps comes out a little above or below `TIE_STEPS * dt`. The
    window's slack, 4 units in the last place of the later time in the sweep's dtype
    (float32 rounds a time of 10 s by up to 1e-6 s) and 1e-9 of itself, counts it
    whatever the rounding, and stays far below the half step `dt / 2` (the reference's
    grid) that separates it from the next shift (for float32 up to t = dt / 8 ulp(1),
    about 1000 s at dt = 1e-3).
    """
    slack = 4 * np.finfo(dtype).eps * np.fmax(np.abs(t), np.abs(t_ref))
    return np.abs(t - t_ref) <= TIE_STEPS * dt * (1 + 1e-9) + slack


def compare(rows: pd.DataFrame, ref: pd.DataFrame, cfg: Config, tol: float) -> dict:
    """The audit's numbers from the sweep's rows and the reference rows of the same samples."""
    rows, ref = rows.reset_index(drop=True), ref.reset_index(drop=True)
    if not np.array_equal(rows["sample_id"], ref["sample_id"]):
        raise ValueError("audit: the reference rows are not the same samples")
    n = cfg.plant_model.order
    ids = rows["sample_id"].to_numpy()
    changed = (rows["status"] != ref["status"]).to_numpy()
    outcome = ((rows["status"] == OK_LABEL) != (ref["status"] == OK_LABEL)).to_numpy()
    var_changed = (rows["fail_var"] != ref["fail_var"]).to_numpy()
    both_ok = ((rows["status"] == OK_LABEL) & (ref["status"] == OK_LABEL)).to_numpy()
    both_failed = ((rows["status"] != OK_LABEL) & ~changed).to_numpy()
    kind = (changed | var_changed) & ~outcome  # failed in both, another kind
    tie = kind & within_tie(rows["t_fail"].to_numpy(float), ref["t_fail"].to_numpy(float),
                            cfg.spec().dt_max, cfg.simulation.dtype)  # fmt: skip
    flagged = set(ids[outcome | (kind & ~tie)].tolist())
    diffs = []
    for metric in mt.metric_names(cfg.plant_model, cfg.spec().controller):
        a, b = rows[metric].to_numpy(float), ref[metric].to_numpy(float)
        err = np.abs(a - b)
        rel = err / _scale(metric, rows, ref, n)
        use = both_ok & np.isfinite(err)
        if not use.any():
            diffs.append(MetricDiff(metric, None, None, None, checked_metric(metric)))
            continue
        k = int(np.flatnonzero(use)[np.argmax(rel[use])])
        diffs.append(MetricDiff(metric, float(err[use].max()), float(rel[k]), int(ids[k]),
                                checked_metric(metric)))  # fmt: skip
        if checked_metric(metric):
            flagged |= set(ids[use & (rel > tol)].tolist())
    shift = np.abs(rows["t_fail"].to_numpy(float) - ref["t_fail"].to_numpy(float))[both_failed]
    return {
        "metrics": tuple(diffs),
        "status_changed": float(changed.mean()) if len(ids) else 0.0,
        "outcome_changed": float(outcome.mean()) if len(ids) else 0.0,
        "fail_var_changed": float(var_changed.mean()) if len(ids) else 0.0,
        "t_fail_max_shift": float(shift.max()) if len(shift) else None,
        "changed_ids": tuple(int(i) for i in ids[changed | var_changed]),
        "flagged_ids": tuple(sorted(int(i) for i in flagged)),
        "tie_ids": tuple(int(i) for i in ids[tie]),
    }


def _here(fn, *args):
    return fn(*args)


def run_audit(cfg: Config, rows: pd.DataFrame, n: int | None = None, call=None) -> Audit:
    """Re-run `n` (default `simulation.audit`) samples of a sweep at `dt / 2` in float64.

    `rows` are the sweep's result rows (every parameter, status and metric per sample).
    `call(fn, *args)` runs the re-run where the sweep's chunks run (an executor's
    `call`); by default, here.
    """
    from iblf_jax.sweep.chunks import run_chunk

    sim = cfg.simulation
    n = sim.audit if n is None else n
    if n < 1:
        raise IblfError(f"simulation.audit = {n!r}: the audit needs at least one sample")
    t0 = time.perf_counter()
    rows = rows.sort_values("sample_id").reset_index(drop=True)
    ids, worst = audit_ids(rows, min(n, len(rows)), cfg.sweep.seed if cfg.sweep else 0)
    picked = rows[rows["sample_id"].isin(ids)].reset_index(drop=True)
    spec = reference_spec(cfg)
    ref = (call or _here)(run_chunk, spec, picked, len(picked))
    numbers = compare(picked, ref, cfg, sim.audit_tol)
    return Audit(
        samples=len(picked), dt=sim.dt, dtype=sim.dtype, dt_ref=spec.dt, dtype_ref=spec.dtype,
        tol=sim.audit_tol, sample_ids=tuple(int(i) for i in ids),
        flagged=bool(numbers["flagged_ids"]), wall_time_s=time.perf_counter() - t0,
        worst=worst, **numbers,
        coarse=None if sim.coarse_dt is None else (sim.coarse_from, sim.coarse_dt,
                                                    sim.coarse_dt / 2),
        rtol=None if sim.integrator != "tsit5" else (sim.rtol, spec.rtol),
    )  # fmt: skip


def _g(v) -> str:
    return "—" if v is None else f"{v:.3g}"


def _ties(a: dict) -> str:
    n = len(a.get("tie_ids", ()))
    return f"; {n} failure-kind tie{'s' if n != 1 else ''} within {TIE_STEPS} steps" if n else ""


def verdict(audit: Audit | dict) -> str:
    """One line: passed, or flagged with the samples involved."""
    a = audit if isinstance(audit, dict) else audit.to_dict()
    checked = [m for m in a["metrics"] if m["checked"] and m["max_rel"] is not None]
    top = max(checked, key=lambda m: m["max_rel"]) if checked else None
    biggest = f"largest relative difference {_g(top['max_rel'])} ({top['metric']})" if top else (
        "no sample stayed ok in both runs")  # fmt: skip
    then, then_ref = "", ""
    if a.get("coarse"):  # a graded step: both of its steps
        start, coarse, coarse_ref = a["coarse"]
        then, then_ref = (f" to {start:g} s, then {coarse:g}",
                          f" to {start:g} s, then {coarse_ref:g}")  # fmt: skip
    if a.get("rtol"):  # the error-controlled step: the same output grid, tighter
        then, then_ref = f", rtol = {a['rtol'][0]:g}", f", rtol = {a['rtol'][1]:g}"
    head = (f"step-size audit ({a['samples']} samples at dt = {a['dt_ref']:g}{then_ref} in "
            f"{a['dtype_ref']} against the sweep's dt = {a['dt']:g}{then}, {a['dtype']}): "
            f"{biggest}, "
            f"status changed for {a['status_changed']:.0%} "
            f"(ok <-> failed for {a.get('outcome_changed', 0.0):.0%}"
            f"{_ties(a)})")  # fmt: skip
    if not a["flagged"]:
        return f"{head}: passed (tolerance {a['tol']:g})"
    ids = a["flagged_ids"]
    more = f" and {len(ids) - 10} more" if len(ids) > 10 else ""
    return (f"{head}: FLAGGED beyond tolerance {a['tol']:g}, samples "
            f"{', '.join(map(str, ids[:10]))}{more}; try a smaller "
            f"{'simulation.rtol and atol' if a.get('rtol') else 'simulation.dt'}"
            f"{' or simulation.coarse_dt' if a.get('coarse') else ''}")  # fmt: skip


def markdown(audit: Audit | dict) -> list[str]:
    """The audit as lines of markdown for the top of `summary.md`."""
    a = audit if isinstance(audit, dict) else audit.to_dict()
    lines = ["## Step-size audit", "", verdict(a) + ".", ""]
    lines += [
        f"Re-run samples (the worst of the main metrics, the stiffest, then drawn at random): "
        f"{', '.join(map(str, a['sample_ids']))}. Differences over the samples `ok` in both "
        "runs; margins relative to their bound, other metrics to their own value; "
        f"`fail_var` changed for {a['fail_var_changed']:.0%}"
        + (
            ""
            if a["t_fail_max_shift"] is None
            else f"; largest `t_fail` shift (failed in both) {a['t_fail_max_shift']:.3g} s"
        )
        + f". Audit time {a['wall_time_s']:.1f} s.",
        "",
        "| metric | max abs diff | max rel diff | sample | decides the flag |",
        "|---|---|---|---|---|",
    ]
    for m in a["metrics"]:
        sid = "—" if m["sample_id"] is None else str(m["sample_id"])
        lines.append(f"| {m['metric']} | {_g(m['max_abs'])} | {_g(m['max_rel'])} | {sid} | "
                     f"{'yes' if m['checked'] else 'no'} |")  # fmt: skip
    return lines


# Above this many rows the audit picks its samples from a pool, not from every row.
POOL_ROWS = 200_000


def audit_pool(store, n: int, seed: int) -> pd.DataFrame:
    """The rows the audit picks from, in memory bounded whatever the sample count.

    Up to `POOL_ROWS` rows: all of them. Beyond, part by part: each part's worst samples
    and its stiffest `ok` ones (so the picks of `audit_ids` are exactly those it would
    make from all rows, ties included: a part's worst or stiffest includes the global
    one), plus the rows of a seeded random draw of `4 n` sample ids.
    """
    total = sum(store.status_counts().values())
    if total <= POOL_ROWS:
        return store.read_rows()
    rng = np.random.default_rng(seed)
    drawn = set(rng.choice(total, size=min(total, 4 * n), replace=False).tolist())
    keep = []
    for part in store.iter_parts():
        ids = set(_worst_ids(part).values()) | set(stiffest_ids(part, n // 4 + 64)) | drawn
        keep.append(part[part["sample_id"].isin(ids)])
    return pd.concat(keep, ignore_index=True).sort_values("sample_id").reset_index(drop=True)


def audit_sweep(cfg: Config, store, call=None) -> dict | None:
    """Audit a complete sweep once and keep the record in its `meta.json` under "audit".

    Skipped when `simulation.audit = 0`, or when `meta.json` already holds the audit of
    this config (a resumed or re-summarised sweep does not pay for it again).
    """
    if not cfg.simulation.audit:
        return None
    meta = store.read_meta()
    old = meta.get("audit")
    if old and old.get("fingerprint") == meta.get("fingerprint"):
        return old
    pool = audit_pool(store, cfg.simulation.audit, cfg.sweep.seed)
    record = run_audit(cfg, pool, call=call).to_dict()
    record["fingerprint"] = meta.get("fingerprint")
    meta["audit"] = record
    store.write_meta(meta)
    return record


def warning(out) -> str | None:
    """The one-line warning of a flagged audit in the sweep folder `out`, else None."""
    from iblf_jax.sweep.store import Store

    audit = Store(out).read_meta().get("audit")
    if not audit or not audit["flagged"]:
        return None
    return f"{verdict(audit)}; see {Store(out).out / 'summary.md'}"
