"""Config parsing and validation (docs/design.md §5): every error names its key, good files load.

No JAX runs here: everything is `parse_config` / `load_config` on small dicts and files.
"""

from __future__ import annotations

import copy
import re
import tomllib
from pathlib import Path

import pytest

from iblf_jax.config import (
    Config,
    apply_overrides,
    load_config,
    parse_config,
    parse_override,
    to_toml,
    with_samples,
)
from iblf_jax.designs.vary import Choice, Range
from iblf_jax.errors import IblfError
from iblf_jax.params import default_params, param_names
from iblf_jax.plants import get_plant

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted((REPO / "configs").glob("*.toml"))


def raw(plant: str = "case1", *, params=None, simulation=None, sweep=None, **top) -> dict:
    """A minimal valid raw config dict, with the given tables."""
    out = {"name": "t", "plant": plant, **top}
    if params is not None:
        out["params"] = params
    if simulation is not None:
        out["simulation"] = simulation
    if sweep is not None:
        out["sweep"] = sweep
    return out


def sobol(vary: dict, **kw) -> dict:
    return {"samples": 8, "method": "sobol", "chunk_size": 4, "vary": vary, **kw}


def key(text: str) -> str:
    """A regex that matches `text` literally."""
    return re.escape(text)


# ---------------------------------------------------------------- errors (docs/design.md §5.3)

