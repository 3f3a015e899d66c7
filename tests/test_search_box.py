"""The search box maps the unit cube onto `[low, high]` exactly at its faces.

A search differentiates through `Box.to_values` and steps its unit coordinates to the
faces of the cube (and, by a rounding, past them): the values it simulates must never
leave `[low, high]`, compared exactly. The ranges are picked where plain arithmetic
rounds outside: `exp(log(0.01) + 1.0 * (log(0.3) - log(0.01))) = 0.30000000000000004`
and `exp(log(0.01)) = 0.010000000000000004` for a log range, `-0.6 + 1.0 * (0.2 - -0.6)
= 0.20000000000000007` for a linear one.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iblf_jax.designs.vary import parse_vary
from iblf_jax.search.box import Box

VARY = {"tau1": {"low": 0.01, "high": 0.3, "scale": "log"}, "x1_0": {"low": -0.6, "high": 0.2}}


def test_the_ranges_round_outside_without_care():
    lo, hi = math.log(0.01), math.log(0.3)
    assert math.exp(lo + 1.0 * (hi - lo)) > 0.3 and math.exp(lo) != 0.01
    assert -0.6 + 1.0 * (0.2 - -0.6) > 0.2


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_box_values_never_leave_the_range(xp):
    box = Box.from_vary(parse_vary(VARY, VARY))
    low, high = np.array(box.low), np.array(box.high)
    eps = np.finfo(float).eps
    unit = np.concatenate([
        [[0.0, 0.0], [1.0, 1.0], [0.0, 1.0], [1.0, 0.0]],  # the faces
        [[-eps, 1.0 + eps], [1.0 + 4 * eps, -1e-3], [1.5, -0.5]],  # rounded past them
        np.random.default_rng(0).random((200, 2)),
    ])  # fmt: skip
    got = np.asarray(box.to_values(xp.asarray(unit), xp))
    assert np.all((got >= low) & (got <= high)), got[(got < low) | (got > high)]
    # the high faces and the linear low face are the ends themselves
    top = unit >= 1.0
    assert np.array_equal(got[top], np.broadcast_to(high, got.shape)[top])
    assert np.array_equal(got[unit[:, 1] <= 0.0, 1], np.full((unit[:, 1] <= 0.0).sum(), -0.6))
    # in between, the mapping is linear in log space for the log range
    inner = unit[7:]
    np.testing.assert_allclose(got[7:, 0], np.exp(np.log(0.01) + inner[:, 0] * np.log(30.0)),
                               rtol=1e-13)  # fmt: skip
    np.testing.assert_allclose(got[7:, 1], -0.6 + 0.8 * inner[:, 1], rtol=1e-13, atol=1e-15)
    back = np.asarray(box.to_unit(xp.asarray(got[7:]), xp))
    np.testing.assert_allclose(back, inner, atol=1e-12)


def test_the_low_face_of_a_log_range_is_low_exactly():
    """exp(log(0.01)) = 0.010000000000000004: the faces are set exactly, not computed."""
    box = Box.from_vary(parse_vary(VARY, VARY))
    assert box.to_values(np.array([0.0, 0.5]))[0] == 0.01
    assert box.to_values(np.array([-0.5, 0.5]))[0] == 0.01


def test_box_faces_stay_inside_under_jit():
    box = Box.from_vary(parse_vary(VARY, VARY))
    f = jax.jit(lambda u: box.to_values(u, jnp))
    got = np.asarray(f(jnp.asarray([[1.0, 1.0], [0.0, 0.0], [1.0 + 1e-15, -1e-15]])))
    assert np.array_equal(got[[0, 2]], np.array([[0.3, 0.2], [0.3, -0.6]]))
    assert got[1, 1] == -0.6 and got[1, 0] == 0.01


def test_a_list_of_values_in_the_box_is_refused_when_the_config_loads():
    # The search box needs ranges: refused by parse_config, before `iblf search` writes anything;
    # the same config without [search] (a sweep over the list) loads.
    from iblf_jax.config import parse_config
    from iblf_jax.errors import IblfError

    vary = {"k1": {"values": [1.0, 2.0]}}
    raw = {"name": "x", "plant": "case1", "sweep": {"samples": 4, "vary": vary}, "search": {}}
    with pytest.raises(IblfError, match=r"sweep\.vary\.k1 = \{ values = \[1\.0, 2\.0\] \}"):
        parse_config(raw)
    parse_config({k: v for k, v in raw.items() if k != "search"})
