"""Tests for ``iblf_jax.designs.sampling``: each method's defining property, and config errors.

The properties are checked against independent ground truth (stratum counts, dyadic
interval counts, ``itertools.product``, a Kolmogorov-Smirnov test), never against numbers
the sampler itself produced.
"""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from iblf_jax.designs.sampling import draw_chunk, draw_samples, grid_size
from iblf_jax.designs.vary import Choice, Range, parse_vary

ALLOWED = ("k1", "k2", "k3", "tau1", "tau2", "x1_0", "d_amp", "yd_freq")
STATIC = ("dt", "t_final", "samples", "chunk_size")
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
FAST = settings(max_examples=25, deadline=None)


def _strata(u: np.ndarray, n: int) -> np.ndarray:
    """Stratum index ``floor(u * n)`` of unit coordinates ``u`` in ``[0, 1)``."""
    return np.floor(u * n).astype(np.int64)


def _ranges(d: int) -> dict[str, Range]:
    """``d`` linear ranges with distinct, non-unit bounds."""
    return {f"p{j}": Range(low=-1.0 - j, high=2.0 + 3.0 * j) for j in range(d)}


# --------------------------------------------------------------------------- LHS


@FAST
@given(n=st.integers(1, 64), d=st.integers(1, 4), seed=SEEDS)
def test_lhs_one_point_per_stratum_per_dimension(n: int, d: int, seed: int) -> None:
    vary = _ranges(d)
    out = draw_samples(vary, "lhs", n, seed)
    for spec, col in zip(vary.values(), out.values(), strict=True):
        u = (col - spec.low) / (spec.high - spec.low)
        assert np.array_equal(np.sort(_strata(u, n)), np.arange(n))


@FAST
@given(n=st.integers(3, 64), seed=SEEDS)  # n >= 3: strata wholly below 5.0 outnumber n // 2
def test_lhs_log_range_hits_every_log_stratum_once(n: int, seed: int) -> None:
    spec = Range(low=1e-3, high=10.0, scale="log")
    col = draw_samples({"tau1": spec}, "lhs", n, seed)["tau1"]
    assert np.all((col >= spec.low) & (col <= spec.high))
    u = (np.log(col) - math.log(spec.low)) / (math.log(spec.high) - math.log(spec.low))
    assert np.array_equal(np.sort(_strata(u, n)), np.arange(n))
    # The linear strata are not hit once each: far more points lie below the midpoint.
    assert np.count_nonzero(col < 0.5 * (spec.low + spec.high)) > n // 2


@FAST
@given(c=st.integers(1, 8), k=st.integers(1, 5), seed=SEEDS)
def test_lhs_choice_balanced_when_n_is_a_multiple(c: int, k: int, seed: int) -> None:
    values = tuple(float(10 * i) for i in range(k))
    col = draw_samples({"x1_0": Choice(values)}, "lhs", c * k, seed)["x1_0"]
    assert [np.count_nonzero(col == v) for v in values] == [c] * k


# --------------------------------------------------------------------------- Sobol