# (id, raw config, regex the message must match: the key, and the value where sensible)
ERRORS = [
    # unknown keys
    ("top-level", raw(simulaton={"dt": 1e-3}), r"unknown key.*simulaton"),
    ("simulation", raw(simulation={"t_fnal": 1.0}), r"unknown key.*t_fnal"),
    ("sweep", raw(sweep={"samples": 4, "smaples": 4}), r"unknown key.*smaples"),
    ("vary-field", raw(sweep=sobol({"k1": {"low": 0.1, "hi": 1.0}})), r"sweep\.vary\.k1.*'hi'"),
    ("param-typo", raw(params={"kk1": 0.4}), key("params.kk1") + r".*not a parameter"),
    ("vary-typo", raw(sweep=sobol({"kk1": {"low": 0.1, "high": 1.0}})), key("sweep.vary.kk1")),
    ("other-plant-param", raw("manipulator", params={"p1": 10.0}), key("params.p1")),
    (
        "other-plant-vary",
        raw("manipulator", sweep=sobol({"c_theta1": {"low": 0.1, "high": 1.0}})),
        key("sweep.vary.c_theta1"),
    ),
    ("case1-has-no-M", raw(params={"M": 0.5}), key("params.M")),
    ("unknown-plant", raw("case3"), r"plant = 'case3'.*known"),
    ("missing-plant", {"name": "t"}, r"plant.*missing"),
    ("bad-name", raw(name="a/b"), r"name = 'a/b'"),
    ("params-not-table", raw(params=3), r"\[params\].*table"),
    # static settings where a parameter belongs
    ("static-in-params", raw(params={"dt": 1e-3}), key("params.dt") + r".*static"),
    ("static-samples-in-params", raw(params={"samples": 8}), key("params.samples") + ".*static"),
    (
        "static-in-vary",
        raw(sweep=sobol({"dt": {"low": 1e-4, "high": 1e-3}})),
        key("sweep.vary.dt") + r".*static",
    ),
    (
        "static-t_final-in-vary",
        raw(sweep=sobol({"t_final": {"values": [1.0, 2.0]}})),
        key("sweep.vary.t_final") + r".*static",
    ),
    # ranges
    (
        "empty-range",
        raw(sweep=sobol({"k1": {"low": 1.0, "high": 1.0}})),
        key("sweep.vary.k1") + r".*low = 1\.0, high = 1\.0",
    ),
    (
        "inverted-range",
        raw(sweep=sobol({"k1": {"low": 2.0, "high": 1.0}})),
        key("sweep.vary.k1") + r".*low = 2\.0, high = 1\.0",
    ),
    ("empty-values", raw(sweep=sobol({"k1": {"values": []}})), key("sweep.vary.k1.values")),
    ("range-missing-high", raw(sweep=sobol({"k1": {"low": 0.1}})), key("sweep.vary.k1") + ".*high"),
    (
        "values-and-low",
        raw(sweep=sobol({"k1": {"values": [1.0], "low": 0.1}})),
        key("sweep.vary.k1") + ".*values",
    ),
    (
        "log-range-at-zero",
        raw(sweep=sobol({"tau1": {"low": 0.0, "high": 0.1, "scale": "log"}})),
        key("sweep.vary.tau1.low") + r" = 0\.0",
    ),
    (
        "bad-scale",
        raw(sweep=sobol({"k1": {"low": 0.1, "high": 1.0, "scale": "ln"}})),
        key("sweep.vary.k1.scale") + " = 'ln'",
    ),
    # simulation settings
    ("dt-zero", raw(simulation={"dt": 0.0}), key("simulation.dt = 0.0")),
    ("dt-negative", raw(simulation={"dt": -1e-3}), key("simulation.dt = -0.001")),
    ("t_final-zero", raw(simulation={"t_final": 0.0}), key("simulation.t_final = 0.0")),
    ("t_final-negative", raw(simulation={"t_final": -1.0}), key("simulation.t_final = -1.0")),
    (
        "t_final-not-whole-steps",
        raw(simulation={"t_final": 0.5, "dt": 0.3, "settle_time": 0.0, "record_dt": 0.3}),
        key("simulation.t_final = 0.5") + r".*whole number",
    ),
    (
        "t_final-half-step",
        raw(simulation={"t_final": 1.0005, "dt": 1e-3, "settle_time": 0.0}),
        key("simulation.t_final = 1.0005") + r".*whole number",
    ),
    (
        "dt-above-t_final",
        raw(simulation={"t_final": 1.0, "dt": 2.0, "settle_time": 0.0}),
        key("simulation.dt = 2.0"),
    ),
    (
        "settle-after-end",
        raw(simulation={"t_final": 1.0, "settle_time": 2.0}),
        key("simulation.settle_time = 2.0") + r".*t_final",
    ),
    ("settle-negative", raw(simulation={"settle_time": -1.0}), key("simulation.settle_time")),
    (
        "record_dt-below-dt",
        raw(simulation={"record_dt": 1e-4}),
        key("simulation.record_dt = 0.0001") + ".*dt",
    ),
    ("dtype", raw(simulation={"dtype": "float16"}), key("simulation.dtype = 'float16'")),
    ("projection", raw(simulation={"projection": "exact"}), key("simulation.projection = 'exact'")),
    # sweep settings
    (
        "method",
        raw(sweep={"samples": 4, "method": "halton"}),
        key("sweep.method = 'halton'") + ".*sobol",
    ),
    ("sobol-needs-samples", raw(sweep={"method": "sobol"}), key("sweep.samples") + ".*sobol"),
    ("random-needs-samples", raw(sweep={"method": "random"}), key("sweep.samples") + ".*random"),
    ("samples-zero", raw(sweep={"samples": 0}), key("sweep.samples = 0")),
    ("samples-float", raw(sweep={"samples": 2.5}), key("sweep.samples = 2.5")),
    ("samples-string", raw(sweep={"samples": "8"}), key("sweep.samples = '8'")),
    ("chunk-zero", raw(sweep={"samples": 4, "chunk_size": 0}), key("sweep.chunk_size = 0")),
    ("seed-negative", raw(sweep={"samples": 4, "seed": -1}), key("sweep.seed = -1")),
    ("vary-not-table", raw(sweep={"samples": 4, "vary": 3}), r"\[sweep\.vary\].*table"),
    # non-numeric values and bools
    ("param-string", raw(params={"k1": "0.5"}), key("params.k1 = '0.5'") + ".*number"),
    ("param-nan", raw(params={"k1": float("nan")}), key("params.k1 = nan")),
    ("param-inf", raw(params={"uc": float("inf")}), key("params.uc = inf")),
    ("param-list", raw(params={"k1": [0.5]}), key("params.k1 = [0.5]")),
    ("dt-string", raw(simulation={"dt": "1e-3"}), key("simulation.dt = '1e-3'")),
    (
        "vary-low-string",
        raw(sweep=sobol({"k1": {"low": "a", "high": 1.0}})),
        key("sweep.vary.k1.low"),
    ),
    ("param-bool", raw(params={"k1": True}), key("params.k1 = True")),
    ("t_final-bool", raw(simulation={"t_final": True}), key("simulation.t_final = True")),
    ("samples-bool", raw(sweep={"samples": True}), key("sweep.samples = True")),
    ("seed-bool", raw(sweep={"samples": 4, "seed": False}), key("sweep.seed = False")),
    (
        "vary-values-bool",
        raw(sweep=sobol({"k1": {"values": [True, 1.0]}})),
        key("sweep.vary.k1.values[0] = True"),
    ),
    (
        "vary-high-bool",
        raw(sweep=sobol({"k1": {"low": 0.0, "high": True}})),
        key("sweep.vary.k1.high = True"),
    ),
    (
        "vary-count-float",
        raw(sweep={"method": "grid", "vary": {"k1": {"low": 0.1, "high": 1.0, "count": 2.5}}}),
        key("sweep.vary.k1.count = 2.5"),
    ),
]

