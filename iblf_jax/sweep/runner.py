"""`iblf sweep`: config -> samples -> compiled chunks -> parquet parts (no numerics here).

One `jax.vmap` of the single-sample rollout, jitted once per sweep for a fixed chunk size;
the last chunk is padded and its padding never written. Each chunk becomes one parquet
part, written to a temporary name and renamed, so an interrupted sweep leaves only whole
parts behind and `--resume` runs just the missing ones.
"""

from __future__ import annotations

import functools
import json
import math
import platform
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.config import Config, to_toml
from iblf_jax.files import write_atomic, write_text_atomic
from iblf_jax.integrate import simulate
from iblf_jax.params import Spec, param_names
from iblf_jax.sweep.sampling import check_design, draw_samples

SAMPLES_DIR = "samples"
PART = "part-{:05d}.parquet"

# Incremented each time the batched rollout is traced: a test counts recompiles with it.
TRACE_COUNT = 0


def sample_count(cfg: Config) -> int:
    """Samples in a sweep: `sweep.samples`, or the grid size for method `grid`."""
    sw = cfg.sweep
    return check_design(dict(sw.vary), sw.method, sw.samples)


def sample_table(cfg: Config) -> pd.DataFrame:
    """`sample_id` and every parameter (varied or not) for every sample, in order.

    Deterministic: the same config always gives the same table, so a resumed sweep
    regenerates exactly the samples of its missing parts.
    """
    if cfg.sweep is None:
        raise ValueError("the config has no [sweep] table: nothing to sweep")
    n = sample_count(cfg)
    drawn = draw_samples(dict(cfg.sweep.vary), cfg.sweep.method, cfg.sweep.samples, cfg.sweep.seed)
    cols = {"sample_id": np.arange(n, dtype=np.int64)}
    for name in param_names(cfg.plant_model):
        cols[name] = drawn[name] if name in drawn else np.full(n, cfg.params[name], np.float64)
    return pd.DataFrame(cols)


@functools.lru_cache(maxsize=16)
def batched_rollout(spec: Spec, fast: bool = True) -> Callable:
    """The jitted `vmap` of `simulate` over a chunk: a dict of `(chunk,)` arrays in.

    `fast` selects the factored-weights RK4 step (`iblf_jax.fast`); `False` runs
    the plain reference step, which the accuracy test compares it with.
    """

    def run(params):
        global TRACE_COUNT
        TRACE_COUNT += 1
        return jax.vmap(lambda p: simulate(p, spec, fast))(params)

    return jax.jit(run)


