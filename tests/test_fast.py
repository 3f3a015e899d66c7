"""Accuracy guard: the sweep's fast step (factored weights) against the plain reference.

Both integrate the same RK4 step; they differ in how the weight vectors travel through
the stages (`iblf_jax.rk4_factored`), so they agree to rounding. The batch mixes samples that stay
`ok`, that fail mid-run (`infeasible`) and that fail at t = 0, with the projection active.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import iblf_jax as ib
from iblf_jax import metrics as mt
from iblf_jax.batching import batched_rollout


def _batch(plant, dtype, n=24, seed=0):
    rng = np.random.default_rng(seed)
    values = {k: np.full(n, v) for k, v in ib.default_params(plant).items()}
    values["x1_0"] = rng.uniform(-0.75, 0.75, n)  # |x1_0| > ~0.55 fails in Case 1
    values["k1"] = rng.uniform(0.2, 2.0, n)
    values["d_amp"] = rng.uniform(-0.3, 0.3, n)
    if "c_theta1" in values:
        values["c_theta1"] = rng.uniform(0.05, 1.0, n)  # projection engages early
        values["kc1"][0] = 0.7
        values["x1_0"][0] = 0.72  # outside its constraint: fails at t = 0
    return {k: v.astype(dtype) for k, v in values.items()}


def _both(plant, dtype, t_final=3.0, projection="frozen"):
    spec = ib.Spec.from_times(plant, t_final, 1e-3, 1.0, dtype=dtype, projection=projection)
    params = _batch(plant, dtype)
    fast = jax.device_get(batched_rollout(dataclasses.replace(spec, step="factored"))(params))
    ref = jax.device_get(batched_rollout(dataclasses.replace(spec, step="reference"))(params))
    return mt.decode(fast, plant), mt.decode(ref, plant)


def _max_rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(a)
    return float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(np.abs(b[ok]), 1e-12), initial=0))


@pytest.mark.slow
@pytest.mark.parametrize("projection", ["frozen", "pointwise"])
def test_fast_equals_reference_float64(projection):
    fast, ref = _both(ib.CASE1, "float64", projection=projection)
    statuses = set(ref["status"])
    assert {"ok", "infeasible", "state_violation"} <= statuses  # the batch has failures
    np.testing.assert_array_equal(fast["status"], ref["status"])
    np.testing.assert_array_equal(fast["fail_var"], ref["fail_var"])
    np.testing.assert_array_equal(fast["t_fail"], ref["t_fail"])
    assert ref["theta1_ratio_max"][ref["status"] == "ok"].max() > 0.999  # projection active
    for name in mt.metric_names(ib.CASE1, "iblf"):
        assert _max_rel(fast[name], ref[name]) < 1e-10, name


@pytest.mark.slow
def test_fast_equals_reference_manipulator():
    fast, ref = _both(ib.MANIPULATOR, "float64")
    np.testing.assert_array_equal(fast["status"], ref["status"])
    for name in mt.metric_names(ib.MANIPULATOR, "iblf"):
        assert _max_rel(fast[name], ref[name]) < 1e-10, name


@pytest.mark.slow
def test_fast_equals_reference_float32():
    """float32: the two paths round differently (eps 1.2e-7) and the loop amplifies it.

    Over 3 s the z_1 error of a float32 run against float64 is ~1e-6 absolute
    (tests/test_rollout.py), and metrics are maxima and minima of such signals, so a
    relative 1e-3 on metrics of order 1e-2..1e1 is a few hundred float32 ulp: loose
    enough for rounding, far tighter than any modelling error would be.
    """
    fast, ref = _both(ib.CASE1, "float32")
    same = fast["status"] == ref["status"]
    assert same.mean() >= 0.9  # a sample right at a barrier may fall either way
    for name in mt.metric_names(ib.CASE1, "iblf"):
        a, b = fast[name][same], ref[name][same]
        assert _max_rel(a, b) < 1e-3, name