# Parameters that must be > 0 (docs/design.md §5.3), per plant.
POSITIVE = {
    "case1": ["tau1", "tau2", "p1", "p2", "c_theta1", "c_theta2", "kc1", "kc2", "uc", "b_hat"],
    "manipulator": ["tau1", "tau2", "p2", "c_theta2", "kc1", "kc2", "uc", "b_hat", "M"],
}
# Parameters that must be >= 0: gains and frequencies.
NONNEGATIVE = ["k1", "k2", "k3", "yd_freq", "d_freq"]


@pytest.mark.parametrize(("cfg", "match"), [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS])
def test_config_error_names_the_key(cfg, match):
    with pytest.raises(ValueError, match=match):
        parse_config(cfg)


@pytest.mark.parametrize("value", [0.0, -1.0])
@pytest.mark.parametrize(
    ("plant", "name"), [(plant, name) for plant, names in POSITIVE.items() for name in names]
)
def test_non_positive_parameter_is_an_error(plant, name, value):
    with pytest.raises(ValueError, match=key(f"params.{name} = {value!r}") + r".*> 0"):
        parse_config(raw(plant, params={name: value}))


@pytest.mark.parametrize("name", ["tau1", "c_theta2", "kc1", "uc", "b_hat"])
def test_non_positive_value_in_a_varied_range_is_an_error(name):
    vary = {name: {"low": -0.1, "high": 0.5}}
    with pytest.raises(ValueError, match=key(f"sweep.vary.{name} = -0.1") + r".*> 0"):
        parse_config(raw(sweep=sobol(vary)))
    vary = {name: {"values": [0.5, 0.0]}}
    with pytest.raises(ValueError, match=key(f"sweep.vary.{name} = 0.0") + r".*> 0"):
        parse_config(raw(sweep=sobol(vary)))


@pytest.mark.parametrize("name", NONNEGATIVE)
def test_negative_gain_or_frequency_is_an_error(name):
    with pytest.raises(ValueError, match=key(f"params.{name} = -0.1") + r".*>= 0"):
        parse_config(raw(params={name: -0.1}))
    with pytest.raises(ValueError, match=key(f"sweep.vary.{name} = -0.5")):
        parse_config(raw(sweep=sobol({name: {"low": -0.5, "high": 1.0}})))
    # zero is allowed (a gain may be switched off, a frequency may be 0)
    assert parse_config(raw(params={name: 0.0})).params[name] == 0.0


