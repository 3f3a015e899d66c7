"""A long run is estimated, and asked about or refused, before anything is written."""

from __future__ import annotations

import math

import pytest

from iblf_jax import cli, estimate
from iblf_jax.config import parse_config, to_toml
from iblf_jax.sensitivity.study import sensitivity_config

SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64", "audit": 0}


def raw(samples=8, **extra):
    return {"name": "est", "plant": "case1", "simulation": SIM,
            "sweep": {"samples": samples, "method": "sobol", "seed": 0, "chunk_size": 8,
                      "vary": {"k1": {"low": 0.5, "high": 2.0}}}, **extra}  # fmt: skip


def test_the_estimate_counts_every_sample_step():
    cfg = parse_config(raw(samples=1000))
    est = estimate.sweep(cfg)
    assert est.sample_steps == 1000 * 250
    assert math.isclose(est.seconds, 2.5e5 / (estimate.CPU_RATE["float64"] * 2), rel_tol=0.6)
    sens = parse_config(raw(sensitivity={"base": 64}))
    assert estimate.sweep(sensitivity_config(sens)).sample_steps == 64 * 3 * 250
    search = parse_config(raw(search={"objective": "robustness", "budget": 50, "trials": 3,
                                      "sobol_starts": 8, "starts": 2,
                                      "methods": ["random", "gradient"]}))  # fmt: skip
    est = estimate.search(search)
    assert est.sample_steps == 50 * 3 * 2 * 250
    plain = estimate.of_sample_steps(50 * 3 * 2 * 250, "float64")
    assert est.seconds > plain.seconds  # the gradient's steps cost more


@pytest.mark.parametrize(("settings", "sims"), [
    ({"estimator": "montecarlo", "samples": 10**8}, 10**8),
    ({"estimator": "subset", "per_level": 500, "p0": 0.2, "max_levels": 6}, 500 + 5 * 400),
    ({"estimator": "subset-is", "per_level": 1000, "final_samples": 3000},
     1000 + 15 * 900 + 3000),
    ({"estimator": "ce", "per_level": 500, "max_levels": 4, "final_samples": 700},
     4 * 500 + 700),
])  # fmt: skip
def test_a_probability_run_is_estimated_at_its_most_simulations(settings, sims):
    """Every level run and every chain step moved (subset: `(1 - p0) N` new samples a
    level after the first), counted by hand; 10^8 Monte Carlo samples of 40 s are days."""
    cfg = parse_config(raw(probability=settings))
    est = estimate.probability(cfg)
    assert est.sample_steps == sims * 250
    assert f"at most {sims} simulations" in est.basis
    if settings["estimator"] == "montecarlo":
        long = parse_config(raw(probability=settings, simulation={**SIM, "t_final": 40.0}))
        assert estimate.probability(long).seconds > 100 * 3600


@pytest.mark.parametrize(("settings", "text"), [
    ({"estimator": "montecarlo", "samples": 1}, "at most 1 simulations: 1 sample;"),
    ({"estimator": "subset", "per_level": 20, "p0": 0.5, "max_levels": 3},
     "at most 40 simulations: 20 at the first level and 10 at each of 2 more levels;"),
    ({"estimator": "subset-is", "per_level": 20, "max_levels": 1, "final_samples": 20},
     "at most 40 simulations: 20 at the first level, then 20 importance samples;"),
    ({"estimator": "ce", "per_level": 20, "max_levels": 1, "final_samples": 2},
     "at most 22 simulations: 1 level of 20 and 2 for the estimate;"),
])  # fmt: skip
def test_the_estimates_breakdown_adds_up_and_reads_right(settings, text):
    """The words say how the count is made (the parts add up to it), singular for one."""
    assert text in estimate.probability(parse_config(raw(probability=settings))).basis


def test_small_and_close_times_read_right():
    """No "about 0 s, above confirm_above_s = 0 s": small times keep two digits, and an
    estimate that rounds like the limit is shown with the digits that tell them apart."""
    assert [estimate.human(s) for s in (0.0042, 3.44, 42.0, 600.0, 7200.0)] == [
        "0.0042 s", "3.4 s", "42 s", "10 min", "2.0 h"]  # fmt: skip
    with pytest.raises(
        ValueError, match=r"about 0\.0042 s .*above execution\.confirm_above_s = 0 s"
    ):
        estimate.check(estimate.Estimate(0.0042, 1e3, "test"), 0.0, False, "iblf sweep")
    with pytest.raises(ValueError, match=r"about 3601 s .*= 3600 s"):
        estimate.check(estimate.Estimate(3601.0, 1e9, "test"), 3600.0, False, "iblf sweep")


def test_check_refuses_asks_or_goes_on():
    est = estimate.Estimate(7200.0, 1e10, "test")
    with pytest.raises(ValueError, match=r"about 2\.0 h .*--yes"):
        estimate.check(est, 3600.0, False, "iblf sweep")
    assert "about 2.0 h" in estimate.check(est, 3600.0, True, "iblf sweep")
    asked = []
    assert estimate.check(est, 3600.0, False, "iblf sweep", lambda q: asked.append(q) or True)
    assert asked and "[y/N]" in asked[0]
    with pytest.raises(ValueError):
        estimate.check(est, 3600.0, False, "iblf sweep", lambda q: False)
    assert estimate.check(est, 7200.0, False, "iblf sweep") == ""
    assert estimate.check(est, math.inf, False, "iblf sweep") == ""
    assert estimate.check(None, 0.0, False, "iblf sweep") == ""


@pytest.mark.parametrize("command", ["sweep", "sensitivity", "search", "probability"])
def test_a_long_run_is_refused_without_yes_and_leaves_nothing(tmp_path, capsys, command):
    extra = {"search": {"objective": "robustness", "budget": 8, "trials": 1, "batch": 8,
                        "methods": ["random"]}} if command == "search" else {}  # fmt: skip
    path = tmp_path / "c.toml"
    path.write_text(to_toml(parse_config(raw(**extra))))
    out = tmp_path / "o"
    args = [command, str(path), "--out", str(out), "--set", "execution.confirm_above_s=0.0"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "estimated at about" in err and "--yes" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    if command != "sweep":  # the same `--yes` path as a sweep's from here on
        return
    assert cli.main([*args, "--yes", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "estimated at about" in err and "running it" in err
    assert (out / "config.toml").is_file()


def test_a_bad_confirm_setting_is_one_line():
    with pytest.raises(ValueError, match=r"execution\.confirm_above_s = -1"):
        parse_config(raw(execution={"confirm_above_s": -1}))
    assert parse_config(raw(execution={"confirm_above_s": math.inf})).execution.confirm_above_s