@FAST
@given(m=st.integers(2, 9), d=st.integers(1, 5), seed=SEEDS)
def test_sobol_power_of_two_is_balanced_in_halves_and_quarters(m: int, d: int, seed: int) -> None:
    n = 2**m
    # Power-of-two bounds keep the unit <-> value map exact for Sobol's binary fractions.
    vary = {f"p{j}": Range(low=-4.0, high=4.0) for j in range(d)}
    out = draw_samples(vary, "sobol", n, seed)
    for col in out.values():
        u = (col + 4.0) / 8.0
        assert np.array_equal(np.bincount(_strata(u, 2), minlength=2), [n // 2] * 2)
        assert np.array_equal(np.bincount(_strata(u, 4), minlength=4), [n // 4] * 4)
        # A scrambled Sobol' net stratifies each dimension at every dyadic level up to n.
        assert np.array_equal(np.bincount(_strata(u, n), minlength=n), np.ones(n))


@FAST
@given(m=st.integers(2, 8), seed=SEEDS)
def test_sobol_choice_of_four_is_exactly_balanced(m: int, seed: int) -> None:
    values = (-0.5, 0.0, 0.25, 0.5)
    col = draw_samples({"x1_0": Choice(values)}, "sobol", 2**m, seed)["x1_0"]
    assert [np.count_nonzero(col == v) for v in values] == [2**m // 4] * 4


@pytest.mark.parametrize("n", [1, 3, 100, 1000])
def test_sobol_other_sizes_work_without_warning(n: int) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = draw_samples({"k1": Range(0.1, 3.0), "k2": Range(0.5, 1.5)}, "sobol", n, 7)
    assert all(col.shape == (n,) for col in out.values())
    assert all(
        np.all((col >= lo) & (col <= hi))
        for col, (lo, hi) in zip(out.values(), [(0.1, 3.0), (0.5, 1.5)], strict=True)
    )


# --------------------------------------------------------------------------- random


def test_random_is_uniform_and_log_uniform() -> None:
    vary = {"k1": Range(0.1, 3.0), "tau1": Range(0.01, 0.3, scale="log")}
    out = draw_samples(vary, "random", 4000, 123)
    assert stats.kstest(out["k1"], stats.uniform(loc=0.1, scale=2.9).cdf).pvalue > 1e-3
    assert stats.kstest(out["tau1"], stats.loguniform(0.01, 0.3).cdf).pvalue > 1e-3
    # and not log-uniform / uniform the other way round
    assert stats.kstest(out["k1"], stats.loguniform(0.1, 3.0).cdf).pvalue < 1e-6
    assert stats.kstest(out["tau1"], stats.uniform(loc=0.01, scale=0.29).cdf).pvalue < 1e-6


def test_random_columns_are_uncorrelated() -> None:
    out = draw_samples(_ranges(3), "random", 4000, 5)
    corr = np.corrcoef(np.stack(list(out.values())))
    assert np.all(np.abs(corr[np.triu_indices(3, k=1)]) < 0.1)


# --------------------------------------------------------------------------- shared


@FAST
@given(
    method=st.sampled_from(["random", "lhs", "sobol"]),
    n=st.integers(1, 200),
    low=st.floats(1e-6, 1e3),
    ratio=st.floats(1.0001, 1e6),
    seed=SEEDS,
)
def test_log_and_linear_ranges_stay_within_bounds(
    method: str, n: int, low: float, ratio: float, seed: int
) -> None:
    high = low * ratio
    vary = {"tau1": Range(low, high, scale="log"), "k1": Range(-high, high)}
    out = draw_samples(vary, method, n, seed)
    for spec, col in zip(vary.values(), out.values(), strict=True):
        assert col.dtype == np.float64 and col.shape == (n,)
        assert np.all(np.isfinite(col))
        assert np.all((col >= spec.low) & (col <= spec.high))


@pytest.mark.parametrize("method", ["random", "lhs", "sobol"])
def test_same_seed_identical_different_seed_different(method: str) -> None:
    vary = {
        "k1": Range(0.1, 3.0),
        "tau1": Range(0.01, 0.3, scale="log"),
        "x1_0": Choice((-0.5, 0.0, 0.5)),
    }
    a = draw_samples(vary, method, 64, 11)
    b = draw_samples(vary, method, 64, 11)
    c = draw_samples(vary, method, 64, 12)
    assert list(a) == list(vary)
    assert all(a[k].tobytes() == b[k].tobytes() for k in vary)
    assert not np.array_equal(a["k1"], c["k1"])
    assert not np.array_equal(a["tau1"], c["tau1"])


@pytest.mark.parametrize("method", ["grid", "random", "lhs", "sobol"])
def test_choice_columns_contain_only_listed_values(method: str) -> None:
    values = (-0.5, 0.0, 0.5)
    vary = {"x1_0": Choice(values), "d_amp": Choice((0.2,))}
    samples = None if method == "grid" else 97
    out = draw_samples(vary, method, samples, 3)
    assert set(out["x1_0"].tolist()) <= set(values)
    assert set(out["d_amp"].tolist()) == {0.2}
    if method != "grid":
        assert set(out["x1_0"].tolist()) == set(values)  # 97 draws hit all three


@pytest.mark.parametrize("method", ["grid", "random", "lhs", "sobol"])
def test_empty_vary_returns_empty(method: str) -> None:
    assert draw_samples({}, method, None if method == "grid" else 8, 0) == {}
    assert grid_size({}) == 1


def test_unknown_method_lists_all() -> None:
    with pytest.raises(ValueError, match="halton") as info:
        draw_samples({"k1": Range(0.0, 1.0)}, "halton", 8, 0)
    for name in ("grid", "random", "lhs", "sobol"):
        assert name in str(info.value)


@pytest.mark.parametrize("method", ["random", "lhs", "sobol"])
@pytest.mark.parametrize("samples", [None, 0, -3, 2.0, True])
def test_non_grid_needs_positive_int_samples(method: str, samples: object) -> None:
    with pytest.raises(ValueError, match="samples"):
        draw_samples({"k1": Range(0.0, 1.0)}, method, samples, 0)  # type: ignore[arg-type]


@pytest.mark.parametrize("method", ["random", "lhs", "sobol"])
def test_count_is_grid_only(method: str) -> None:
    with pytest.raises(ValueError, match=r"sweep\.vary\.k2\.count"):
        draw_samples({"k1": Range(0.0, 1.0), "k2": Range(0.0, 1.0, count=3)}, method, 8, 0)


# --------------------------------------------------------------------------- grid


@FAST
@given(counts=st.lists(st.integers(1, 4), min_size=1, max_size=4), choice=st.booleans())
def test_grid_is_the_cartesian_product(counts: list[int], choice: bool) -> None:
    vary: dict = {
        f"p{j}": Range(1.0 + j, 5.0 + j, scale="log" if j % 2 else "linear", count=c)
        for j, c in enumerate(counts)
    }
    if choice:
        vary["x1_0"] = Choice((0.5, -0.5, 0.0))
    out = draw_samples(vary, "grid", None, 0)
    expected_size = math.prod(counts) * (3 if choice else 1)
    assert grid_size(vary) == expected_size
    rows = list(zip(*(out[k].tolist() for k in vary), strict=True))
    assert len(rows) == expected_size
    assert len(set(rows)) == expected_size  # every combination exactly once
    axes = []
    for key, spec in vary.items():
        if isinstance(spec, Choice):
            axes.append(list(spec.values))  # Choice keeps its listed order
        else:
            axis = sorted(set(out[key].tolist()))  # a Range's points, increasing
            assert len(axis) == spec.count
            assert spec.low <= axis[0] and axis[-1] <= spec.high
            axes.append(axis)
    assert rows == list(itertools.product(*axes))  # and in itertools.product order


def test_grid_points_and_order() -> None:
    vary = {
        "k1": Range(0.0, 1.0, count=3),
        "tau1": Range(0.01, 1.0, scale="log", count=3),
        "x1_0": Choice((-0.5, 0.5)),
    }
    out = draw_samples(vary, "grid", 18, 0)
    expected = list(itertools.product([0.0, 0.5, 1.0], [0.01, 0.1, 1.0], [-0.5, 0.5]))
    got = list(zip(out["k1"], out["tau1"], out["x1_0"], strict=True))
    assert np.allclose(np.array(got), np.array(expected), rtol=1e-12, atol=0.0)


def test_grid_chunks_are_in_product_order_and_equal_the_whole_draw() -> None:
    """A sweep draws its grid chunk by chunk (`draw_chunk`): every chunk, at any offset,
    holds the rows of `itertools.product` (first parameter slowest) and of the whole
    draw `draw_samples`, bit for bit."""
    vary = {
        "k1": Range(0.0, 1.0, count=3),
        "tau1": Range(0.01, 1.0, scale="log", count=4),
        "x1_0": Choice((0.5, -0.5)),
    }
    whole = draw_samples(vary, "grid", None, 0)
    product = np.array(list(itertools.product(*(np.unique(whole[k]) if k != "x1_0"
                                                else [0.5, -0.5] for k in vary))))  # fmt: skip
    assert np.array_equal(np.column_stack([whole[k] for k in vary]), product)
    assert product[:, 0].tolist() == [0.0] * 8 + [0.5] * 8 + [1.0] * 8  # slowest
    assert product[:8, 2].tolist() == [0.5, -0.5] * 4  # fastest
    for start, stop in [(0, 24), (0, 5), (5, 13), (13, 24), (23, 24), (7, 7)]:
        chunk = draw_chunk(vary, "grid", None, 0, start, stop)
        got = np.column_stack([chunk[k] for k in vary]).reshape(stop - start, 3)
        assert np.array_equal(got, product[start:stop]), (start, stop)


def test_grid_count_one_is_the_midpoint() -> None:
    vary = {"k1": Range(1.0, 3.0, count=1), "tau1": Range(0.01, 1.0, scale="log", count=1)}
    out = draw_samples(vary, "grid", None, 0)
    assert out["k1"].tolist() == [2.0]
    assert out["tau1"] == pytest.approx([0.1], rel=1e-12)


def test_grid_ignores_seed() -> None:
    vary = {"k1": Range(0.0, 1.0, count=4), "x1_0": Choice((1.0, 2.0))}
    a, b = draw_samples(vary, "grid", None, 0), draw_samples(vary, "grid", None, 99)
    assert all(a[k].tobytes() == b[k].tobytes() for k in vary)


def test_grid_range_needs_count() -> None:
    vary = {"k1": Range(0.0, 1.0, count=2), "tau1": Range(0.1, 1.0)}
    with pytest.raises(ValueError, match=r"sweep\.vary\.tau1"):
        draw_samples(vary, "grid", None, 0)
    with pytest.raises(ValueError, match=r"sweep\.vary\.tau1"):
        grid_size(vary)


def test_grid_samples_must_match_grid_size() -> None:
    vary = {"k1": Range(0.0, 1.0, count=3), "x1_0": Choice((1.0, 2.0))}
    assert len(draw_samples(vary, "grid", 6, 0)["k1"]) == 6
    with pytest.raises(ValueError) as info:
        draw_samples(vary, "grid", 10, 0)
    assert "10" in str(info.value) and "6" in str(info.value)


# --------------------------------------------------------------------------- parse_vary


def test_parse_vary_valid_table() -> None:
    table = {
        "tau1": {"low": 0.01, "high": 0.3, "scale": "log"},
        "k1": {"low": 0, "high": 3, "count": 4},
        "x1_0": {"values": [-0.5, 0, 0.5]},
    }
    out = parse_vary(table, ALLOWED, STATIC)
    assert list(out) == ["tau1", "k1", "x1_0"]
    assert out["tau1"] == Range(0.01, 0.3, "log", None)
    assert out["k1"] == Range(0.0, 3.0, "linear", 4)
    assert out["x1_0"] == Choice((-0.5, 0.0, 0.5))
    assert all(isinstance(v, float) for v in (out["k1"].low, out["k1"].high))
    assert all(isinstance(v, float) for v in out["x1_0"].values)
    assert parse_vary({}, ALLOWED, STATIC) == {}


BAD_TABLES = [
    # (name, entry, fragment that must also appear in the message)
    ("dt", {"low": 1e-4, "high": 1e-3}, "static setting and cannot be varied"),
    ("samples", {"values": [1, 2]}, "static setting and cannot be varied"),
    ("k9", {"low": 0.0, "high": 1.0}, "k1"),  # lists the allowed names
    ("k1", 0.5, "must be a table"),
    ("k1", [0.1, 0.2], "must be a table"),
    ("k1", {"low": 0.0, "high": 1.0, "step": 0.1}, "step"),
    ("k1", {"values": [1.0], "low": 0.0}, "values"),
    ("k1", {"values": [1.0], "high": 1.0}, "values"),
    ("k1", {}, "low"),
    ("k1", {"low": 0.0}, "high"),
    ("k1", {"high": 1.0}, "low"),
    ("k1", {"scale": "log"}, "low"),
    ("k1", {"low": "0", "high": 1.0}, "'0'"),
    ("k1", {"low": 0.0, "high": True}, "True"),
    ("k1", {"low": float("nan"), "high": 1.0}, "nan"),
    ("k1", {"low": 0.0, "high": float("inf")}, "inf"),
    ("k1", {"low": 1.0, "high": 1.0}, "empty or inverted range"),
    ("k1", {"low": 2.0, "high": 1.0}, "empty or inverted range"),
    ("k1", {"low": 0.0, "high": 1.0, "scale": "exp"}, "'exp'"),
    ("k1", {"low": 0.0, "high": 1.0, "scale": 1}, "linear"),
    ("tau1", {"low": 0.0, "high": 1.0, "scale": "log"}, "low"),
    ("d_amp", {"low": -1.0, "high": 1.0, "scale": "log"}, "-1.0"),
    ("k1", {"low": 0.0, "high": 1.0, "count": 0}, "count"),
    ("k1", {"low": 0.0, "high": 1.0, "count": -2}, "count"),
    ("k1", {"low": 0.0, "high": 1.0, "count": 2.0}, "count"),
    ("k1", {"low": 0.0, "high": 1.0, "count": True}, "count"),
    ("k1", {"values": []}, "values"),
    ("k1", {"values": 0.5}, "values"),
    ("k1", {"values": [0.1, "a"]}, "'a'"),
    ("k1", {"values": [0.1, False]}, "False"),
    ("k1", {"values": [0.1, float("nan")]}, "nan"),
]


@pytest.mark.parametrize(("name", "entry", "fragment"), BAD_TABLES)
def test_parse_vary_rejects_bad_entries(name: str, entry: object, fragment: str) -> None:
    table = {"k2": {"low": 0.0, "high": 1.0}, name: entry}  # a good entry first
    with pytest.raises(ValueError) as info:
        parse_vary(table, ALLOWED, STATIC)
    message = str(info.value)
    assert f"sweep.vary.{name}" in message
    assert fragment in message


def test_parse_vary_unknown_name_lists_allowed_sorted() -> None:
    with pytest.raises(ValueError) as info:
        parse_vary({"gain": {"low": 0.0, "high": 1.0}}, ALLOWED, STATIC)
    assert str(sorted(ALLOWED)) in str(info.value)


def test_parse_vary_field_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"sweep\.vary\.k1\.count"):
        parse_vary({"k1": {"low": 0.0, "high": 1.0, "count": 0}}, ALLOWED)
    with pytest.raises(ValueError, match=r"sweep\.vary\.k1\.scale"):
        parse_vary({"k1": {"low": 0.0, "high": 1.0, "scale": "ln"}}, ALLOWED)
    with pytest.raises(ValueError, match=r"sweep\.vary\.k1\.values\[1\]"):
        parse_vary({"k1": {"values": [0.0, "x"]}}, ALLOWED)


def test_parse_vary_rejects_non_table() -> None:
    with pytest.raises(ValueError, match=r"sweep\.vary"):
        parse_vary([("k1", {"low": 0.0, "high": 1.0})], ALLOWED)  # type: ignore[arg-type]


@FAST
@given(
    low=st.floats(-1e6, 1e6, allow_nan=False),
    width=st.floats(1e-3, 1e6),
    n=st.integers(1, 50),
    seed=SEEDS,
)
def test_parsed_range_round_trips_into_samples(low: float, width: float, n: int, seed: int) -> None:
    high = low + width
    vary = parse_vary({"k1": {"low": low, "high": high}}, ALLOWED)
    col = draw_samples(vary, "lhs", n, seed)["k1"]
    assert np.all((col >= low) & (col <= high))
