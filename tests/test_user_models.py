"""Users' own plant and controller named in a config (`"package.module:NAME"`): the
order-3 example (`examples/order3/plant.py`, `examples/order3/controller.py`, its
`examples/order3/sweep.toml`) swept from the command line, the reference really
used (its input-rate limit holds on a recorded run, and with the limit out of reach the
input moves faster), and a one-line error for each way a reference can be wrong; then a
module of users' plants and controllers, one per mistake (a constant named like a gain
or a column, a drift of the wrong shape or dtype, a controller returning the wrong
thing), each refused at load in one line (`iblf_jax/model_checks.py`)."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

import iblf_jax as ib
from iblf_jax.config import load_config, parse_config
from iblf_jax.errors import IblfError

REPO = Path(__file__).resolve().parents[1]
PLANT = "examples.order3.plant:ORDER3"
CONTROLLER = "examples.order3.controller:RateLimited"
T = 0.3  # s: the limit bites within the first 10 ms of the order-3 loop


@pytest.fixture
def on_path(monkeypatch):
    """The repository root on the import path, as the `iblf` command has its folder."""
    monkeypatch.syspath_prepend(str(REPO))


@pytest.mark.slow
def test_a_sweep_of_a_users_plant_and_controller_from_the_command_line(tmp_path, on_path):
    exe = Path(sys.executable).with_name("iblf")
    command = [str(exe)] if exe.exists() else [shutil.which("iblf")]
    config = REPO / "examples/order3/sweep.toml"
    args = ["sweep", str(config), "--out", str(tmp_path / "o3"), "--quiet",
            "--set", f"simulation.t_final={T}", "--set", f"simulation.settle_time={T / 2}",
            "--set", "sweep.samples=4", "--set", "simulation.audit=0"]  # fmt: skip
    done = subprocess.run([*command, *args], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    rows = pd.concat(pd.read_parquet(p) for p in sorted((tmp_path / "o3/samples").glob("*")))
    assert len(rows) == 4 and "du_max" in rows and "margin_x3" in rows
    # the columns beside the parameters are the ones no constant may be named
    from iblf_jax.metrics import metric_names
    from iblf_jax.model_checks import ROW_COLUMNS

    cfg = load_config(tmp_path / "o3/config.toml")
    beside = {*ROW_COLUMNS, *metric_names(cfg.plant_model, CONTROLLER)}
    assert set(rows.columns) == beside | set(cfg.param_names) and not beside & set(cfg.param_names)
    config = (tmp_path / "o3/config.toml").read_text()
    assert f'plant = "{PLANT}"' in config and f'controller = "{CONTROLLER}"' in config
    # the same reference from another folder (and no PYTHONPATH): not importable there,
    # refused in one line, before the output folder is looked at
    args[3] = str(tmp_path / "elsewhere")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([*command, *args], cwd=tmp_path, env=env, capture_output=True,
                          text=True)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"iblf sweep: error: plant = '{PLANT}': cannot import module 'examples.order3.plant' "
        "(ModuleNotFoundError: No module named 'examples'); it must be installed, on "
        "PYTHONPATH or in the current folder"
    ]
    assert not (tmp_path / "elsewhere").exists()


def _recorded(controller: str, **overrides):
    from examples.order3.plant import ORDER3

    spec = ib.Spec.from_times(ORDER3, T, 1e-3, T / 2, controller=controller)
    values = {**ib.default_params(ORDER3, controller), **overrides}
    cols, rec = ib.compiled_simulate(spec, 1)(ib.as_params(values, spec))
    return jax.device_get(cols), jax.tree.map(np.asarray, rec)


def test_the_referenced_controller_is_the_one_that_runs(on_path):
    """Every RK4 step is a weighted mean of four clipped rates, so on a run recorded at
    every step `|u_{k+1} - u_k| <= dt du_max`; with the limit out of reach the input
    moves ten times faster there (one compile for both)."""
    limit = 2.0
    _, limited = _recorded(CONTROLLER, du_max=limit)
    _, free = _recorded(CONTROLLER, du_max=1e9)
    assert np.abs(np.diff(limited.state.u)).max() <= 1e-3 * limit * (1 + 1e-9)
    assert np.abs(np.diff(free.state.u)).max() > 1e-3 * limit * 10  # the limit bites


def _raw(plant=PLANT, controller=CONTROLLER):
    sim = {"t_final": 1.0, "settle_time": 0.5, "controller": controller}
    return {"name": "u", "plant": plant, "simulation": sim}


@pytest.mark.parametrize(
    ("plant", "controller", "message"),
    [
        ("no_such_module_xyz:P", "iblf", r"^plant = 'no_such_module_xyz:P': cannot import "
         r"module 'no_such_module_xyz' \(ModuleNotFoundError: "),
        ("examples.order3.plant:NOPE", "iblf",
         r"^plant = 'examples.order3.plant:NOPE': module 'examples.order3.plant' has no 'NOPE'$"),
        ("examples.order3.plant:drift", "iblf",
         r"^plant = 'examples.order3.plant:drift' is a function, not an iblf_jax.Plant$"),
        ("examples.order3.plant:ORDER3:x", "iblf",
         r"^plant = 'examples.order3.plant:ORDER3:x': a reference is written "
         r"'package.module:NAME'$"),
        ("examples.order3.plant", "iblf", r"^plant = 'examples.order3.plant' is not a known"),
        (PLANT, PLANT, r"^simulation.controller = 'examples.order3.plant:ORDER3' lacks CHECKED, "
         r"ERROR_BOUNDED, control_law, plant_input, end_of_step_input, error_margins, "
         r"extra_param_names, extra_defaults of the Controller interface"),
        (PLANT, "examples.order3.controller:Nope",
         r"^simulation.controller = 'examples.order3.controller:Nope': module "
         r"'examples.order3.controller' has no 'Nope'$"),
    ],
)  # fmt: skip
def test_a_wrong_reference_is_one_line_naming_the_key(on_path, plant, controller, message):
    with pytest.raises(IblfError, match=message) as err:
        parse_config(_raw(plant, controller))
    assert "\n" not in str(err.value)


def test_a_reference_loads_the_objects_it_names(on_path):
    from examples.order3.controller import RateLimited
    from examples.order3.plant import ORDER3

    cfg = parse_config(_raw())
    assert cfg.plant_model is ORDER3 and cfg.spec().law is RateLimited
    assert "du_max" in cfg.param_names and cfg.params["du_max"] == 1e3


# ------------------------------------------------- plants and controllers checked at load

# One user module with a plant or controller for each mistake: order 2, Case 1's networks.
HOSTILE = """
import jax.numpy as jnp
import numpy as np

