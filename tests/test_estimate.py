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


@pytest.mark.parametrize("command", ["sweep", "sensitivity", "search"])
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
