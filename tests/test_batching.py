"""One way to batch a rollout (`iblf_jax.batching`): a point's numbers do not depend on
its slot, on how many points share its batch, or on which command ran it.

Ground truth: the sweep's own chunk (`sweep.chunks.run_chunk`) on the same parameters,
and the same point run alone; equality is bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from iblf_jax import batching
from iblf_jax.config import parse_config
from iblf_jax.search import objective as ob
from iblf_jax.search.box import Box
from iblf_jax.search.rollout import Evaluator
from iblf_jax.sweep.chunks import run_chunk, sample_table

RAW = {
    "name": "batching_test",
    "plant": "case1",
    "simulation": {"t_final": 2.0, "dt": 1e-3, "settle_time": 1.0, "dtype": "float32",
                   "audit": 0},
    "sweep": {"samples": 7, "method": "random", "seed": 5, "vary": {
        "a1": {"low": 0.5, "high": 0.7}, "d_amp": {"low": 0.0, "high": 0.4},
        "x1_0": {"low": -0.4, "high": 0.4}, "x2_0": {"low": -0.5, "high": 0.5}}},
}  # fmt: skip


@pytest.mark.slow
def test_a_search_point_is_the_sweep_row_alone_or_in_any_slot():
    cfg = parse_config(RAW)
    spec = cfg.spec()
    rows = sample_table(cfg)
    box = Box.from_vary(cfg.sweep.vary)
    unit = box.to_unit(rows[list(box.names)].to_numpy())
    ev = Evaluator(spec, dict(cfg.params), box, ob.Objective("robustness"), batch=16,
                   names=cfg.param_names)  # fmt: skip
    together, cols = ev.values(unit)
    swept = run_chunk(spec, rows, 16)
    np.testing.assert_array_equal(cols["margin_rel_min"], swept["margin_rel_min"].to_numpy())
    np.testing.assert_array_equal(cols["z1_tail_max"], swept["z1_tail_max"].to_numpy())
    for i in range(len(unit)):
        alone, _ = ev.values(unit[i : i + 1])
        assert alone[0] == together[i], i  # the batch-of-one re-run of a search's worst case
    order = np.random.default_rng(0).permutation(len(unit))
    shuffled, _ = ev.values(np.concatenate([unit[order], unit[:3]]))
    np.testing.assert_array_equal(shuffled[: len(unit)], together[order])


@pytest.mark.parametrize("m,size", [(0, 4), (5, 4)])
def test_a_batch_that_does_not_fit_is_refused(m, size):
    with pytest.raises(ValueError, match="do not fit"):
        batching.pad_index(m, size)


def test_every_device_gets_whole_simd_blocks():
    import jax

    devices = jax.local_devices()
    for size in (1, 15, 16, 17, 100):
        _, padded = batching.batch_sharding(size)
        assert padded >= size and padded % (len(devices) * batching.LANES) == 0
        assert padded - size < len(devices) * batching.LANES
