"""Users' own plant and controller named in a config (`"package.module:NAME"`): the
order-3 example (`examples/order3/plant.py`, `examples/order3/controller.py`, its
`examples/order3/sweep.toml`) swept from the command line, the reference really
used (its input-rate limit holds on a recorded run, and with the limit out of reach the
input moves faster), and a one-line error for each way a reference can be wrong."""

from __future__ import annotations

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
from iblf_jax.config import parse_config
from iblf_jax.errors import IblfError

REPO = Path(__file__).resolve().parents[1]
PLANT = "examples.order3.plant:ORDER3"
CONTROLLER = "examples.order3.controller:RateLimited"
T = 0.3  # s: the limit bites within the first 10 ms of the order-3 loop


@pytest.fixture
def on_path(monkeypatch):
    """The repository root on the import path, as the `iblf` command has its folder."""
    monkeypatch.syspath_prepend(str(REPO))


def test_a_sweep_of_a_users_plant_and_controller_from_the_command_line(tmp_path):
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