def batch_sharding(size: int):
    """Shard a batch of `size` across the local devices (every CPU core, or the GPUs).

    Returns `(sharding, padded size)`: the size rounded up to a multiple of the devices.
    """
    devices = jax.local_devices()
    mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
    padded = -(-size // len(devices)) * len(devices)
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")), padded


def run_chunk(spec: Spec, chunk: pd.DataFrame, size: int) -> pd.DataFrame:
    """Run one chunk of samples padded to `size`; the rows of the real samples only.

    The padding repeats the last sample (so it fails or not like a real one) and is
    dropped before anything is returned.
    """
    names = param_names(spec.plant)
    m = len(chunk)
    if m > size:
        raise ValueError(f"chunk of {m} rows exceeds chunk_size {size}")
    sharding, size = batch_sharding(size)
    pad = np.concatenate([np.arange(m), np.full(size - m, m - 1)])
    dtype = spec.jnp_dtype
    params = {n: np.asarray(chunk[n].to_numpy()[pad], dtype=dtype) for n in names}
    params = jax.device_put(params, sharding)
    cols = jax.device_get(batched_rollout(spec)(params))
    decoded = mt.decode({k: np.asarray(v)[:m] for k, v in cols.items()}, spec.plant)
    rows = chunk.reset_index(drop=True).copy()
    for key in ("status", "t_fail", "fail_var", *mt.metric_names(spec.plant)):
        rows[key] = decoded[key]
    return rows


def _part_path(out: Path, index: int) -> Path:
    return out / SAMPLES_DIR / PART.format(index)


def _done_parts(out: Path, n_parts: int, chunk: int, n: int) -> set[int]:
    """Parts already on disk whose row count is what they must hold."""
    import pyarrow.parquet as pq

    done = set()
    for i in range(n_parts):
        path = _part_path(out, i)
        if path.is_file():
            expected = min(chunk, n - i * chunk)
            if pq.ParquetFile(path).metadata.num_rows == expected:
                done.add(i)
    return done


def _prepare_dir(cfg: Config, out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to mix sweeps: a non-empty DIR needs `--resume` (same config) or `--overwrite`."""
    text = to_toml(cfg)
    existing = out / "config.toml"
    nonempty = out.exists() and any(out.iterdir())
    if resume:
        if not existing.is_file():
            raise ValueError(f"--resume: {out} holds no sweep (no config.toml); run without it")
        old = existing.read_text()
        if old != text:
            diff = _config_diff(old, text)
            raise ValueError(
                f"--resume: the config differs from the one in {existing}: {diff}. "
                "Resume with the same config, or use --overwrite to start again"
            )
        return
    if nonempty and not overwrite:
        raise ValueError(
            f"{out} is not empty; use --resume to complete the sweep in it, "
            "or --overwrite to replace it"
        )
    if nonempty and overwrite:
        _clear(out)
    write_text_atomic(existing, text)


def _config_diff(old: str, new: str) -> str:
    a = [line for line in old.splitlines() if line.strip()]
    b = [line for line in new.splitlines() if line.strip()]
    gone = [line for line in a if line not in b]
    added = [line for line in b if line not in a]
    return f"on disk {gone[:4]} vs now {added[:4]}"


def _clear(out: Path) -> None:
    """Remove what a sweep writes (and nothing else) from `out`."""
    import shutil

    files = ("config.toml", "meta.json", "summary.md", "summary.parquet", "summary_bins.parquet")
    folders = (SAMPLES_DIR, "figures")
    foreign = [p.name for p in out.iterdir() if p.name not in files + folders]
    if foreign:  # checked before anything is deleted
        raise ValueError(
            f"--overwrite: {out} holds files a sweep did not write: {foreign[:5]}; "
            "nothing was deleted"
        )
    for name in files:
        (out / name).unlink(missing_ok=True)
    for name in folders:
        shutil.rmtree(out / name, ignore_errors=True)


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


def read_rows(out: str | Path) -> pd.DataFrame:
    """All rows written so far under `DIR/samples`, sorted by `sample_id`."""
    folder = Path(out) / SAMPLES_DIR
    if not folder.is_dir() or not any(folder.glob("part-*.parquet")):
        raise ValueError(f"{out}: no result parts under {folder}")
    return pd.read_parquet(folder).sort_values("sample_id").reset_index(drop=True)


def _progress(total: int, initial: int, quiet: bool):
    if quiet:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="sample", unit_scale=True, smoothing=0.1,
                desc="sweep", dynamic_ncols=True)  # fmt: skip


def run_sweep(
    cfg: Config,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    quiet: bool = False,
    max_parts: int | None = None,
    report: bool = True,
) -> Path:
    """`iblf sweep`: run every missing chunk of a sweep and write its results to `out`.

    `out` defaults to `results/NAME`. `max_parts` stops after that many new parts (for
    tests and for splitting long sweeps by hand); the folder is then resumable.
    Returns the output folder.
    """
    if cfg.sweep is None:
        raise ValueError("the config has no [sweep] table: nothing to sweep")
    out = Path(out) if out is not None else Path("results") / cfg.name
    spec = cfg.spec()
    samples = sample_table(cfg)  # validates the [sweep] table before anything is written
    n, chunk = len(samples), cfg.sweep.chunk_size
    chunk = min(chunk, n)
    n_parts = math.ceil(n / chunk)
    _prepare_dir(cfg, out, resume, overwrite)
    done = _done_parts(out, n_parts, chunk, n)
    todo = [i for i in range(n_parts) if i not in done]
    if max_parts is not None:
        todo = todo[:max_parts]

    started = datetime.now(UTC)
    t0 = time.perf_counter()
    bar = _progress(n, sum(min(chunk, n - i * chunk) for i in done), quiet)
    ran = 0
    interrupted = False
    try:
        for i in todo:
            rows = run_chunk(spec, samples.iloc[i * chunk : (i + 1) * chunk], chunk)
            write_atomic(_part_path(out, i), lambda f, rows=rows: rows.to_parquet(f, index=False))
            ran += len(rows)
            if bar is not None:
                bar.update(len(rows))
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - t0
        complete = len(_done_parts(out, n_parts, chunk, n)) == n_parts
        _write_meta(cfg, out, spec, started, wall, ran, n, complete)
        if interrupted:
            print(f"interrupted: {out} is resumable with `iblf sweep CONFIG --resume --out {out}`")
    if complete and report:
        from iblf_jax.sweep.summary import summarize

        result = summarize(out, figures=True)
        if not quiet:
            print(result.markdown)
    return out


def _write_meta(cfg, out: Path, spec: Spec, started, wall: float, ran: int, n: int, complete: bool):
    counts = {}
    folder = out / SAMPLES_DIR
    if folder.is_dir() and any(folder.glob("part-*.parquet")):  # one column, not the table
        counts = pd.read_parquet(folder, columns=["status"])["status"].value_counts().to_dict()
    # Timing adds up over the invocations of one sweep (a resumed sweep keeps its start).
    previous = {}
    if (out / "meta.json").is_file():
        previous = json.loads((out / "meta.json").read_text())
    wall_total = previous.get("wall_time_s", 0.0) + wall
    ran_total = previous.get("samples_run", 0) + ran
    meta = {
        "name": cfg.name,
        "plant": cfg.plant,
        "versions": _versions(),
        "devices": [str(d) for d in jax.devices()],
        "backend": jax.default_backend(),
        "dtype": spec.dtype,
        "dt": spec.dt,
        "t_final": spec.t_final,
        "n_steps": spec.n_steps,
        "projection": spec.projection,
        "samples": n,
        "chunk_size": cfg.sweep.chunk_size,
        "complete": complete,
        "start_time": previous.get("start_time", started.isoformat()),
        "end_time": datetime.now(UTC).isoformat(),
        "wall_time_s": wall_total,
        "invocations": previous.get("invocations", 0) + 1,
        "samples_run": ran_total,
        "samples_per_second": ran_total / wall_total if wall_total > 0 and ran_total else None,
        "status_counts": {k: int(v) for k, v in counts.items()},
    }
    write_text_atomic(out / "meta.json", json.dumps(meta, indent=2))
