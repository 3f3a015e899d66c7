"""How a batch of rollouts is padded, sharded and run: one owner for the sweep, the audit,
the search, the probability estimators and the benchmarks.

- `batch_sharding(size)`: a batch is split over the local devices (a 1-D mesh, axis
  `"batch"`), each device's share a multiple of `LANES` samples.
- `batched_rollout(spec)`: the jitted rollout of a dict of `(batch,)` parameter
  arrays (`integrate.simulate_batch`, per device under `jax.shard_map` for the located
  projection).
- `run_padded(spec, params, size)`: numpy parameters of `m <= size` samples in, padded
  with repeats of the last sample, run (an error-controlled step on a refilled pool of
  lanes, `lane_pool`), and the `m` real rows of raw output columns out.

Why `LANES`: XLA:CPU runs a batch in SIMD vectors (up to 16 float32 lanes with AVX-512)
plus a scalar remainder loop, whose sin/cos/log1p round differently in the last bit;
with no remainder a sample's result does not depend on its slot, on the batch size or on
the number of devices, so an in-process sweep, a Dask worker with one device, a resumed
sweep, a search batch and its batch-of-one re-run give the same numbers bit for bit.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import numpy as np

from iblf_jax import executables
from iblf_jax.integrate import simulate_batch
from iblf_jax.lane_pool import pool_rollout
from iblf_jax.params import Spec, program_key, with_traced
from iblf_jax.segments import segmented_rollout

LANES = 16

# Incremented each time the batched rollout is traced: a test counts recompiles with it.
TRACE_COUNT = 0


def batch_sharding(size: int, devices=None):
    """Shard a batch of `size` across `devices` (default: every local device).

    Returns `(sharding, padded size)`: the size rounded up so that every device gets a
    multiple of `LANES` samples.
    """
    devices = list(devices) if devices is not None else jax.local_devices()
    mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
    block = len(devices) * LANES
    padded = -(-size // block) * block
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")), padded


def batched_rollout(spec: Spec, mesh=None) -> Callable:
    """The jitted `vmap` of `simulate` over a batch: a dict of `(batch,)` arrays in.

    `spec.step` picks the RK4 step (`"factored"`, what `Config.spec` gives, or the plain
    `"reference"`, which the accuracy tests compare it with). For
    `projection = "located"` (`integrate.simulate_batch`) and a `mesh` (the batch's, from
    `batch_sharding`), each device runs its own share (`jax.shard_map`), so that which
    samples take the split step is decided per device, without communication. Built
    once per `params.program_key(spec)`: the settle step and the horizon are arguments.
    """
    key, traced = program_key(spec)
    run = _batched(key, mesh)
    return lambda params: run(params, traced)


@functools.lru_cache(maxsize=16)
def _batched(key: Spec, mesh) -> Callable:
    return batched_program(key, mesh)


def batched_program(key: Spec, mesh, name: str = "run") -> Callable:
    """The jitted batched rollout of a `program_key` key over `mesh`, named `jit_NAME`."""

    def run(params, traced):
        global TRACE_COUNT
        TRACE_COUNT += 1
        batch = lambda q, s: simulate_batch(q, with_traced(key, s))  # noqa: E731
        if key.projection == "located" and mesh is not None:
            axis, whole = jax.sharding.PartitionSpec("batch"), jax.sharding.PartitionSpec()
            batch = jax.shard_map(batch, mesh=mesh, in_specs=(axis, whole), out_specs=axis,
                                  check_vma=False)  # fmt: skip
        return batch(params, traced)

    run.__name__ = name
    return jax.jit(run)


def pad_index(m: int, size: int) -> np.ndarray:
    """Rows `0..m-1`, then the last row repeated up to `size` (padding that fails or not
    like a real sample, and is dropped before anything is returned)."""
    if not 0 < m <= size:
        raise ValueError(f"{m} rows do not fit a batch of {size}")
    return np.concatenate([np.arange(m), np.full(size - m, m - 1)])


def run_padded(
    spec: Spec, params: dict, size: int, devices=None, drop_failed: bool = False
) -> dict[str, np.ndarray]:
    """Run `m <= size` samples (`params`: name -> `(m,)` array, cast to the spec's dtype)
    padded to `size` and to whole `LANES` per device; the raw output columns of the `m`
    real samples, as numpy arrays.

    `drop_failed`: run the horizon in segments with the failed samples dropped between
    them (`segments.segmented_rollout`: the same rows, to rounding once compacted, for
    the cost of the survivors and a compile per bucketed batch size). An
    error-controlled `spec` (`integrator = "tsit5"`) always runs on a pool of lanes
    refilled as its samples finish (`lane_pool.pool_rollout`: the same rows bit for bit,
    for about the cost of the mean sample instead of the slowest).
    """
    m = len(next(iter(params.values())))
    sharding, padded = batch_sharding(size, devices)
    pad = pad_index(m, padded)
    dtype = spec.jnp_dtype
    batch = {n: np.asarray(np.asarray(v)[pad], dtype=dtype) for n, v in params.items()}
    if spec.integrator == "tsit5":  # on a pool of lanes refilled as samples finish
        cols = pool_rollout(spec, batch, lambda n: batch_sharding(n, devices))
    elif drop_failed:
        cols = segmented_rollout(spec, batch, lambda n: batch_sharding(n, devices))
    else:
        cols = jax.device_get(_kept_rollout(spec, jax.device_put(batch, sharding), sharding.mesh))
    return {k: np.asarray(v)[:m] for k, v in cols.items()}


def _kept_rollout(spec: Spec, batch: dict, mesh):
    """`batched_rollout(spec, mesh)(batch)`, its executable kept whole where the cache
    folder is on (`executables.run_kept`: a second sweep of the same shape neither traces
    nor compiles it)."""
    key, traced = program_key(spec)
    return executables.run_kept(
        "batched_rollout", key, (executables.mesh_text(mesh),), (batch, traced),
        make_jit=lambda name: batched_program(key, mesh, name),
        traced_run=lambda: batched_rollout(spec, mesh=mesh)(batch),
        devices=list(np.asarray(mesh.devices).flat),
    )  # fmt: skip