OUTSIDE = [
    # (plant, params, regex): initial states and yd_amp must satisfy |value| < bound
    ("case1", {"x1_0": 0.8}, key("params.x1_0 = 0.8") + r".*kc1"),
    ("case1", {"x1_0": -0.9}, key("params.x1_0 = -0.9") + r".*kc1"),
    ("case1", {"x1_0": 0.5, "kc1": 0.5}, key("params.x1_0 = 0.5") + r".*kc1 = 0\.5"),
    ("case1", {"x2_0": 2.5}, key("params.x2_0 = 2.5") + r".*kc2"),
    ("case1", {"u_0": 10.0}, key("params.u_0 = 10.0") + r".*uc"),
    ("case1", {"u_0": -12.0}, key("params.u_0 = -12.0") + r".*uc"),
    ("case1", {"yd_amp": 0.8}, key("params.yd_amp = 0.8") + r".*kc1"),
    ("case1", {"yd_amp": -0.85}, key("params.yd_amp = -0.85") + r".*kc1"),
    ("manipulator", {"x1_0": 1.0}, key("params.x1_0 = 1.0") + r".*kc1"),
    ("manipulator", {"u_0": 5.0}, key("params.u_0 = 5.0") + r".*uc"),
    ("manipulator", {"yd_amp": 1.2}, key("params.yd_amp = 1.2") + r".*kc1"),
]


@pytest.mark.parametrize(("plant", "params", "match"), OUTSIDE)
def test_initial_state_or_reference_outside_the_constraints(plant, params, match):
    with pytest.raises(ValueError, match=match):
        parse_config(raw(plant, params=params))


def test_varied_initial_state_reaching_past_a_fixed_bound():
    vary = {"x1_0": {"low": -0.5, "high": 0.85}}
    with pytest.raises(ValueError, match=key("sweep.vary.x1_0 = 0.85") + r".*kc1 = 0\.8"):
        parse_config(raw(sweep=sobol(vary)))
    vary = {"x1_0": {"values": [0.0, -0.8]}}
    with pytest.raises(ValueError, match=key("sweep.vary.x1_0 = -0.8") + r".*kc1"):
        parse_config(raw(sweep=sobol(vary)))
    vary = {"yd_amp": {"low": 0.1, "high": 0.9}}
    with pytest.raises(ValueError, match=key("sweep.vary.yd_amp = 0.9") + r".*kc1"):
        parse_config(raw(sweep=sobol(vary)))
    # the same range is fine once the bound is raised past it
    cfg = parse_config(
        raw(params={"kc1": 0.95}, sweep=sobol({"x1_0": {"low": -0.5, "high": 0.85}}))
    )
    assert cfg.params["kc1"] == 0.95


def test_initial_state_and_its_bound_both_varied_is_allowed():
    """Samples with |x1_0| >= kc1 then fail at t = 0 (docs/design.md §3.4), not the whole config."""
    vary = {"x1_0": {"low": -0.75, "high": 0.75}, "kc1": {"low": 0.55, "high": 1.0}}
    cfg = parse_config(raw(sweep=sobol(vary)))
    assert list(cfg.sweep.vary) == ["x1_0", "kc1"]


def test_invalid_toml_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "t"\nplant = "case1"\n[params\nk1 = 0.5\n')
    with pytest.raises(ValueError, match=key(str(path)) + r".*not valid TOML"):
        load_config(path)


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ValueError, match=key(repr(str(path))) + r".*does not exist"):
        load_config(path)


def test_error_in_a_file_names_the_key(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text('name = "t"\nplant = "case1"\n[params]\nkk1 = 0.4\n')
    with pytest.raises(ValueError, match=key("params.kk1")):
        load_config(path)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["kk1=0.4"], key("params.kk1")),
        (["dt=0.01"], key("params.dt") + ".*static"),
        (["k1=abc"], key("params.k1 = 'abc'")),
        (["simulation.dtype=float16"], key("simulation.dtype = 'float16'")),
        (["simulation.dtt=0.01"], r"unknown key.*dtt"),
        (["sweep.samples=0"], key("sweep.samples = 0")),
        (["solver.dt=0.01"], r"solver\.dt.*simulation, sweep, params"),
        (["k1"], r"'k1'.*NAME=VALUE"),
        (["=0.4"], r"empty NAME"),
        (["sweep.samples=4", "sweep.samples.x=1"], r"sweep\.samples is a value, not a table"),
    ],
)
def test_bad_override_is_an_error(overrides, match):
    with pytest.raises(ValueError, match=match):
        parse_config(raw(), overrides)


