"""`rho` (eqs. 13, 24) against Gauss-Legendre quadrature of its integral definition,
and the barrier gain against its closed form.

Ground truth: `rho(z, a; k) = int_0^1 k^2 / (k^2 - (s z + a)^2) ds`, evaluated in float64
numpy by composite Gauss-Legendre quadrature on panels graded geometrically towards both
ends of [0, 1] (where the integrand's poles approach when `|a|` or `|a + z|` nears `k`),
with the integrand in partial fractions whose denominators are formed without
cancellation (`math.fsum` gives the gaps `k - |a + z|` exactly rounded). It is accurate
to a few ulp everywhere in the domain, including 1e-12 of `k` from its edge.

Error bounds: the tested closed form is backward stable, so its relative error is about
`u * cond` with `u` the unit roundoff and `cond` the relative condition number of rho,
which is O(1) in the bulk and near `z = 0` and grows like `k / gap` at the domain edge
(`gap = k - |a + z|` or `k - |a|`: rho has a log singularity there). The bound used is
`rel_err <= C u (1 + k / gap)`, with C = 64 in float64 (1.4e-14 in the bulk, the order of
the 1e-12 asked for) and C = 64 in float32 (about 4e-6 in the bulk, under 1e-5: a few
roundings in `s`, `r`, `atanh` and the divisions, each amplified by an O(1) condition
number). The observed errors are well inside these.
"""

from __future__ import annotations

import decimal
import functools
import itertools
import math
from decimal import Decimal

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from iblf_jax.barrier import barrier_gain, rho

_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(24)
U64 = np.finfo(np.float64).eps / 2
U32 = float(np.finfo(np.float32).eps) / 2


def _panels(levels: int = 60, q: float = 0.5):
    """Panel ends `(left, 1 - left, right, 1 - right)` on [0, 1], graded to both ends.

    Breakpoints `q^j / 2` and `1 - q^j / 2`; the distance to the nearer end is carried
    exactly so that nodes next to an end keep their full relative accuracy.
    """
    small = [0.5 * q**j for j in range(levels)]  # 0.5, 0.25, ... (exact powers of 2)
    # Points as (s, 1 - s): left-graded ones have s exact, right-graded 1 - s exact.
    pts = [(0.0, 1.0)] + [(s, 1.0 - s) for s in reversed(small[1:])]
    pts += [(0.5, 0.5)] + [(1.0 - s, s) for s in small[1:]] + [(1.0, 0.0)]
    return [(a, ca, b, cb) for (a, ca), (b, cb) in itertools.pairwise(pts)]


_PANELS = _panels()


def _nodes():
    """All quadrature nodes `s`, `1 - s` (both accurate) and weights on [0, 1]."""
    s, cs, w = [], [], []
    for a, ca, b, cb in _PANELS:
        if b <= 0.5:  # left half: s = a + half (1 + x), small and exact near 0
            half = 0.5 * (b - a)
            s.append(a + half * (1.0 + _NODES))
            cs.append(1.0 - s[-1])
        else:  # right half: 1 - s = cb + half (1 - x), small and exact near 1
            half = 0.5 * (ca - cb)
            cs.append(cb + half * (1.0 - _NODES))
            s.append(1.0 - cs[-1])
        w.append(half * _WEIGHTS)
    return np.concatenate(s), np.concatenate(cs), np.concatenate(w)


_S, _CS, _W = _nodes()


def rho_quadrature(z: float, a: float, k: float) -> float:
    """`int_0^1 k^2 / (k^2 - (s z + a)^2) ds` in float64, for float inputs taken exactly.

    `k^2 / (k^2 - w^2) = (k / 2) (1 / (k - w) + 1 / (k + w))` with `w = s z + a`; each
    denominator is a sum of two non-negative terms (no cancellation):
    `k - w = (k - a - z) + (1 - s) z` if `z >= 0`, else `(k - a) + s |z|`, and
    `k + w = (k + a + z) + (1 - s) |z|` if `z < 0`, else `(k + a) + s z`.
    """
    z, a, k = float(z), float(a), float(k)
    assert abs(a) < k and abs(a + z) < k
    if z >= 0:
        minus = math.fsum([k, -a, -z]) + _CS * z
        plus = math.fsum([k, a]) + _S * z
    else:
        minus = math.fsum([k, -a]) + _S * (-z)
        plus = math.fsum([k, a, z]) + _CS * (-z)
    integrand = 0.5 * k * (1.0 / minus + 1.0 / plus)
    return float(np.sum(_W * integrand))


