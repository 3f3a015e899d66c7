"""Raised-cosine RBF features (eqs. 5-6) against a direct per-neuron loop in numpy.

The reference builds each neuron from the centre lists of docs/design.md §2, written out here (not
read from the package), in its order (first input slowest), and evaluates
`phi_s(x) = prod_j xi(x_j; c_sj, sigma_j)`, `xi = 0.5 (1 + cos(pi (x_j - c_sj) / sigma_j))`
inside `|x_j - c_sj| <= sigma_j`, else 0, one neuron and one input at a time.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import iblf_jax as ib
from iblf_jax.rbf import RBFNetwork, features

# docs/design.md §2.1, Case 1. NN1: 9 centres -0.8 + 0.2 (s - 1), radius 0.4.
NN1_CENTRES = [[-0.8 + 0.2 * (s - 1) for s in range(1, 10)]]
NN1_RADII = [0.4]
# NN2: x1 in {-0.8, -0.4, 0, 0.4, 0.8} (radius 0.6) times x2 in {-2.5, ..., 2.5} (0.7).
NN2_CENTRES = [[-0.8, -0.4, 0.0, 0.4, 0.8], [-2.5 + 0.5 * j for j in range(11)]]
NN2_RADII = [0.6, 0.7]
# docs/design.md §2.2, Case 2: NN2 5 x 5 over the box, radius 1.0 in each input.
MAN_CENTRES = [[-1.0, -0.5, 0.0, 0.5, 1.0]] * 2
MAN_RADII = [1.0, 1.0]

NETWORKS = {
    "case1_nn1": (ib.CASE1.networks[0], NN1_CENTRES, NN1_RADII),
    "case1_nn2": (ib.CASE1.networks[1], NN2_CENTRES, NN2_RADII),
    "manipulator_nn2": (ib.MANIPULATOR.networks[1], MAN_CENTRES, MAN_RADII),
}


def _neurons(centres):
    """Centre tuples of every neuron, first input slowest (nested loops, outer = x1)."""
    if len(centres) == 1:
        return [(c,) for c in centres[0]]
    out = []
    for c1 in centres[0]:
        for c2 in centres[1]:
            out.append((c1, c2))
    return out


def reference_features(centres, radii, x):
    """Eqs. (5)-(6), one neuron and one factor at a time, in Python floats."""
    values = []
    for centre in _neurons(centres):
        phi = 1.0
        for xj, cj, sj in zip(x, centre, radii, strict=True):
            d = abs(xj - cj)
            phi *= 0.5 * (1.0 + math.cos(math.pi * (xj - cj) / sj)) if d <= sj else 0.0
        values.append(phi)
    return np.array(values)


def _eval(net, x, dtype="float64"):
    out = features(net, jnp.asarray(x, dtype))
    assert out.dtype == jnp.dtype(dtype)
    return np.asarray(out, dtype=np.float64)


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_network_matches_spec(name):
    """The grids are those of docs/design.md §2 (NN1's `0.2 (s-1)`, not the paper's `2 (s-1)`)."""
    net, centres, radii = NETWORKS[name]
    assert net.n_inputs == len(centres)
    assert net.size == math.prod(len(c) for c in centres)
    for got, want in zip(net.centres, centres, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(net.radii, radii, rtol=0, atol=0)


def _points(centres, radii):
    """Grid points, midpoints, points inside/outside the radii and beyond the grid."""
    per_dim = []
    for cs, r in zip(centres, radii, strict=True):
        cs = np.asarray(cs)
        mids = 0.5 * (cs[1:] + cs[:-1])
        edge = [cs[0] - r, cs[-1] + r, cs[0] - 1.5 * r, cs[-1] + 1.5 * r]  # on and past support
        near = [cs[2] + r * (1 - 1e-9), cs[2] + r * (1 + 1e-9), cs[1] - 0.37 * r]
        per_dim.append(np.concatenate([cs, mids, edge, near, [0.0123, -0.777]]))
    if len(per_dim) == 1:
        return [(v,) for v in per_dim[0]]
    return [(a, b) for a in per_dim[0] for b in per_dim[1]]


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_features_against_per_neuron_loop(name):
    net, centres, radii = NETWORKS[name]
    pts = _points(centres, radii)
    got = np.asarray(jax.jit(jax.vmap(lambda x: features(net, x)))(jnp.asarray(pts)))  # batched
    assert got.shape == (len(pts), net.size)
    assert np.all(got >= 0.0) and np.all(got <= 1.0)
    for x, g in zip(pts, got, strict=True):
        want = reference_features(centres, radii, x)
        np.testing.assert_allclose(g, want, rtol=1e-14, atol=1e-15, err_msg=str(x))
    np.testing.assert_array_equal(_eval(net, pts[5]), got[5])  # unbatched call agrees


@pytest.mark.parametrize("name", sorted(NETWORKS))
def test_features_float32(name):
    net, centres, radii = NETWORKS[name]
    pts = np.asarray(_points(centres, radii), np.float32)
    got = jax.jit(jax.vmap(lambda x: features(net, x)))(jnp.asarray(pts))
    assert got.dtype == jnp.float32
    for x, g in zip(pts, np.asarray(got, np.float64), strict=True):
        want = reference_features(centres, radii, x.astype(np.float64))
        # The cosine's argument reaches |pi x / sigma| ~ 11 (NN2, x2 = 2.5): its float32
        # rounding, ~6e-8 * 11, bounds the error of a factor; 2e-6 leaves a margin of 3
        # over two factors (max 1.9e-7 observed; float64 agrees to 6e-16).
        np.testing.assert_allclose(g, want, rtol=0, atol=2e-6, err_msg=str(x))


def test_grid_point_values():
    """At a centre of NN1 its neuron is 1, the neighbours at 0.2 = sigma/2 are 1/2, the
    next ones at 0.4 = sigma are 0 (on the edge), the rest 0."""
    net = ib.CASE1.networks[0]
    got = _eval(net, [0.0])  # centre index 4
    want = np.zeros(9)
    want[4], want[3], want[5] = 1.0, 0.5, 0.5
    np.testing.assert_allclose(got, want, atol=1e-15)


def test_ordering_first_input_slowest():
    """Neuron `i1 * 11 + i2` of NN2 peaks at `(c1[i1], c2[i2])`."""
    net = ib.CASE1.networks[1]
    for i1, c1 in enumerate(NN2_CENTRES[0]):
        for i2, c2 in enumerate(NN2_CENTRES[1]):
            phi = _eval(net, [c1, c2])
            assert phi[i1 * 11 + i2] == pytest.approx(1.0, abs=1e-15)
            assert int(np.argmax(phi)) == i1 * 11 + i2
    # An asymmetric point tells the two orders apart: x1 on centre 1, x2 on centre 7.
    phi = _eval(net, [NN2_CENTRES[0][1], NN2_CENTRES[1][7]]).reshape(5, 11)
    assert phi[1, 7] == pytest.approx(1.0)
    assert phi.reshape(-1)[7 * 5 + 1] < 0.5  # what an x2-major order would put there


def test_partition_of_unity_nn1():
    """Raised cosines spaced sigma/2 sum to 2 wherever every overlapping neuron exists."""
    net = ib.CASE1.networks[0]
    for x in np.linspace(-0.4, 0.4, 37):
        assert _eval(net, [x]).sum() == pytest.approx(2.0, rel=1e-14)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-1.6, 1.6, allow_subnormal=False),
    st.floats(-3.6, 3.6, allow_subnormal=False),
)
def test_features_hypothesis(x1, x2):
    """Random points: values against the loop; support exactly where every factor is."""
    for net, centres, radii in NETWORKS.values():
        x = (x1, x2)[: net.n_inputs]
        got = _eval(net, x)
        np.testing.assert_allclose(got, reference_features(centres, radii, x), atol=1e-15)
        for s, centre in enumerate(_neurons(centres)):
            u = [abs(xj - cj) / sj for xj, cj, sj in zip(x, centre, radii, strict=True)]
            if max(u) > 1.0:
                assert got[s] == 0.0
            elif max(u) < 1 - 1e-6:
                assert got[s] > 0.0
        assert np.all(got >= 0.0) and np.all(got <= 1.0)


def test_custom_network_shape_and_order():
    """A 2 x 3 grid with distinct radii: shape (6,) and the outer product of the factors."""
    net = RBFNetwork.grid([[0.0, 1.0], [-1.0, 0.0, 2.0]], [1.5, 2.5])
    x = (0.3, 0.4)
    want = reference_features([[0.0, 1.0], [-1.0, 0.0, 2.0]], [1.5, 2.5], x)
    got = _eval(net, x)
    assert got.shape == (6,)
    np.testing.assert_allclose(got, want, rtol=1e-14)
