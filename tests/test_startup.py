"""The `iblf` command's start-up: what it imports, and from where.

- `iblf --help`, `iblf sweep --help` and a config of the built-in plants and
  controllers refused anywhere (its top level, a table's key, a parameter, a value, a
  sweep's box, an `[expect]` metric, `--samples`) import neither JAX nor scipy nor
  matplotlib, and neither do `import iblf_jax.config` and loading the shipped configs;
  a user's plant refused in `[params]` imports JAX (its module does) but neither scipy
  nor matplotlib (each checked on `sys.modules` of a fresh interpreter).
- The working folder never shadows a module: a `random.py`, `json.py` or `numpy.py` there
  is never imported by the command; it serves only a config's `"pkg.mod:NAME"` reference
  whose top-level name nothing else on the import path has (`iblf_jax/references.py`).
- Anything a referenced module raises or exits with while it is imported is one line
  naming the reference, exit code 2.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from iblf_jax import cli, references
from iblf_jax.errors import IblfError

BAD = 'name = "bad"\nplant = "case1"\n[params]\nkk1 = 0.4\n'
REPO = Path(__file__).resolve().parents[1]
# A user's plant module: Case 1's plant under another name (its module imports JAX).
OWN_PLANT = """
from dataclasses import replace

import jax.numpy as jnp  # what a user's plant module does

from iblf_jax.plants.case1 import CASE1

PLANT = replace(CASE1, name="own")
"""

# `import iblf_jax.config`, the shipped configs loaded, then each command line in turn
# through `cli.main` (the console script's own path), each with the heavy modules loaded
# so far; `-P` keeps the working folder off the import path, as the
# console script has it.
PROBE = r"""
import json, sys
from iblf_jax import cli
heavy = lambda: sorted(m for m in ("jax", "scipy", "matplotlib") if m in sys.modules)
seen, lines, shipped = {}, json.loads(sys.argv[1]), sys.argv[2:]
import iblf_jax.config
seen["import iblf_jax.config"] = [0, heavy()]
for path in shipped:
    iblf_jax.config.load_config(path)
seen["the shipped configs loaded"] = [0, heavy()]
for name, argv in lines:
    sys.argv = ["iblf", *argv]
    try:
        code = cli.main()
    except SystemExit as done:  # argparse's --help
        code = done.code
    seen[name] = [code, heavy()]