def _gap(z: float, a: float, k: float) -> float:
    """Distance of the integrand's poles from [0, 1] in units of k: `min(k - |a|, k - |a+z|)`."""
    return min(math.fsum([k, -abs(a)]), math.fsum([k, -abs(a + z)]))


def _one_minus_abs_r(z: float, a: float, k: float) -> float:
    """`1 - |r|` of the closed form, without cancellation (`r = z k / s`).

    `1 - r = (k - a - z)(k + a) / s` and `1 + r = (k + a + z)(k - a) / s`.
    """
    s = k * k - a * (a + z)
    if z >= 0:
        return math.fsum([k, -a, -z]) * math.fsum([k, a]) / s
    return math.fsum([k, a, z]) * math.fsum([k, -a]) / s


def _rho_np(z, a, k, dtype):
    """`rho` evaluated by the package at the given dtype, returned as a float64 array."""
    out = rho(jnp.asarray(z, dtype), jnp.asarray(a, dtype), jnp.asarray(k, dtype))
    assert out.dtype == jnp.dtype(dtype)
    return np.asarray(out, dtype=np.float64)


def _rounded(z, a, k, dtype):
    return tuple(float(np.asarray(v, dtype)) for v in (z, a, k))


def _rel_err(z, a, k, dtype):
    exact = rho_quadrature(z, a, k)
    return abs(float(_rho_np(z, a, k, dtype)) - exact) / exact


def _check(z, a, k, dtype, c=64.0):
    """`rho` at dtype against quadrature at the same (rounded) inputs; returns rel. err.

    Bound `c u (1 + k / gap + 1 / (1 - |r|))`: the problem's own conditioning, plus the
    amplification of the rounding of `r` by `atanh` that the `atanh(r) / r` closed form adds (the
    two are of the same size except when `|a|` and `|a + z|` approach `k` on opposite
    sides; see `test_rho_opposite_edges`).
    """
    z, a, k = _rounded(z, a, k, dtype)
    if not (abs(a) < k and abs(a + z) < k):  # rounding to float32 left the domain
        return 0.0
    u = U64 if dtype == "float64" else U32
    rel = _rel_err(z, a, k, dtype)
    bound = c * u * (1.0 + k / _gap(z, a, k) + 1.0 / _one_minus_abs_r(z, a, k))
    assert rel <= bound, (z, a, k, dtype, rel, bound)
    return rel


# ---------------------------------------------------------------------------------------
# The reference itself.


def _rho_decimal(z: float, a: float, k: float, digits: int = 60) -> float:
    """`(k / z)(atanh((a + z)/k) - atanh(a/k))` in 60-digit decimal arithmetic at the
    exact float inputs: the cancellation that rules it out in floating point is harmless
    with 60 digits."""
    with decimal.localcontext() as ctx:
        ctx.prec = digits
        zd, ad, kd = Decimal(z), Decimal(a), Decimal(k)

        def atanh(x):
            return ((1 + x) / (1 - x)).ln() / 2

        return float((kd / zd) * (atanh((ad + zd) / kd) - atanh(ad / kd)))