from iblf_jax import Plant
from iblf_jax.controllers import iblf
from iblf_jax.plants import CASE1


def drift(x, p):
    return jnp.stack([p["a"] * x[0] ** 2, p["a"] * x[0] * x[1]])


def plant(constants=(("a", 1.0),), drift=drift, input_gain=lambda p: 1, **kw):  # an int b
    return Plant(name="hostile", order=2, drift=drift, input_gain=input_gain,
                 networks=CASE1.networks, constants=constants, **kw)


OK = plant()
GAIN = plant((("a", 1.0), ("k1", 7.0)))
STATUS = plant((("a", 1.0), ("status", 1.0)))
METRIC = plant((("a", 1.0), ("z1_max", 1.0)))
SAMPLE_ID = plant((("a", 1.0), ("sample_id", 1.0)))
COMMAND = plant((("a", 1.0), ("command", 1.0)))
STATIC = plant((("a", 1.0), ("dt", 1.0)))
TWICE = plant((("a", 1.0), ("a", 2.0)))
NAN = plant((("a", float("nan")),))
INF = plant((("a", float("inf")),))
TEXT = plant((("a", "1.0"),))
TRUE = plant((("a", True),))
SPACE = plant((("a", 1.0), ("a b", 1.0)))
AS_DICT = plant({"a": 1.0})
DEFAULT_CONSTANT = plant(defaults=(("a", 3.0),))
POSITIVE_UNKNOWN = plant(positive_constants=("M",))
SCALAR_DRIFT = plant(drift=lambda x, p: p["a"] * x[0])
LIST_DRIFT = plant(drift=lambda x, p: [p["a"] * x[0], x[0] * x[1]])
COLUMN_DRIFT = plant(drift=lambda x, p: drift(x, p)[:, None])
VECTOR_GAIN = plant(input_gain=lambda p: jnp.ones(2))
ONE_ARGUMENT = plant(drift=lambda x: x)
UNKNOWN_NAME = plant(drift=lambda x, p: p["nope"] * x)
COMPLEX = plant(drift=lambda x, p: drift(x, p) * (1 + 0j))
INTEGER = plant(drift=lambda x, p: drift(x, p).astype(int))
FLOAT64 = plant(drift=lambda x, p: drift(x, p) * np.float64(2.0))
OFF_BY_ONE = plant(drift=lambda x, p: jnp.stack([p["a"] * x[1], x[0] * x[1]]))


