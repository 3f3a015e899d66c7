"""Error-controlled rollouts on a pool of lanes, refilled as samples finish.

Under `vmap`, the while loop of `adaptive.run_loop` runs until the slowest lane of the
batch is done: with the main job's design a batch of tsit5 runs cost about 4 times its
median lane (docs/studies/step-size.md). Here a batch of `n` samples runs instead on a
pool of fewer lanes, in segments of `ATTEMPTS` attempted steps per lane
(`run_loop(until=...)`). Between segments the host takes out the lanes whose samples
are done (they reached `t_final`, failed, or used up `max_steps`), keeps their carries,
and starts the next waiting samples in those lanes; once no sample waits, the pool
shrinks by halves to the running ones. A batch then costs about its mean lane.

The rows are the one loop's bit for bit: a lane's loop reads only its own carry and
parameters, a segment continues it with the same arithmetic attempt by attempt, and with
whole `LANES` blocks per device a sample's result does not depend on its slot or the
batch's size (`batching`; `tests/test_tsit5.py` holds the pool to the one loop).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

from iblf_jax import adaptive
from iblf_jax.params import Spec, program_key, with_traced

ATTEMPTS = 32  # attempted steps per lane between two refills of the pool
POOL_SHARE = 4  # the pool holds a quarter of the batch (whole lane blocks)


def pool_size(n: int, block: int) -> int:
    """The lanes of the pool for a batch of `n`: `n / POOL_SHARE` rounded up to whole
    `block`s, at most `n`."""
    return min(n, max(block, -(-n // (POOL_SHARE * block)) * block))


def shrunk(size: int, running: int, block: int) -> int:
    """The pool once no sample waits: halved (rounded up to whole `block`s) while the
    half still holds the `running` lanes; the sizes a pool can take are fixed by its
    first, so a sweep compiles a segment for a few sizes only."""
    while (half := max(block, -(-size // (2 * block)) * block)) < size and half >= running:
        size = half
    return size


@functools.lru_cache(maxsize=16)
def _initial_program(key: Spec):
    return jax.jit(jax.vmap(lambda p, traced: adaptive.initial_loop(p, with_traced(key, traced)),
                            in_axes=(0, None)))  # fmt: skip


@functools.lru_cache(maxsize=16)
def _segment_program(key: Spec):
    """`ATTEMPTS` more attempts of every lane (up to its `until`), and which lanes go on:
    the jitted `vmap` that `batching.batched_rollout` runs, on the batch's sharding."""

    def run(lp, ps, until, traced):
        spec = with_traced(key, traced)
        one = lambda c, p, u: adaptive.run_loop(c, p, spec, until=u)  # noqa: E731
        lp = jax.vmap(one)(lp, ps, until)
        return lp, jax.vmap(lambda c: adaptive.in_progress(c, spec))(lp)

    return jax.jit(run)


@functools.lru_cache(maxsize=16)
def _finish_program(key: Spec):
    def run(lp, ps, traced):
        spec = with_traced(key, traced)
        return jax.vmap(lambda c, p: adaptive.finish(c, p, spec))(lp, ps)

    return jax.jit(run)


def _take(tree, idx: np.ndarray):
    return jax.tree.map(lambda a: np.asarray(a)[idx], tree)


def pool_rollout(
    spec: Spec,
    params: dict[str, np.ndarray],
    shard: Callable[[int], tuple[object, int]],
    pool: int | None = None,
) -> dict[str, np.ndarray]:
    """The metric columns of `integrate.simulate_batch` for an error-controlled `spec`
    over `params` (host arrays, one row per sample, whole lane blocks), run on a pool of
    `pool` lanes (default `pool_size`) refilled between segments.

    `shard(size)` returns `(sharding, padded size)` for a batch
    (`batching.batch_sharding`); `padded size - size` is the block granularity.
    """
    n = len(next(iter(params.values())))
    if shard(n)[1] != n:
        raise ValueError(f"pool_rollout: a batch of {n} is not whole lane blocks")
    block = shard(1)[1]
    size = pool or pool_size(n, block)
    if size % block or not 0 < size <= n:
        raise ValueError(
            f"pool_rollout: a pool of {size} lanes for {n} samples in blocks of {block}"
        )
    key, traced = program_key(spec)

    def put(tree, m):
        return jax.device_put(tree, shard(m)[0])

    final = jax.device_get(_initial_program(key)(put(params, n), traced))  # every start
    state = Pool(lanes=np.arange(size), carry=_take(final, np.arange(size)),
                live=np.ones(size, bool), waiting=size)  # fmt: skip
    run = _segment_program(key)
    while state.live.any():
        attempts = np.asarray(state.carry.attempts)
        until = attempts + np.asarray(ATTEMPTS, attempts.dtype)
        args = (state.carry, _take(params, state.lanes), until)
        carry, going = jax.device_get(run(*(put(a, len(state.lanes)) for a in args), traced))
        done = state.live & ~going
        if np.any(state.live & going & (np.asarray(carry.attempts) < until)):
            raise RuntimeError("pool_rollout: a running lane took no step")  # a runaway guard
        final = _store(final, state.lanes[done], _take(carry, done))
        state = _refill(state._replace(carry=carry, live=state.live & ~done), final, n)
        if state.waiting == n and state.live.any():
            state = _shrink(state, block)
    return jax.device_get(_finish_program(key)(put(final, n), put(params, n), traced))


class Pool(NamedTuple):
    """The lanes between two segments (host arrays)."""

    lanes: np.ndarray  # the sample in each lane
    carry: object  # each lane's `adaptive.Loop`
    live: np.ndarray  # the lane's sample is not done
    waiting: int  # the next sample to start


def _refill(pool: Pool, final, n: int) -> Pool:
    """The next waiting samples (their starts in `final`) put in the lanes that are free."""
    free = np.flatnonzero(~pool.live)[: n - pool.waiting]
    if not len(free):
        return pool
    lanes, live = pool.lanes.copy(), pool.live.copy()
    lanes[free] = np.arange(pool.waiting, pool.waiting + len(free))
    live[free] = True
    carry = _store(pool.carry, free, _take(final, lanes[free]))
    return Pool(lanes, carry, live, pool.waiting + len(free))


def _shrink(pool: Pool, block: int) -> Pool:
    """The running lanes first in a smaller pool (`shrunk`), padded with copies of the
    first (not live: their rows are never kept)."""
    size = len(pool.lanes)
    smaller = shrunk(size, int(pool.live.sum()), block)
    if smaller == size:
        return pool
    keep = np.flatnonzero(pool.live)
    slots = np.concatenate([keep, np.full(smaller - len(keep), keep[0])])
    live = np.arange(smaller) < len(keep)
    return Pool(pool.lanes[slots], _take(pool.carry, slots), live, pool.waiting)


def _store(final, samples: np.ndarray, carries):
    """`final` with the carries of `samples` written in."""

    def write(target, values):
        out = np.array(target, copy=True)
        out[samples] = values
        return out

    return jax.tree.map(write, final, carries)