print(json.dumps(seen))
"""


def hostile_folder(folder: Path) -> Path:
    """A working folder whose modules would break any command that imported them."""
    (folder / "random.py").write_text("x = 1\n")  # innocent, but not the standard random
    (folder / "json.py").write_text("raise RuntimeError('the folder json.py was imported')\n")
    (folder / "numpy.py").write_text("raise RuntimeError('the folder numpy.py was imported')\n")
    return folder


def absolute_env() -> dict[str, str]:
    """This process's environment with `PYTHONPATH` made absolute: a developer's
    `PYTHONPATH=.` names the folder the tests started in, not the hostile one a command
    runs in (Python puts a relative entry on the path as it is, read from the cwd)."""
    env = dict(os.environ)
    if env.get("PYTHONPATH"):
        entries = env["PYTHONPATH"].split(os.pathsep)
        env["PYTHONPATH"] = os.pathsep.join(str(Path(e).resolve()) for e in entries if e)
    return env


def iblf_script() -> str:
    exe = Path(sys.executable).with_name("iblf")
    return str(exe) if exe.exists() else shutil.which("iblf")


# A config of the built-in models refused further in, and the line that refuses it.
REFUSED = {
    "a table's key": ('[simulation]\ndtt = 0.1\n', "unknown key simulation.dtt; allowed: "),
    "a parameter": ("[params]\nkk1 = 0.4\n", "params.kk1 is not a parameter of plant 'case1'"),
    "a negative time constant": ("[params]\ntau1 = -0.1\n", "params.tau1 = -0.1: tau1 must be > 0"),
    "an initial state outside": ("[params]\nx1_0 = 0.9\n",
                                 "params.x1_0 = 0.9: the initial state must satisfy |x1_0| < kc1"),
    "another controller's parameter": ("[params]\nkb1 = 0.4\n",
                                       "(it belongs to simulation.controller = 'blf')"),
    "a sweep's box": ("[sweep]\nsamples = 8\n[sweep.vary]\ntau1 = { low = -1.0, high = 1.0 }\n",
                      "sweep.vary.tau1 = -1.0: tau1 must be > 0"),
    "an [expect] metric": ('[sweep]\nsamples = 8\n[sweep.vary]\nk1 = { low = 0.4, high = 0.6 }\n'
                           '[expect]\nm = "margin_q >= 0"\n', "margin_q"),
}  # fmt: skip


def test_help_and_a_refused_config_import_nothing_heavy(tmp_path):
    hostile_folder(tmp_path)
    (tmp_path / "top.toml").write_text('name = "top"\nplant = "case1"\nsweeep = {}\n')
    lines = [("--help", ["--help"]), ("sweep --help", ["sweep", "--help"]),
             ("refused at the top", ["sweep", "top.toml", "--out", "o"])]  # fmt: skip
    for i, (what, (text, _)) in enumerate(REFUSED.items()):
        (tmp_path / f"bad{i}.toml").write_text(f'name = "bad"\nplant = "case1"\n{text}')
        lines.append((what, ["sweep", f"bad{i}.toml", "--out", "o"]))
    smoke = str(REPO / "configs" / "smoke.toml")
    lines.append(("a bad --samples", ["sweep", smoke, "--samples", "0", "--out", "o"]))
    own = 'name = "own"\nplant = "own_plant_mod:PLANT"\n[params]\nkk1 = 0.4\n'
    (tmp_path / "own.toml").write_text(own)
    (tmp_path / "own_plant_mod.py").write_text(OWN_PLANT)
    lines.append(("a user's plant refused in [params]", ["sweep", "own.toml", "--out", "o"]))
    shipped = [str(p) for p in sorted(REPO.glob("configs/*.toml"))]
    assert len(shipped) >= 5
    done = subprocess.run([sys.executable, "-P", "-c", PROBE, json.dumps(lines), *shipped],
                          cwd=tmp_path, env=absolute_env(), capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen == {"--help": [0, []], "sweep --help": [0, []], "refused at the top": [2, []],
                    **{what: [2, []] for what in REFUSED}, "a bad --samples": [2, []],
                    "a user's plant refused in [params]": [2, ["jax"]],
                    "import iblf_jax.config": [0, []],
                    "the shipped configs loaded": [0, []]}  # fmt: skip
    errors = done.stderr.strip().splitlines()
    assert len(errors) == len(lines) - 2  # one line per refused config
    assert errors[0] == (
        "iblf sweep: error: unknown key sweeep; allowed: name, plant, params, simulation, "
        "sweep, sensitivity, execution, search, probability, expect"
    )
    for line, (_, expected) in zip(errors[1:], REFUSED.values(), strict=False):
        assert line.startswith("iblf sweep: error: ") and expected in line, line
    assert errors[2] == (
        "iblf sweep: error: params.kk1 is not a parameter of plant 'case1' with "
        "simulation.controller = 'iblf'; allowed: k1, k2, k3, tau1, tau2, p1, p2, c_theta1, "
        "c_theta2, kc1, kc2, uc, b_hat, x1_0, x2_0, u_0, yd_amp, yd_freq, d_amp, d_freq, "
        "d_phase, a1, a2, a3"
    )
    assert errors[-2] == "iblf sweep: error: --samples = 0: must be an integer >= 1"
    assert errors[-1].startswith("iblf sweep: error: params.kk1 is not a parameter of plant")
    assert not (tmp_path / "o").exists()


def test_modules_in_the_working_folder_are_never_imported(tmp_path):
    """The console script in a folder with `random.py`, `json.py` and `numpy.py` (each of
    which breaks anything that imports it): `--help`, and a config read, checked and
    refused in one line (JAX, numpy and the config machinery imported on the way)."""
    hostile_folder(tmp_path)
    (tmp_path / "bad.toml").write_text(BAD)
    done = subprocess.run([iblf_script(), "--help"], cwd=tmp_path, env=absolute_env(),
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0 and "usage: iblf" in done.stdout, done.stderr
    done = subprocess.run([iblf_script(), "sweep", "bad.toml", "--out", "o", "--quiet"],
                          cwd=tmp_path, env=absolute_env(), capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.startswith("iblf sweep: error: params.kk1 is not a parameter")
    assert len(done.stderr.splitlines()) == 1 and not (tmp_path / "o").exists()


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """A fresh working folder; the modules a test imports from it are forgotten after."""
    monkeypatch.chdir(tmp_path)
    before = set(sys.modules)
    yield tmp_path
    for name in set(sys.modules) - before:
        del sys.modules[name]


def test_a_reference_in_the_working_folder_resolves_without_shadowing(folder):
    (folder / "my_ref_pkg").mkdir()
    (folder / "my_ref_pkg" / "__init__.py").write_text("BASE = 7\n")
    (folder / "my_ref_pkg" / "mod.py").write_text("from my_ref_pkg import BASE\nTHING = BASE + 1\n")
    (folder / "my_ref_ns").mkdir()  # a folder without __init__.py: a namespace package
    (folder / "my_ref_ns" / "mod.py").write_text("THING = 'ns'\n")
    hostile_folder(folder)
    assert str(folder) not in sys.path
    assert references.load("my_ref_pkg.mod:THING", "plant") == 8
    assert references.load("my_ref_ns.mod:THING", "plant") == "ns"
    assert str(folder) not in sys.path  # the folder served the reference, nothing else
    import random

    assert Path(random.__file__).parent != folder
    for name in ("random", "json"):  # the folder's own module of a taken name: refused
        with pytest.raises(IblfError) as err:
            references.load(f"{name}:x", "plant")
        assert str(err.value) == (
            f"plant = '{name}:x': module '{name}' in the current folder ({folder}) has the "
            f"name of another module ({sys.modules[name].__spec__.origin}); rename the one "
            "in the current folder"
        )


@pytest.mark.parametrize(
    ("source", "why"),
    [
        ("import sys\nsys.exit(3)\n", "SystemExit: 3"),
        ("raise SystemExit\n", "SystemExit"),
        ("class Stop(BaseException):\n    pass\nraise Stop('own')\n", "Stop: own"),
        ("raise GeneratorExit\n", "GeneratorExit"),
        ("raise ValueError('bad\\nvalue')\n", "ValueError: bad"),
        ("import no_such_module_of_the_user\n",
         "ModuleNotFoundError: No module named 'no_such_module_of_the_user'"),
    ],
)  # fmt: skip
def test_a_module_that_fails_at_import_is_one_line_and_exit_2(folder, capsys, source, why):
    (folder / "my_failing_plant.py").write_text(source)
    (folder / "c.toml").write_text('name = "u"\nplant = "my_failing_plant:P"\n')
    assert cli.main(["sweep", "c.toml", "--out", "o", "--quiet"]) == 2
    assert capsys.readouterr().err == (
        f"iblf sweep: error: plant = 'my_failing_plant:P': importing module "
        f"'my_failing_plant' failed ({why})\n"
    )
    assert not (folder / "o").exists() and "my_failing_plant" not in sys.modules