def test_with_samples_errors():
    with pytest.raises(ValueError, match=r"--samples.*\[sweep\]"):
        with_samples(parse_config(raw()), 8)
    cfg = parse_config(raw(sweep={"samples": 4}))
    with pytest.raises(ValueError, match=r"--samples = 0"):
        with_samples(cfg, 0)
    assert with_samples(cfg, 8).sweep.samples == 8
    assert cfg.sweep.samples == 4  # the original is unchanged


# Checks done only when the samples are drawn (run_sweep), not when the config is loaded.
LATE = [
    ("grid-range-without-count", {"method": "grid", "vary": {"k1": {"low": 0.1, "high": 1.0}}}),
    (
        "count-under-sobol",
        {"method": "sobol", "samples": 4, "vary": {"k1": {"low": 0.1, "high": 1.0, "count": 3}}},
    ),
    ("grid-samples-mismatch", {"method": "grid", "samples": 5, "vary": {"k1": {"values": [1.0]}}}),
]


@pytest.mark.parametrize("sweep", [s for _, s in LATE], ids=[i for i, _ in LATE])
def test_grid_consistency_is_checked_at_load_time(sweep):
    with pytest.raises(ValueError, match=r"sweep\.(vary\.k1\.count|samples)"):
        parse_config(raw(sweep=sweep))


# ---------------------------------------------------------------- what loads


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    assert set(cfg.params) == set(param_names(get_plant(cfg.plant)))
    cfg.spec()  # the simulation settings make a valid Spec


def test_paper_configs_match_spec_section_2():
    """The shipped paper configs carry the values of docs/design.md §2 (not the code's defaults)."""
    c1 = load_config(REPO / "configs" / "case1_paper.toml")
    expected1 = {
        "a1": 1.0,
        "a2": 1.0,
        "a3": 2.0,
        "b_hat": 1.0,
        "kc1": 0.8,
        "kc2": 2.5,
        "uc": 10.0,
        "x1_0": 0.3,
        "x2_0": 0.2,
        "u_0": 0.0,
        "yd_amp": 0.5,
        "yd_freq": 0.2,
        "tau1": 1 / 15,
        "tau2": 1 / 30,
        "p1": 10.0,
        "p2": 10.0,
        "c_theta1": 0.3,
        "c_theta2": 3.0,
        "k1": 0.5,
        "k2": 2.5,
        "k3": 2.5,
        "d_amp": 0.0,
    }
    assert {k: c1.params[k] for k in expected1} == pytest.approx(expected1, rel=1e-12)
    d1 = load_config(REPO / "configs" / "case1_paper_disturbed.toml")
    assert (d1.params["d_amp"], d1.params["d_freq"]) == (0.2, 0.2)
    c2 = load_config(REPO / "configs" / "case2_paper.toml")
    expected2 = {
        "M": 0.5,
        "m": 1.0,
        "l": 1.0,
        "g": 9.8,
        "kc1": 1.0,
        "kc2": 1.0,
        "uc": 5.0,
        "x1_0": 0.5,
        "x2_0": 0.2,
        "u_0": 0.0,
        "k1": 0.5,
        "k2": 2.5,
        "k3": 2.5,
        "tau1": 1 / 15,
        "tau2": 1 / 45,
        "p2": 20.0,
        "c_theta2": 15.0,
        "b_hat": 2.0,
    }
    assert {k: c2.params[k] for k in expected2} == pytest.approx(expected2, rel=1e-12)
    d2 = load_config(REPO / "configs" / "case2_paper_disturbed.toml")
    assert (d2.params["d_amp"], d2.params["d_freq"]) == (-0.5, 0.2)
    assert c1.simulation.settle_time == 15.0 and c2.simulation.settle_time == 2.0