class Law:
    CHECKED = iblf.CHECKED
    ERROR_BOUNDED = iblf.ERROR_BOUNDED
    control_law = staticmethod(iblf.control_law)
    plant_input = staticmethod(iblf.plant_input)
    end_of_step_input = staticmethod(iblf.end_of_step_input)
    error_margins = staticmethod(iblf.error_margins)
    extra_param_names = staticmethod(iblf.extra_param_names)
    extra_defaults = staticmethod(iblf.extra_defaults)


class OwnK1(Law):
    extra_param_names = staticmethod(lambda n: ("k1",))
    extra_defaults = staticmethod(lambda values, n: {"k1": 1.0})


class OwnStatus(Law):
    extra_param_names = staticmethod(lambda n: ("status",))
    extra_defaults = staticmethod(lambda values, n: {"status": 1.0})


class OwnQ(Law):
    extra_param_names = staticmethod(lambda n: ("q",))
    extra_defaults = staticmethod(lambda values, n: {"q": 1.0})


Q = plant((("a", 1.0), ("q", 1.0)))


class OwnNan(Law):
    extra_param_names = staticmethod(lambda n: ("q",))
    extra_defaults = staticmethod(lambda values, n: {"q": float("nan")})


class VectorInput(Law):
    plant_input = staticmethod(lambda u, p: jnp.stack([u, u]))


class VectorRate(Law):
    @staticmethod
    def control_law(x, v, alpha_d, yd, yd_dot, fhat, p, *, init=False):
        law = iblf.control_law(x, v, alpha_d, yd, yd_dot, fhat, p, init=init)
        return law._replace(v_dot=jnp.stack([law.v_dot, law.v_dot]))


class Tuple(Law):
    control_law = staticmethod(lambda x, v, alpha_d, yd, yd_dot, fhat, p, *, init=False: (x, v))


class NoInit(Law):
    control_law = staticmethod(lambda x, v, alpha_d, yd, yd_dot, fhat, p: None)


class Letters(Law):
    CHECKED = "xu"


class Bounded(Law):  # claims bounds on the errors, returns one margin
    ERROR_BOUNDED = True
    error_margins = staticmethod(lambda t, state, p: jnp.zeros(1))


class Unbounded(Law):  # claims no bounds on the errors, returns margins (never checked)
    error_margins = staticmethod(lambda t, state, p: jnp.full(3, -1.0))
