"""What a chunk is, and how one is run: the task an executor hands to a worker.

A chunk is plain data (`ChunkTask`: the result folder, the config fingerprint, the part
index and its `sample_id` range): tiny, picklable, the same on every machine. A worker
reads the config from the folder, checks its fingerprint, generates the chunk's samples
from the design alone (`sampling.draw_chunk`: no table of all samples anywhere), builds
(or reuses) its jitted rollout once per process, runs the chunk and writes its part
through the store. It returns a few numbers, never rows.
"""

from __future__ import annotations

import functools
import time
import tomllib
from dataclasses import dataclass

import numpy as np
import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.batching import run_padded
from iblf_jax.config import Config, parse_config
from iblf_jax.designs.sampling import draw_chunk
from iblf_jax.params import Spec
from iblf_jax.sweep.plan import sample_count
from iblf_jax.sweep.store import PartProof, Store, fingerprint, now_iso


def chunk_table(cfg: Config, start: int, stop: int) -> pd.DataFrame:
    """`sample_id` and every parameter (varied or not) for samples `start..stop-1`.

    Deterministic and chunk-local: equal, row for row, to the same rows of the whole
    design, so a resumed sweep or another worker regenerates exactly the same samples.
    """
    sw = cfg.sweep
    drawn = draw_chunk(dict(sw.vary), sw.method, sw.samples, sw.seed, start, stop)
    m = stop - start
    cols = {"sample_id": np.arange(start, stop, dtype=np.int64)}
    for name in cfg.param_names:
        cols[name] = drawn[name] if name in drawn else np.full(m, cfg.params[name], np.float64)
    return pd.DataFrame(cols)


def sample_table(cfg: Config) -> pd.DataFrame:
    """Every sample of a sweep (all N rows: for small sweeps, tests and notebooks)."""
    return chunk_table(cfg, 0, sample_count(cfg))


def run_chunk(
    spec: Spec, chunk: pd.DataFrame, size: int, devices=None, drop_failed: bool = False
) -> pd.DataFrame:
    """Run one chunk of samples padded to `size` (`batching.run_padded`; `drop_failed`:
    the failed samples dropped between segments of the horizon); its rows."""
    m = len(chunk)
    if m > size:
        raise ValueError(f"chunk of {m} rows exceeds chunk_size {size}")
    params = {n: chunk[n].to_numpy() for n in spec.param_names}
    decoded = mt.decode(run_padded(spec, params, size, devices, drop_failed), spec.plant)
    rows = chunk.reset_index(drop=True).copy()
    for key in ("status", "t_fail", "fail_var", *mt.metric_names(spec.plant, spec.controller)):
        rows[key] = decoded[key]
    return rows


# ---------------------------------------------------------------- the task


@dataclass(frozen=True)
class ChunkTask:
    """One chunk to run: plain data, all a worker needs besides the shared folder."""

    out: str  # the result folder (a path every worker sees)
    fingerprint: str  # of the config in `out/config.toml`
    index: int
    start: int
    stop: int
    size: int  # the compiled batch size (the sweep's chunk size)
    invocation: str = ""

    @property
    def key(self) -> str:
        """A deterministic task key that names the part (Dask's task key)."""
        return f"iblf-{self.fingerprint[:12]}-part-{self.index:05d}"

    def describe(self) -> str:
        return f"part {self.index} (samples {self.start}..{self.stop - 1})"


@dataclass(frozen=True)
class ChunkResult:
    """What a task returns: a few numbers."""

    index: int
    rows: int
    compute_s: float
    reused: bool = False  # a valid part was already there (a re-run after a lost worker)


@functools.lru_cache(maxsize=4)
def _config_from_text(text: str) -> Config:
    return parse_config(tomllib.loads(text))


def execute(task: ChunkTask, devices=None) -> ChunkResult:
    """Run one chunk and write its part (on whichever process executes the task)."""
    store = Store(task.out)
    text = store.read_config_text()
    if fingerprint(text) != task.fingerprint:
        raise RuntimeError(f"{store.config_path} changed since the sweep started; not writing")
    check = store.verify_part(task.index, task.start, task.stop, task.fingerprint)
    if check.problem is None:  # written already, e.g. by a worker that died after writing
        return ChunkResult(task.index, task.stop - task.start, 0.0, reused=True)
    cfg = _config_from_text(text)
    t0 = time.perf_counter()
    chunk = chunk_table(cfg, task.start, task.stop)
    rows = run_chunk(cfg.spec(), chunk, task.size, devices, cfg.sweep.drop_failed)
    compute = time.perf_counter() - t0
    proof = PartProof(task.index, task.start, task.stop, task.fingerprint, task.invocation,
                      compute, now_iso())  # fmt: skip
    store.write_part(rows, proof)
    return ChunkResult(task.index, len(rows), compute)