@pytest.mark.parametrize(
    ("z", "a", "k"),
    [
        (0.3, 0.1, 0.8),
        (-1.2, 0.5, 2.5),
        (1e-9, -0.7, 0.8),
        (4.0, 1.0, 10.0),
        (0.8 * (1 - 1e-12), 0.0, 0.8),  # a + z 1e-12 of k from the edge
        (-1.999998, 0.999999, 1.0),  # |a|, |a + z| both 1e-6 from it, opposite sides
        (-2 * (1 - 1e-9), 1 - 1e-9, 1.0),
        (0.99 * (1 - 1e-3) - 0.99, 0.99, 1.0),  # |a| near k, z < 0 small
    ],
)
def test_quadrature_reference_against_decimal(z, a, k):
    """The graded quadrature against the antiderivative in 60-digit arithmetic."""
    assert rho_quadrature(z, a, k) == pytest.approx(_rho_decimal(z, a, k), rel=4 * U64)


@pytest.mark.parametrize(("a", "k"), [(0.0, 1.0), (0.7, 0.8), (-2.4, 2.5)])
def test_quadrature_reference_at_zero(a, k):
    assert rho_quadrature(0.0, a, k) == pytest.approx(k * k / (k * k - a * a), rel=4 * U64)


# ---------------------------------------------------------------------------------------
# rho at z = 0, near it, around the series threshold, in the bulk, near the edge.

BOUNDS_AND_A = [(0.8, 0.0), (0.8, 0.5), (0.8, -0.79), (2.5, 1.7), (10.0, -9.0), (1.0, 0.3)]
DTYPES = ["float64", "float32"]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("k", "a"), BOUNDS_AND_A)
def test_rho_at_zero_is_eq14(k, a, dtype):
    """`rho(0, a; k) = k^2 / (k^2 - a^2)` up to rounding (eq. 14), and the quadrature."""
    _, a, k = _rounded(0.0, a, k, dtype)
    u = U64 if dtype == "float64" else U32
    expected = k * k / (k * k - a * a)  # float64 at float32-exact inputs: exact to 1e-16
    got = float(_rho_np(0.0, a, k, dtype))
    assert abs(got - expected) <= 8 * u * (1 + k / (k - abs(a))) * expected
    _check(0.0, a, k, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("k", "a"), BOUNDS_AND_A)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rho_near_zero(k, a, sign, dtype):
    """|z| from 1e-12 to 1e-3 of k (the series branch holds up to w = 1e-3, about
    |z| = 5e-4 k at a = 0)."""
    rels = []
    for mag in [1e-12, 1e-8, 1e-6, 1e-5, 1e-4, 1e-3]:
        rels.append(_check(sign * mag * k, a, k, dtype))
    assert max(rels) < (1e-13 if dtype == "float64" else 1e-5)


def _z_for_w(w: float, a: float, k: float) -> float:
    """The z of either sign with `w = 2 |z| k / G = |w|`, `G` the gap product of the side
    `z` moves towards (`barrier.rho`): `G = (k - a - z)(k + a)` for `z > 0`,
    `(k + a + z)(k - a)` for `z < 0`. Solving `|w| G = 2 |z| k` for z:
    `z = w (k^2 - a^2) / (2k + w (k + a))` for `w > 0`, `w (k^2 - a^2) / (2k + |w| (k - a))`
    for `w < 0` (the sign of `w` is the side)."""
    side = k + a if w > 0 else k - a
    return w * (k * k - a * a) / (2.0 * k + abs(w) * side)


def _w_of(z: float, a: float, k: float) -> float:
    """`w` as the code forms it (float64), to check which side of the threshold z is."""
    x = a + z
    gap = (k - x) * (k + a) if z >= 0 else (k + x) * (k - a)
    return 2.0 * abs(z) * k / gap


# Where `rho` hands over from the series of `log1p(w) / w` to the closed form (`barrier.py`,
# `_SERIES_BELOW`), written out here so that moving it in the code fails the test below.
SERIES_W = 1e-3


@functools.cache
def _fifth_derivative_of_log1p_over_w(w: float) -> float:
    """d^5/dw^5 of the code's `log1p(w) / w` by autodiff, in float64. The series branch is
    a polynomial of degree 4, so this is exactly 0 there; on the closed-form branch it is
    not (about -20 near w = 0, whatever rounding does to it): it tells the branch apart."""
    import jax

    from iblf_jax.barrier import _log1p_over_w

    d = _log1p_over_w
    for _ in range(5):
        d = jax.grad(d)
    return float(d(jnp.asarray(w, "float64")))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("k", "a"), BOUNDS_AND_A)