"""


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    """`hostile_models` (the module above) importable from a folder of its own."""
    folder = tmp_path_factory.mktemp("user")
    (folder / "hostile_models.py").write_text(HOSTILE)
    sys.path.insert(0, str(folder))
    yield folder
    sys.path.remove(str(folder))
    sys.modules.pop("hostile_models", None)


def _load(plant: str, controller: str = "iblf", dtype: str = "float64"):
    sim = {"t_final": 1.0, "settle_time": 0.5, "controller": controller, "dtype": dtype}
    return parse_config({"name": "u", "plant": f"hostile_models:{plant}", "simulation": sim})


@pytest.mark.parametrize(
    ("plant", "message"),
    [
        ("GAIN", "constant 'k1' is also the controller parameter k1; rename the constant"),
        ("STATUS", "constant 'status' is also a column of every result row"),
        ("METRIC", "constant 'z1_max' is also a metric column of the result rows"),
        ("SAMPLE_ID", "constant 'sample_id' is also a column of every result row"),
        ("COMMAND", "constant 'command' is also a column of the probability's failures.parquet"),
        ("STATIC", "constant 'dt' is also a static setting, which [params] and [sweep.vary] "
         "refuse"),
        ("TWICE", "constant 'a' is given twice"),
        ("NAN", "constant a = nan; needed: a finite real number"),
        ("INF", "constant a = inf; needed: a finite real number"),
        ("TEXT", "constant a = '1.0'; needed: a finite real number"),
        ("TRUE", "constant a = True; needed: a finite real number"),
        ("SPACE", "constant name 'a b' must be an identifier"),
        ("AS_DICT", "constants = {'a': 1.0}; needed: a tuple of (name, value) pairs"),
        ("DEFAULT_CONSTANT", "defaults gives 'a', a constant: its nominal value is the one in "
         "constants"),
        ("POSITIVE_UNKNOWN", "positive_constants names 'M', not one of its constants ['a']"),
    ],
)  # fmt: skip
def test_a_constant_clashing_or_not_a_finite_number_is_refused_at_load(hostile, plant, message):
    """Today a constant `k1` replaces the gain, `status` or `z1_max` vanishes from the rows,
    a constant given twice crashes at trace time, NaN and '1.0' run: each is one line."""
    with pytest.raises(IblfError) as err:
        _load(plant)
    assert str(err.value).startswith(f"plant 'hostile': {message}"), str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("plant", "dtype", "message"),
    [
        ("SCALAR_DRIFT", "float64", "drift(x, p) with x of shape (2,) returned shape (); needed: "
         "shape (2,)"),
        ("COLUMN_DRIFT", "float64", "drift(x, p) with x of shape (2,) returned shape (2, 1); "
         "needed: shape (2,)"),
        ("LIST_DRIFT", "float64", "drift(x, p) with x of shape (2,) returned a list; needed: an "
         "array of shape (2,)"),
        ("VECTOR_GAIN", "float64", "input_gain(p) returned shape (2,); needed: shape ()"),
        ("ONE_ARGUMENT", "float64", "drift(x, p) raised TypeError: "),
        ("UNKNOWN_NAME", "float64", "drift(x, p) raised KeyError: 'nope'"),
        ("COMPLEX", "float64", "drift(x, p) with x of shape (2,) returned dtype complex128; "
         "needed: a real floating dtype"),
        ("INTEGER", "float64", "drift(x, p) with x of shape (2,) returned dtype int64; needed: "
         "a real floating dtype"),
        ("FLOAT64", "float32", "drift(x, p) with x of shape (2,) returned dtype float64 in a "
         "float32 run; needed: float32"),
        ("OFF_BY_ONE", "float64", "drift's f_1 depends on x_2 "),
    ],
)  # fmt: skip
def test_a_plant_function_of_the_wrong_shape_is_refused_at_load(hostile, plant, dtype, message):
    """Today each crashes inside the JIT with a traceback (the off-by-one index runs)."""
    with pytest.raises(IblfError) as err:
        _load(plant, dtype=dtype)
    assert str(err.value).startswith(f"plant 'hostile': {message}"), str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("controller", "message"),
    [
        ("OwnK1", "its parameter 'k1' (extra_param_names) is also the controller parameter k1"),
        ("OwnStatus", "its parameter 'status' (extra_param_names) is also a column of every "
         "result row"),
        ("OwnNan", "extra_defaults gives q = nan; needed: a finite number"),
        ("VectorInput", "plant_input(u, p) returned shape (2,); needed: shape ()"),
        ("VectorRate", "control_law(x, v, alpha_d, yd, yd_dot, fhat, p, init=True) .v_dot "
         "returned shape (2,); needed: shape ()"),
        ("Tuple", "control_law(x, v, alpha_d, yd, yd_dot, fhat, p, init=True) returned a tuple "
         "without .steps.z; needed: a controllers.base.Law"),
        ("NoInit", "control_law(x, v, alpha_d, yd, yd_dot, fhat, p, init=True) raised "
         "TypeError: "),
        ("Letters", "CHECKED = 'xu'; needed: a tuple of some of ['x', 'u', 'alpha_d']"),
        ("Bounded", "error_margins(t, state, p) returned shape (1,); needed: shape (3,)"),
        ("Unbounded", "ERROR_BOUNDED = False, but error_margins(t, state, p) returned shape "
         "(3,); needed: an empty array, or ERROR_BOUNDED = True"),
    ],
)  # fmt: skip
def test_a_controller_returning_the_wrong_thing_is_refused_at_load(hostile, controller, message):
    ref = f"hostile_models:{controller}"
    with pytest.raises(IblfError) as err:
        _load("OK", ref)
    assert str(err.value).startswith(f"simulation.controller = {ref!r}: {message}"), str(err.value)
    assert "\n" not in str(err.value)


def test_a_constant_named_like_the_controllers_own_parameter_is_refused(hostile):
    with pytest.raises(
        IblfError,
        match=r"^plant 'hostile': constant 'q' is also a parameter of "
        r"simulation.controller = 'hostile_models:OwnQ'; rename the constant$",
    ):
        _load("Q", "hostile_models:OwnQ")
    assert _load("Q").params["q"] == 1.0  # with the IBLF law, `q` is free


def test_a_users_plant_and_controller_that_fit_load(hostile):
    """The checks refuse nothing right: the plant above with the IBLF law as a user's."""
    cfg = _load("OK", "hostile_models:Law")
    assert cfg.params["a"] == 1.0 and len(set(cfg.param_names)) == len(cfg.param_names)