def test_defaults_fill_unspecified_parameters():
    cfg = parse_config(raw(params={"k1": 0.7}))
    expected = default_params(get_plant("case1"))
    expected["k1"] = 0.7
    assert cfg.params == expected
    assert cfg.sweep is None


def test_overrides_take_effect():
    path = REPO / "configs" / "smoke.toml"
    base = load_config(path)
    cfg = load_config(
        path, ["k1=0.4", "simulation.dtype=float32", "sweep.samples=8", "simulation.dt=2e-3"]
    )
    assert cfg.params["k1"] == 0.4
    assert {k: v for k, v in cfg.params.items() if k != "k1"} == {
        k: v for k, v in base.params.items() if k != "k1"
    }
    assert cfg.simulation.dtype == "float32" and cfg.spec().dtype == "float32"
    assert cfg.simulation.dt == 2e-3 and cfg.spec().n_steps == 1000
    assert cfg.sweep.samples == 8 and base.sweep.samples == 48
    assert cfg.sweep.vary == base.sweep.vary
    # `params.NAME` is the dotted spelling of the same override
    assert parse_config(raw(), ["params.k2=1.5"]).params["k2"] == 1.5
    # an override on a config without [simulation] creates it
    assert parse_config(raw(), ["simulation.t_final=20"]).simulation.t_final == 20.0
    # a key of a table inside a table, checked as the file's own would be
    (name, spec), *_ = base.sweep.vary.items()
    low = parse_config(tomllib.loads(path.read_text()), [f"sweep.vary.{name}.low=0.06"])
    assert low.sweep.vary[name].low == 0.06 and low.sweep.vary[name].high == spec.high
    with pytest.raises(ValueError, match=key(f"sweep.vary.{name}.low = nan")):
        load_config(path, [f"sweep.vary.{name}.low=nan"])


def test_overrides_do_not_mutate_the_raw_dict():
    r = raw(params={"k1": 0.5}, simulation={"dt": 1e-3})
    before = copy.deepcopy(r)
    out = apply_overrides(r, ["k1=0.4", "simulation.dt=2e-3", "sweep.samples=8"])
    assert r == before
    assert out["params"]["k1"] == 0.4 and out["simulation"]["dt"] == 2e-3
    assert out["sweep"] == {"samples": 8}


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["k1=0.4", "k1=0.5"], "--set k1=0.4 and --set k1=0.5: params.k1 given twice"),
        (["k1=0.4", "params.k1=0.5"], "--set k1=0.4 and --set params.k1=0.5: params.k1 given"),
        (["simulation.dt=1e-3", "simulation.dt=2e-3"], "simulation.dt given twice with two"),
        (["name=a", "name=b"], "--set name=a and --set name=b: name given twice"),
    ],
)
def test_one_setting_given_twice_with_two_values_is_refused(items, message):
    with pytest.raises(IblfError, match=re.escape(message)):
        apply_overrides(raw(), items)
    assert apply_overrides(raw(), [items[0], items[0]]) == apply_overrides(raw(), items[:1])


@pytest.mark.parametrize(
    ("item", "expected"),
    [
        ("k1=0.4", ("k1", 0.4)),
        ("simulation.dtype=float32", ("simulation.dtype", "float32")),
        ('simulation.dtype="float32"', ("simulation.dtype", "float32")),
        ("sweep.samples=8", ("sweep.samples", 8)),
        (" d_amp = -0.5 ", ("d_amp", -0.5)),
        ("dt=1e-3", ("dt", 0.001)),
        ("name=__import__('os')", ("name", "__import__('os')")),  # never eval'ed
    ],
)
def test_parse_override(item, expected):
    name, value = parse_override(item)
    assert (name, value) == expected
    assert type(value) is type(expected[1])