def test_rho_either_side_of_series_threshold(k, a, dtype):
    """Across `w = 1e-3`, where the series of `log1p(w)/w` gives way to the closed form:
    both sides agree with the quadrature, for z of either sign; in float64, the branch
    taken changes exactly there (the series below, the closed form above) and rho does
    not jump (its change across `2e-9` in w is the slope times the step, to rounding)."""
    rels = []
    for w in [0.9e-3, 0.999e-3, 1e-3 * (1 - 1e-7), 1e-3, 1e-3 * (1 + 1e-7), 1.001e-3, 1.1e-3]:
        for sgn in (1.0, -1.0):
            rels.append(_check(_z_for_w(sgn * w, a, k), a, k, dtype))
    assert max(rels) < (1e-13 if dtype == "float64" else 1e-5)
    if dtype == "float64":
        for sgn in (1.0, -1.0):
            w_lo, w_hi = SERIES_W * (1 - 1e-9), SERIES_W * (1 + 1e-9)
            z_lo, z_hi = _z_for_w(sgn * w_lo, a, k), _z_for_w(sgn * w_hi, a, k)
            assert _w_of(z_lo, a, k) < SERIES_W < _w_of(z_hi, a, k)  # really either side
            assert _fifth_derivative_of_log1p_over_w(w_lo) == 0.0  # series
            assert _fifth_derivative_of_log1p_over_w(w_hi) != 0.0  # closed form
            lo, hi = _rho_np([z_lo, z_hi], a, k, "float64")
            change = rho_quadrature(z_hi, a, k) - rho_quadrature(z_lo, a, k)
            assert abs((hi - lo) - change) <= 16 * U64 * (1 + k / _gap(z_hi, a, k)) * abs(hi)


BULK = [
    (0.3, 0.0, 0.8),
    (-0.4, 0.3, 0.8),
    (1.9, -0.5, 2.5),
    (-3.0, 1.0, 2.5),
    (7.5, -1.0, 10.0),
    (-12.0, 6.0, 10.0),
    (0.25, 0.5, 1.0),
]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("z", "a", "k"), BULK)
def test_rho_bulk(z, a, k, dtype):
    rel = _check(z, a, k, dtype)
    assert rel < (1e-13 if dtype == "float64" else 1e-5)


@pytest.mark.parametrize("frac", [1e-3, 1e-6, 1e-9, 1e-12])
@pytest.mark.parametrize(("k", "a"), [(0.8, 0.0), (0.8, 0.5), (2.5, -2.0), (10.0, 9.0)])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_rho_near_edge_float64(k, a, frac, side):
    """`|a + z| = k (1 - frac)`: the log singularity of rho; error within `u k / gap`."""
    z = side * k * (1 - frac) - a
    assert abs(a + z) < k
    rel = _check(z, a, k, "float64")
    if frac >= 1e-6:
        assert rel < 1e-10  # the problem's condition number is ~1/frac here


@pytest.mark.parametrize("frac", [1e-2, 1e-3, 1e-4])
@pytest.mark.parametrize(("k", "a"), [(0.8, 0.0), (2.5, -2.0), (10.0, 3.0)])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_rho_near_edge_float32(k, a, frac, side):
    _check(side * k * (1 - frac) - a, a, k, "float32")


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    ("z", "a", "k"),
    [(-0.1, 0.8 * (1 - 1e-4), 0.8), (1e-3, -0.8 * (1 - 1e-3), 0.8), (-4.0, 2.49, 2.5)],
)
def test_rho_near_edge_in_a(z, a, k, dtype):
    """`|a| -> k` (the pole near the other end of the integral)."""
    _check(z, a, k, dtype)


