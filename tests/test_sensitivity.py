"""Sobol' sensitivity: the Saltelli design, the analysis, the `[sensitivity]` table, the command.

Ground truths: SALib's own Saltelli sampler (the row order), the analytic indices of the
Ishigami function and of a failure indicator that depends on one input only, the
closed-form mapping of log ranges, and the documented value of a failed sample.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from iblf_jax import cli
from iblf_jax.config import parse_config, to_toml
from iblf_jax.designs.saltelli import check_saltelli, saltelli_unit
from iblf_jax.designs.sampling import draw_chunk
from iblf_jax.designs.vary import Choice, Range
from iblf_jax.schema.sensitivity import SENSITIVITY_OUTPUTS
from iblf_jax.sensitivity import analyse, sensitivity, sensitivity_config
from iblf_jax.sensitivity.analysis import OUTPUTS, output_table, sobol_indices

PI = math.pi


def ishigami_indices(a: float = 7.0, b: float = 0.1) -> dict[str, tuple[float, float]]:
    """Analytic `(S1, ST)` of `sin x1 + a sin^2 x2 + b x3^4 sin x1` on `[-pi, pi]^3`."""
    v1 = 0.5 * (1 + b * PI**4 / 5) ** 2
    v2 = a * a / 8
    v13 = 8 * b * b * PI**8 / 225
    v = v1 + v2 + v13
    return {"x1": (v1 / v, (v1 + v13) / v), "x2": (v2 / v, v2 / v), "x3": (0.0, v13 / v)}


def saltelli_columns(vary: dict, samples: int, seed: int, start=0, stop=None) -> dict:
    """Rows `start:stop` of the `"saltelli"` sweep method on the box, as a sweep draws them."""
    return draw_chunk(vary, "saltelli", samples, seed, start, samples if stop is None else stop)


def design_rows(vary: dict, base: int, seed: int, chunk: int) -> pd.DataFrame:
    """The design as a sweep would hold it: chunk by chunk, with `sample_id`."""
    n = base * (len(vary) + 2)
    parts = [saltelli_columns(vary, n, seed, s, min(s + chunk, n)) for s in range(0, n, chunk)]
    cols = {k: np.concatenate([p[k] for p in parts]) for k in vary}
    return pd.DataFrame({"sample_id": np.arange(n), **cols})


# ---------------------------------------------------------------- the design


def test_design_is_salib_saltelli_order():
    from SALib.sample import sobol

    d, base, seed = 4, 32, 7
    problem = {"num_vars": d, "names": list("abcd"), "bounds": [[0.0, 1.0]] * d}
    expected = sobol.sample(problem, base, calc_second_order=False, scramble=True, seed=seed)
    np.testing.assert_array_equal(saltelli_unit(d, seed, 0, base * (d + 2)), expected)


@pytest.mark.parametrize("chunk", [1, 5, 7, 13, 100])
def test_chunks_equal_the_whole_design(chunk):
    vary = {"a": Range(0.0, 1.0), "b": Range(0.01, 10.0, "log"), "c": Choice((1.0, 2.0, 3.0))}
    whole = saltelli_columns(vary, 16 * 5, seed=3)
    rows = design_rows(vary, 16, 3, chunk)  # 80 rows: 7, 13 and 100 do not divide it
    for name in vary:
        np.testing.assert_array_equal(rows[name].to_numpy(), whole[name])


def test_rows_of_one_base_point_differ_in_one_column_each():
    """`AB^(j)` is `A` with column j from `B`: the Saltelli structure, checked directly."""
    d = 3
    u = saltelli_unit(d, 0, 0, 4 * (d + 2)).reshape(4, d + 2, d)
    a, b = u[:, 0], u[:, -1]
    for j in range(d):
        expect = a.copy()
        expect[:, j] = b[:, j]
        np.testing.assert_array_equal(u[:, 1 + j], expect)


def test_log_range_is_uniform_in_log():
    vary = {"lin": Range(-2.0, 6.0), "log": Range(1e-3, 10.0, "log")}
    cols = saltelli_columns(vary, 8 * 4, seed=1)
    unit = saltelli_unit(2, 1, 0, 8 * 4)
    np.testing.assert_allclose((cols["lin"] + 2.0) / 8.0, unit[:, 0], atol=1e-12)
    frac = (np.log(cols["log"]) - math.log(1e-3)) / (math.log(10.0) - math.log(1e-3))
    np.testing.assert_allclose(frac, unit[:, 1], atol=1e-12)


@pytest.mark.parametrize("samples", [0, 5 * 3, 5 * 6, 5 * 1, 81, 2.0 * 5 * 4, True])
def test_bad_saltelli_sample_counts(samples):
    with pytest.raises(ValueError, match=r"sweep\.samples"):
        check_saltelli(3, samples)


# ---------------------------------------------------------------- the analysis


def test_ishigami_indices_within_their_intervals():
    vary = {f"x{i}": Range(-PI, PI) for i in (1, 2, 3)}
    rows = design_rows(vary, 1024, seed=1, chunk=1000)
    x1, x2, x3 = (rows[k].to_numpy() for k in vary)
    rows["f"] = np.sin(x1) + 7.0 * np.sin(x2) ** 2 + 0.1 * x3**4 * np.sin(x1)
    got = sobol_indices(rows[["f"]], list(vary), resamples=500, seed=0).set_index("parameter")
    for name, (s1, st) in ishigami_indices().items():
        r = got.loc[name]
        assert abs(r.S1 - s1) <= r.S1_conf, (name, r.S1, s1, r.S1_conf)
        assert abs(r.ST - st) <= r.ST_conf, (name, r.ST, st, r.ST_conf)
        assert r.S1_conf < 0.1 and r.ST_conf < 0.1  # intervals narrow enough to mean something


def synthetic_rows(base: int = 512) -> pd.DataFrame:
    """A model that fails when x1 > 0.5 (its metrics NaN, as a sweep leaves tail metrics)."""
    vary = {"x1": Range(0.0, 1.0), "x2": Range(0.0, 1.0)}
    rows = design_rows(vary, base, seed=2, chunk=333)
    failed = rows["x1"] > 0.5
    rows["status"] = np.where(failed, "state_violation", "ok")
    rows["kc1"], rows["uc"] = 2.0, 3.0
    rows["margin_rel_min"] = np.where(failed, 0.01, 0.2 + 0.1 * rows["x2"])
    rows["z1_tail_max"] = np.where(failed, np.nan, 0.1 * rows["x2"])
    rows["u_abs_max"] = np.where(failed, 0.5, 1.0 + rows["x2"])
    return rows


def test_failed_samples_take_their_documented_values():
    rows = synthetic_rows(16)
    out = output_table(rows)
    assert list(out.columns) == list(SENSITIVITY_OUTPUTS) == list(OUTPUTS)
    assert np.isfinite(out.to_numpy()).all()
    failed = rows["status"] != "ok"
    assert failed.any() and (~failed).any()
    np.testing.assert_array_equal(out["failed"], failed.astype(float))
    np.testing.assert_array_equal(out.loc[failed, "margin_rel_min"], 0.0)
    np.testing.assert_array_equal(out.loc[failed, "z1_tail_max"], 2.0)  # kc1
    np.testing.assert_array_equal(out.loc[failed, "u_abs_max"], 3.0)  # uc
    np.testing.assert_array_equal(out.loc[~failed, "z1_tail_max"], rows.loc[~failed, "z1_tail_max"])


def test_failure_indicator_of_one_input_has_indices_one_and_zero():
    """`1{x1 > 0.5}` depends on x1 alone: S1 = ST = 1 for x1, 0 for x2 (analytic)."""
    rows = synthetic_rows()
    got = sobol_indices(output_table(rows), ["x1", "x2"], resamples=300, seed=0)
    assert np.isfinite(got[["S1", "ST"]].to_numpy()).all()  # no NaN from the failed rows
    g = got[got["output"] == "failed"].set_index("parameter")
    for name, truth in (("x1", 1.0), ("x2", 0.0)):
        for idx in ("S1", "ST"):
            assert abs(g.loc[name, idx] - truth) <= max(g.loc[name, f"{idx}_conf"], 1e-9)
    # z1_tail_max: 0.1 x2 where ok, kc1 = 2 where failed: x1 decides most, x2 only ok ones.
    z = got[got["output"] == "z1_tail_max"].set_index("parameter")
    assert z.loc["x1", "ST"] > 0.9 and z.loc["x2", "ST"] < 0.05


def test_ok_sample_without_a_metric_is_an_error():
    rows = synthetic_rows(4)
    ok = rows.index[rows["status"] == "ok"][0]
    rows.loc[ok, "u_abs_max"] = np.nan
    with pytest.raises(ValueError, match="u_abs_max"):
        output_table(rows)


def test_constant_output_has_no_indices():
    rows = synthetic_rows(8)
    rows["status"] = "ok"
    got = sobol_indices(output_table(rows, ["failed"]), ["x1", "x2"])
    assert (got["variance"] == 0).all() and got["S1"].isna().all()


# ---------------------------------------------------------------- the [sensitivity] table

SWEEP = {"samples": 8, "vary": {"k1": {"low": 0.2, "high": 2.0}}}


def cfg_with(sens, **top):
    raw = {"name": "s", "plant": "case1", "sweep": SWEEP, "sensitivity": sens, **top}
    return parse_config(raw)


def test_sensitivity_table_round_trips():
    cfg = cfg_with({"base": 64, "outputs": ["failed", "u_abs_max"], "resamples": 50, "seed": 3})
    s = cfg.sensitivity
    assert (s.base, s.outputs, s.resamples, s.seed) == (64, ("failed", "u_abs_max"), 50, 3)
    import tomllib

    assert parse_config(tomllib.loads(to_toml(cfg))) == cfg
    over = parse_config({"name": "s", "plant": "case1", "sweep": SWEEP},
                        ["sensitivity.base=32"])  # fmt: skip
    assert over.sensitivity.base == 32 and over.sensitivity.outputs == SENSITIVITY_OUTPUTS


@pytest.mark.parametrize(
    "sens, key",
    [
        ({"base": 100}, "sensitivity.base"),
        ({"base": 1}, "sensitivity.base"),
        ({"base": 64.0}, "sensitivity.base"),
        ({"outputs": ["z1_max"]}, "sensitivity.outputs"),
        ({"outputs": []}, "sensitivity.outputs"),
        ({"outputs": ["failed", "failed"]}, "sensitivity.outputs"),
        ({"resamples": 5}, "sensitivity.resamples"),
        ({"seed": -1}, "sensitivity.seed"),
        ({"bases": 64}, "sensitivity.bases"),
    ],
)
def test_sensitivity_table_errors(sens, key):
    with pytest.raises(ValueError) as err:
        cfg_with(sens)
    assert key in str(err.value).replace("unknown key ", "")


def test_derived_config_is_a_saltelli_sweep():
    cfg = parse_config({"name": "s", "plant": "case1", "sensitivity": {"base": 16},
                        "sweep": {"method": "grid", "vary": {"k1": {"low": 0.2, "high": 2.0,
                                                                    "count": 3}}}})  # fmt: skip
    d = sensitivity_config(cfg)
    assert d.sweep.method == "saltelli" and d.sweep.samples == 16 * 3
    assert d.sweep.vary["k1"] == Range(0.2, 2.0)  # the grid axis as its range
    with pytest.raises(ValueError, match=r"sweep\.vary"):
        sensitivity_config(parse_config({"name": "s", "plant": "case1"}))


# ---------------------------------------------------------------- Case 1, end to end

CASE1 = {
    "name": "sens",
    "plant": "case1",
    "simulation": {"t_final": 1.0, "dt": 2e-3, "settle_time": 0.5, "audit": 0},
    "sweep": {"samples": 8, "chunk_size": 80, "vary": {"k1": {"low": 0.2, "high": 2.0},
                                         "tau1": {"low": 0.01, "high": 0.3, "scale": "log"},
                                         "x1_0": {"low": -0.7, "high": 0.7}}},
}  # fmt: skip


def _case1(base: int, tmp_path) -> pd.DataFrame:
    raw = {**CASE1, "sensitivity": {"base": base, "resamples": 200}}
    res = sensitivity(parse_config(raw), tmp_path / f"n{base}", quiet=True)
    for name in ("sensitivity.parquet", "sensitivity.md", "sensitivity.png"):
        assert (res.out / name).is_file()
    rows = pd.read_parquet(res.out / "samples")
    assert len(rows) == base * 5
    assert (rows["status"] != "ok").any() and (rows["status"] == "ok").any()
    return res.indices.set_index(["output", "parameter"])


@pytest.mark.slow
def test_case1_indices_stable_when_the_base_count_doubles(tmp_path):
    """Stable: every S1 and ST at N = 128 lies within the two 95 % half-widths of N = 64
    (the intervals overlap), and each output's most influential parameter is the same."""
    small, large = _case1(64, tmp_path), _case1(128, tmp_path)
    assert np.isfinite(large[["S1", "ST", "S1_conf", "ST_conf"]].to_numpy()).all()
    for idx in ("S1", "ST"):
        gap = (large[idx] - small[idx]).abs()
        room = large[f"{idx}_conf"] + small[f"{idx}_conf"]
        assert (gap <= room).all(), pd.concat([gap, room], axis=1)[gap > room]
    top_small = small["ST"].groupby("output").idxmax()
    top_large = large["ST"].groupby("output").idxmax()
    assert (top_small == top_large).all()
    # The initial error decides failure in this box (docs/studies/sensitivity.md):
    # x1_0 leads the failure indicator.
    assert top_large["failed"] == ("failed", "x1_0")