@pytest.mark.parametrize("controller", ["iblf", "blf", "quadratic"])
@pytest.mark.parametrize("plant", ["case1", "manipulator"])
def test_the_built_in_models_pass_the_checks_they_skip_at_load(plant, controller):
    from iblf_jax.config import _RESERVED
    from iblf_jax.model_checks import _check_functions, check_names

    check_names(ib.get_plant(plant), controller, _RESERVED)
    _check_functions(ib.get_plant(plant), controller, "float64")


def test_the_checked_columns_are_the_tables_columns():
    """The columns `model_checks` keeps free of parameter names are the ones the worst-case
    table and failures.parquet write beside the parameters (a sweep's rows: the command-
    line sweep above)."""
    from types import SimpleNamespace

    from iblf_jax import model_checks as mc
    from iblf_jax.probability.run import failures_table
    from iblf_jax.sweep.summary import WorstCases

    rows = pd.DataFrame({"sample_id": [0, 1], "status": ["ok", "ok"], "fail_var": ["", ""],
                         "z1_max": [0.1, 0.2], "a": [1.0, 2.0]})  # fmt: skip
    worst = WorstCases(("z1_max",), ("a",)).add(rows).table()
    assert set(worst.columns) - {"a"} == {*mc.WORST_COLUMNS, "sample_id", "status", "fail_var"}
    box = SimpleNamespace(dim=1, names=("a",))
    lim = SimpleNamespace(ev=SimpleNamespace(box=box, params_of=lambda w: [{"a": 0.5}]),
                          to_box=lambda w: w)  # fmt: skip
    result = SimpleNamespace(failures=np.zeros((1, 1)), failure_values=[0.0])
    fails = failures_table(result, lim, Path("p"))
    assert set(fails.columns) - {"a"} == set(mc.FAILURE_COLUMNS)


def test_a_built_in_plant_name_cannot_be_registered(hostile):
    from hostile_models import OK

    from iblf_jax.plants import register

    with pytest.raises(IblfError, match=r"^register: plant name 'case1' is a built-in plant's"):
        register(dataclasses.replace(OK, name="case1"))
    assert ib.get_plant("case1") is ib.CASE1


def test_a_clashing_constant_or_a_wrong_shape_is_one_line_from_the_command_line(hostile, tmp_path):
    exe = Path(sys.executable).with_name("iblf")
    command = [str(exe)] if exe.exists() else [shutil.which("iblf")]
    env = {**os.environ, "PYTHONPATH": str(hostile)}
    for plant, verb, line in [
        ("GAIN", "sweep", "plant 'hostile': constant 'k1' is also the controller parameter k1; "
         "rename the constant"),
        ("SCALAR_DRIFT", "simulate", "plant 'hostile': drift(x, p) with x of shape (2,) returned "
         "shape (); needed: shape (2,) (f_1..f_2)"),
    ]:  # fmt: skip
        config = tmp_path / f"{plant}.toml"
        config.write_text(
            f'name = "u"\nplant = "hostile_models:{plant}"\n'
            "[sweep]\nsamples = 2\n[sweep.vary]\nk2 = { low = 1.0, high = 2.0 }\n"
        )
        out = tmp_path / plant
        done = subprocess.run([*command, verb, str(config), "--out", str(out)], cwd=tmp_path,
                              env=env, capture_output=True, text=True)  # fmt: skip
        assert done.returncode == 2, done.stderr
        assert done.stderr.strip().splitlines() == [f"iblf {verb}: error: {line}"]
        assert not out.exists()