def test_rho_is_vectorised_and_keeps_shape():
    z = jnp.linspace(-0.5, 0.5, 11)
    out = rho(z, jnp.full(11, 0.1), jnp.asarray(0.8))
    assert out.shape == (11,)
    expected = [rho_quadrature(float(zi), 0.1, 0.8) for zi in np.asarray(z)]
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-13)


@st.composite
def _domain_points(draw):
    """(z, a, k) with |a| < k and |a + z| < k, margins down to 1e-6 of k."""
    k = draw(st.floats(0.05, 50.0))
    ua = draw(st.floats(-(1 - 1e-6), 1 - 1e-6))
    uw = draw(
        st.one_of(
            st.floats(-(1 - 1e-6), 1 - 1e-6),
            st.floats(-1e-3, 1e-3).map(lambda e, ua=ua: ua + e),  # z near 0
        ).filter(lambda v: abs(v) < 1 - 1e-6)
    )
    a = ua * k
    return uw * k - a, a, k


def _hypothesis_check(z, a, k, dtype):
    u = U64 if dtype == "float64" else U32
    z, a, k = _rounded(z, a, k, dtype)
    assume(abs(a) < k and abs(a + z) < k)
    # The bound of _check grows like 1 / (1 - |r|), which is only meaningful while
    # 1 - |r| is resolvable; test_rho_opposite_edges covers the rest of the domain.
    assume(_one_minus_abs_r(z, a, k) > 256 * u)
    _check(z, a, k, dtype)


@settings(max_examples=200, deadline=None)
@given(_domain_points())
def test_rho_hypothesis_float64(zak):
    _hypothesis_check(*zak, "float64")


@settings(max_examples=200, deadline=None)
@given(_domain_points())
def test_rho_hypothesis_float32(zak):
    _hypothesis_check(*zak, "float32")


@pytest.mark.parametrize(
    ("frac", "dtype"), [(1e-4, "float32"), (1e-8, "float64"), (1e-9, "float64")]
)
def test_rho_opposite_edges(frac, dtype):
    """`a = k (1 - frac)`, `a + z = -a`: rho ~ log(1 / frac) / 2, condition ~ 1 / frac."""
    k = 1.0
    a = k * (1 - frac)
    z, a, k = _rounded(-2 * a, a, k, dtype)
    u = U64 if dtype == "float64" else U32
    exact = rho_quadrature(z, a, k)
    got = float(_rho_np(z, a, k, dtype))
    assert np.isfinite(got)
    assert abs(got - exact) <= 64 * u * (1 + k / _gap(z, a, k)) * exact


# ---------------------------------------------------------------------------------------
# barrier gain


@pytest.mark.parametrize("dtype", DTYPES)
def test_barrier_gain_closed_form(dtype):
    """`beta = k^2 / (k^2 - x^2) = 1 / ((1 - x/k)(1 + x/k))`; beta(0) = 1, even in x,
    equal to rho(0, x; k) (eq. 14), and without bound towards the edge."""
    k = 2.5
    x = np.array([0.0, 0.3, -0.3, 1.0, -2.0, 2.4, 2.5 * (1 - 1e-3), -2.5 * (1 - 1e-3)], dtype)
    beta = barrier_gain(jnp.asarray(x), jnp.asarray(k, dtype))
    assert beta.dtype == jnp.dtype(dtype) and beta.shape == x.shape
    got = np.asarray(beta, dtype=np.float64)
    xd = x.astype(np.float64)
    expected = 1.0 / ((1.0 - xd / k) * (1.0 + xd / k))
    u = U64 if dtype == "float64" else U32
    np.testing.assert_allclose(got, expected, rtol=8 * u * (1 + k / (k - np.abs(xd))).max())
    assert got[0] == 1.0
    assert got[1] == got[2] and got[-1] == got[-2]
    assert got[-1] > 400  # 1 / (1e-3 (2 - 1e-3)) = 500.25
    rho0 = _rho_np(np.zeros_like(x), x, np.full_like(x, k), dtype)
    np.testing.assert_allclose(got, rho0, rtol=8 * u * (1 + k / (k - np.abs(xd))).max())