@pytest.mark.slow
def test_sensitivity_command_line(tmp_path, capsys):
    import tomllib

    from iblf_jax.config import to_toml

    path = tmp_path / "s.toml"
    path.write_text(to_toml(parse_config({**CASE1, "sensitivity": {"base": 64}})))
    out = tmp_path / "cli"
    assert cli.main(["sensitivity", str(path), "--out", str(out), "--quiet"]) == 0
    assert "sensitivity.md" in capsys.readouterr().out
    saved = parse_config(tomllib.loads((out / "config.toml").read_text()))
    assert saved.sweep.method == "saltelli" and saved.sweep.samples == 64 * 5
    again = analyse(out)  # the analysis alone, from the folder's rows
    assert again.markdown == (out / "sensitivity.md").read_text()
    assert cli.main(["sensitivity", str(path), "--out", str(out), "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli.main(["sensitivity", str(path), "--out", str(out), "--resume", "--quiet"]) == 0
    (out / "sensitivity.md").write_text("stale")
    assert cli.main(["sensitivity", str(path), "--out", str(out), "--overwrite", "--quiet"]) == 0
    assert (out / "sensitivity.md").read_text() == again.markdown
    # a live owner of the folder: --overwrite and the analysis alone are refused, and
    # nothing is deleted (the analysis' files go only under the lock, with the sweep's)
    from iblf_jax.sweep.store import Store

    other = Store(out)
    other.acquire("hold it for the test")
    try:
        before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
        capsys.readouterr()
        assert cli.main(["sensitivity", str(path), "--out", str(out), "--overwrite"]) == 2
        assert "one writer at a time" in capsys.readouterr().err
        with pytest.raises(ValueError, match="one writer at a time"):
            analyse(out)
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    finally:
        other.release()
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\nplant = "case1"\n[sensitivity]\nbase = 3\n')
    assert cli.main(["sensitivity", str(bad), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sensitivity.base = 3" in err[0]
    assert not (tmp_path / "b").exists()


def _saltelli_jansen(y: np.ndarray, d: int):
    """Saltelli's 2010 first-order and Jansen's total estimators, written out: rows per
    base point `A, AB_1 .. AB_d, B`; variance over the `A` and `B` rows. `y` centred
    over every row first (the first-order estimator is not shift-invariant)."""
    per = y.reshape(-1, d + 2)
    a, ab, b = per[:, 0], per[:, 1:-1], per[:, -1]
    var = np.var(np.r_[a, b])
    s1 = np.mean(b[:, None] * (ab - a[:, None]), axis=0) / var
    st = 0.5 * np.mean((a[:, None] - ab) ** 2, axis=0) / var
    return s1, st


def test_indices_and_their_intervals_are_the_written_out_estimators():
    """The indices equal the estimators written out here, parameter by parameter, and
    each half-width is `z * std` over bootstrap resamples of the base points (an own
    bootstrap with another generator: within 15 %, its sampling error is about 3 %)."""
    from scipy import stats

    vary = {f"x{i}": Range(-PI, PI) for i in (1, 2, 3)}
    rows = design_rows(vary, 1024, seed=4, chunk=5120)
    x1, x2, x3 = (rows[k].to_numpy() for k in vary)
    f = np.sin(x1) + 7.0 * np.sin(x2) ** 2 + 0.1 * x3**4 * np.sin(x1)
    got = sobol_indices(pd.DataFrame({"f": f}), list(vary), resamples=1000, seed=0)
    f = f - f.mean()
    s1, st = _saltelli_jansen(f, 3)
    np.testing.assert_allclose(got["S1"], s1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got["ST"], st, rtol=1e-9, atol=1e-12)
    per = f.reshape(-1, 5)
    rng = np.random.default_rng(12345)
    boot = [_saltelli_jansen(per[rng.integers(0, len(per), len(per))].ravel(), 3)
            for _ in range(1000)]  # fmt: skip
    z = stats.norm.ppf(0.975)
    for k, name in enumerate(("S1", "ST")):
        half = z * np.std([b[k] for b in boot], axis=0, ddof=1)
        np.testing.assert_allclose(got[f"{name}_conf"], half, rtol=0.15)


def test_derived_config_takes_the_sensitivity_seed():
    sweep = {"samples": 8, "seed": 11, "vary": {"k1": {"low": 0.2, "high": 2.0}}}
    raw = {"name": "s", "plant": "case1", "sensitivity": {"base": 16, "seed": 3}, "sweep": sweep}
    assert sensitivity_config(parse_config(raw)).sweep.seed == 3
