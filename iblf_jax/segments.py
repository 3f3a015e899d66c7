"""A batch's horizon in segments, with the lanes that have failed dropped in between.

A sample that fails is frozen from its failing step on (`integrate.advance` keeps its
state, status and running metrics), so its carry at the end of the segment in which it
failed is its carry at `t_final`. Between segments the host keeps those carries and
compacts the surviving lanes into a smaller batch: a batch that mostly failed early
costs what its survivors cost. Each segment runs the same steps with the same arithmetic
as the one scan of `integrate.simulate_batch` (`integrate.batch_steps`: for the located
projection the scan over the batch, per device under `jax.shard_map` as
`batching.batched_rollout` runs it; not a graded step), and the
compacted sizes stay multiples of `LANES` per device. Uncompacted, every row is the one
scan's bit for bit; compacted, a sample sits in another slot of a smaller batch, where
XLA:CPU may round it differently in the last bits, as the one scan itself may across
batch sizes (docs/design.md §3.8; `tests/test_segments.py` and `tests/test_located.py`
hold them together).

Sizes are bucketed (the full batch, then 7/8, 3/4, ... of it, rounded up to whole lane
blocks), so a sweep compiles a segment for a few sizes only; the segments of a horizon
have one length where a divisor of its step count allows it (a scan of another length
is another compile).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import numpy as np

from iblf_jax import integrate
from iblf_jax import metrics as mt
from iblf_jax.errors import IblfError
from iblf_jax.params import Spec, program_key, with_traced

SEGMENTS = 16  # segments per horizon: a failed lane costs at most 1/16 of it after failing
# Batch sizes, fractions of the full one: eighths (the main job's chunks lose 15-25 % of
# their lanes early, so 7/8 is the first size that pays), then sixteenths.
BUCKETS = (1.0, 0.875, 0.75, 0.625, 0.5, 0.375, 0.25, 0.125, 0.0625)


def segment_plan(n_steps: int, segments: int = SEGMENTS) -> list[tuple[int, int]]:
    """`(start, length)` of each segment: equal lengths (a divisor of `n_steps` between
    `segments` and twice as many segments, where there is one), the remainder last."""
    count = next((k for k in range(segments, 2 * segments + 1) if n_steps % k == 0), segments)
    length = math.ceil(n_steps / min(count, n_steps))
    return [(s, min(length, n_steps - s)) for s in range(0, n_steps, length)]


def bucket(alive: int, full: int, block: int) -> int:
    """The smallest bucketed size (whole `block`s) that holds `alive` lanes."""
    sizes = sorted({max(block, -(-round(f * full) // block) * block) for f in BUCKETS})
    return next(s for s in sizes if s >= alive) if alive <= full else full


def _initial(spec: Spec):
    return _initial_program(program_key(spec)[0])


@functools.lru_cache(maxsize=16)
def _initial_program(key: Spec):
    return jax.jit(lambda ps: integrate.batch_initial(ps, key))  # no settle step in it


def _segment(spec: Spec, length: int, mesh=None):
    """`integrate.batch_steps` of `length` steps from a traced `start`, jitted; for the
    located projection per device (its split passes decided per device's share). Built
    once per `params.program_key(spec)`: the settle step and the horizon are arguments."""
    key, traced = program_key(spec)
    run = _segment_program(key, length, mesh)
    return lambda carry, ps, start: run(carry, ps, start, traced)


@functools.lru_cache(maxsize=64)
def _segment_program(key: Spec, length: int, mesh=None):
    def run(carry, ps, start, traced):
        return integrate.batch_steps(carry, ps, with_traced(key, traced), start, length)

    if key.projection == "located" and mesh is not None:
        axis, whole = jax.sharding.PartitionSpec("batch"), jax.sharding.PartitionSpec()
        run = jax.shard_map(run, mesh=mesh, in_specs=(axis, axis, whole, whole),
                            out_specs=axis, check_vma=False)  # fmt: skip
    return jax.jit(run)


def _finish(spec: Spec):
    key, traced = program_key(spec)
    run = _finish_program(key)
    return lambda carry, ps: run(carry, ps, traced)


@functools.lru_cache(maxsize=16)
def _finish_program(key: Spec):
    return jax.jit(
        lambda carry, ps, traced: integrate.batch_finish(carry, ps, with_traced(key, traced))
    )


def _take(tree, idx: np.ndarray):
    return jax.tree.map(lambda a: a[idx], tree)


def segmented_rollout(
    spec: Spec,
    params: dict[str, np.ndarray],
    shard: Callable[[int], tuple[object, int]],
    segments: int = SEGMENTS,
) -> dict[str, np.ndarray]:
    """The metric columns of `integrate.simulate_batch` over `params` (host arrays, one
    row per lane, a whole number of lane blocks), with failed lanes dropped between
    segments.

    `shard(size)` returns `(sharding, padded size)` for a batch (`batching.batch_sharding`);
    `padded size - size` is the block granularity it rounds to.
    """
    if spec.coarse_dt is not None:
        raise IblfError("segmented_rollout: a graded step (simulation.coarse_dt) is not "
                        "supported; run the one scan of integrate.simulate_batch")  # fmt: skip
    if spec.integrator == "tsit5":
        raise IblfError("segmented_rollout: integrator = 'tsit5' (sweep.drop_failed) is not "
                        "supported yet; run the one loop of integrate.simulate_batch")  # fmt: skip
    full = len(next(iter(params.values())))
    if shard(full)[1] != full:
        raise ValueError(f"segmented_rollout: a batch of {full} is not whole lane blocks")
    block = shard(1)[1]

    def put(tree, size):
        return jax.device_put(tree, shard(size)[0])

    mesh = shard(full)[0].mesh
    carry = jax.device_get(_initial(spec)(put(params, full)))  # host copies from here on
    final = carry  # every lane's last carry; a lane's entry is final once it has failed
    lanes = np.arange(full)  # the original lane of each slot of the running batch
    for start, length in segment_plan(spec.n_steps, segments):
        alive = np.flatnonzero(np.asarray(carry.status.code) == mt.OK)
        if not len(alive):
            break
        size = bucket(len(alive), full, block)
        if size < len(lanes):  # compact: survivors first, padded with the first survivor
            slots = np.concatenate([alive, np.full(size - len(alive), alive[0])])
            lanes, carry = lanes[slots], _take(carry, slots)
        run = _segment(spec, length, mesh)
        carry = jax.device_get(run(put(carry, size), put(_take(params, lanes), size),
                                   np.int64(start)))  # fmt: skip
        final = _store(final, lanes, carry)
    return jax.device_get(_finish(spec)(put(final, full), put(params, full)))


def _store(final, lanes: np.ndarray, carry):
    """`final` with each running lane's carry written back to its original lane (the
    padding repeats a lane: its first slot is the one kept)."""
    _, first = np.unique(lanes, return_index=True)

    def write(target, values):
        out = np.array(target, copy=True)
        out[lanes[first]] = values[first]
        return out

    return jax.tree.map(write, final, carry)