def test_negative_amplitudes_are_fine():
    cfg = parse_config(raw("manipulator", params={"d_amp": -0.5, "yd_amp": -0.5, "d_phase": -1.0}))
    assert (cfg.params["d_amp"], cfg.params["yd_amp"], cfg.params["d_phase"]) == (-0.5, -0.5, -1.0)
    vary = {"d_amp": {"low": -0.5, "high": 0.5}, "yd_amp": {"values": [-0.7, 0.7]}}
    assert parse_config(raw(sweep=sobol(vary))).sweep.vary["d_amp"] == Range(-0.5, 0.5)


def test_integer_values_become_floats():
    cfg = parse_config(raw(params={"uc": 8}, simulation={"t_final": 2, "settle_time": 1}))
    assert type(cfg.params["uc"]) is float and cfg.params["uc"] == 8.0
    assert type(cfg.simulation.t_final) is float


ROUNDTRIP = [
    *((p.name, tomllib.loads(p.read_text())) for p in CONFIGS),
    (
        "manipulator-grid",
        raw(
            "manipulator",
            name="grid_x-v1.2",
            params={"M": 0.7, "d_amp": -0.25, "x1_0": 0.1},
            simulation={
                "t_final": 3.0,
                "dt": 5e-4,
                "settle_time": 1.5,
                "dtype": "float32",
                "projection": "pointwise",
                "record_dt": 0.05,
            },
            sweep={
                "method": "grid",
                "seed": 3,
                "chunk_size": 7,
                "vary": {
                    "tau2": {"low": 0.005, "high": 0.2, "scale": "log", "count": 4},
                    "x1_0": {"values": [-0.5, 0.0, 0.1 + 0.2]},
                    "k1": {"low": 0.1, "high": 3.0, "count": 1},
                },
            },
        ),
    ),
    (
        "case1-lhs",
        raw(
            sweep={
                "samples": 33,
                "method": "lhs",
                "seed": 12,
                "vary": {"d_phase": {"low": -3.14159, "high": 3.14159}, "a3": {"values": [1e-20]}},
            }
        ),
    ),
]


@pytest.mark.parametrize("source", [r for _, r in ROUNDTRIP], ids=[i for i, _ in ROUNDTRIP])
def test_to_toml_loads_back_equal(source, tmp_path):
    cfg = parse_config(source)
    text = to_toml(cfg)
    back = parse_config(tomllib.loads(text))
    assert back == cfg
    assert list(back.params) == list(cfg.params)
    if cfg.sweep is not None:
        assert list(back.sweep.vary) == list(cfg.sweep.vary)  # column order matters
        for spec in back.sweep.vary.values():
            assert isinstance(spec, Range | Choice)
    # and through a file, as `iblf sweep` writes DIR/config.toml
    path = tmp_path / "config.toml"
    path.write_text(text)
    assert load_config(path) == cfg
    assert to_toml(load_config(path)) == text


def test_name_with_a_newline_is_rejected_or_round_trips():
    try:
        cfg = parse_config(raw(name="two\nlines"))
    except ValueError:
        return  # rejecting it at load time is fine too
    assert parse_config(tomllib.loads(to_toml(cfg))) == cfg


def test_reference_amplitude_checked_against_the_smallest_varied_kc1():
    """rho_1 needs |yd| < kc1 at every t and nothing checks it at run time: a varied kc1
    must keep every value above |yd_amp| (x1_0, by contrast, fails at t = 0 in its row)."""
    sweep = {"method": "grid", "vary": {"kc1": {"values": [0.4, 0.8]}}}
    with pytest.raises(ValueError, match=r"params\.yd_amp = 0\.5.*smallest kc1.*0\.4"):
        parse_config({"name": "x", "plant": "case1", "sweep": sweep})
    ok = parse_config({"name": "x", "plant": "case1", "params": {"yd_amp": 0.3}, "sweep": sweep})
    assert ok.params["yd_amp"] == 0.3
