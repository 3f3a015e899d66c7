"""Importing the package changes nothing in the process; `setup()` is what changes it.

Each check runs in a fresh interpreter (the test process itself is set up by conftest).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PROBE = r"""
import json, os, signal, sys
{pre}
before = {
    "env": dict(os.environ),
    "sigint": repr(signal.getsignal(signal.SIGINT)),
    "sigterm": repr(signal.getsignal(signal.SIGTERM)),
    "umask": os.umask(0o027),
}
os.umask(before["umask"])
import matplotlib
backend = matplotlib.rcParams._get_backend_or_none()
{imports}
after = {
    "env": dict(os.environ),
    "sigint": repr(signal.getsignal(signal.SIGINT)),
    "sigterm": repr(signal.getsignal(signal.SIGTERM)),
    "umask": os.umask(0o027),
}
jax_imported = "jax" in sys.modules
import jax
print(json.dumps({
    "same_env": before["env"] == after["env"],
    "same_sigint": before["sigint"] == after["sigint"],
    "same_sigterm": before["sigterm"] == after["sigterm"],
    "same_umask": before["umask"] == after["umask"],
    "x64": bool(jax.config.jax_enable_x64),
    "jax_was_imported": jax_imported,
    "backend_same": matplotlib.rcParams._get_backend_or_none() == backend,
    "pyplot": "matplotlib.pyplot" in sys.modules,
}))
"""


def probe(imports: str, pre: str = "") -> dict:
    code = PROBE.replace("{imports}", imports).replace("{pre}", pre)
    env = {"PATH": "/usr/bin:/bin", "HOME": "/tmp", "MPLBACKEND": "", "IBLF_CACHE_DIR": "off"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, timeout=300, check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_package_imports_nothing_heavy_and_changes_nothing():
    got = probe("import iblf_jax")
    assert got == {"same_env": True, "same_sigint": True, "same_sigterm": True,
                   "same_umask": True, "x64": False, "jax_was_imported": False,
                   "backend_same": True, "pyplot": False}  # fmt: skip


def test_importing_its_modules_changes_nothing_beyond_what_jax_itself_does():
    imports = (
        "import iblf_jax, iblf_jax.cli, iblf_jax.config, iblf_jax.sweep.runner,"
        " iblf_jax.sweep.figures, iblf_jax.report, iblf_jax.search.run,"
        " iblf_jax.sensitivity.report, iblf_jax.files\n"
        "from iblf_jax import CASE1, Spec, simulate"
    )
    got = probe(imports, pre="import jax")  # JAX sets TF_CPP_MIN_LOG_LEVEL on import
    assert got == {"same_env": True, "same_sigint": True, "same_sigterm": True,
                   "same_umask": True, "x64": False, "jax_was_imported": True,
                   "backend_same": True, "pyplot": False}  # fmt: skip


def test_setup_is_what_turns_on_float64_and_the_cpu_devices():
    got = probe("import iblf_jax\niblf_jax.setup()")
    assert got["x64"] is True and got["same_env"] is False  # XLA_FLAGS asks for devices


@pytest.mark.slow
def test_a_float64_run_without_x64_is_refused_in_one_line():
    code = (
        "import iblf_jax as ib\n"
        "spec = ib.Spec.from_times(ib.CASE1, 0.01, 1e-3, 0.0, dtype='float64')\n"
        "try:\n"
        "    ib.simulate(ib.as_params(ib.default_params(ib.CASE1), spec), spec)\n"
        "except ValueError as err:\n"
        "    print('REFUSED', err)\n"
        "spec32 = ib.Spec.from_times(ib.CASE1, 0.01, 1e-3, 0.0, dtype='float32')\n"
        "cols = ib.simulate(ib.as_params(ib.default_params(ib.CASE1), spec32), spec32)\n"
        "print('F32', cols['z1_max'].dtype)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, check=True).stdout  # fmt: skip
    refused = [line for line in out.splitlines() if line.startswith("REFUSED")]
    assert refused and "iblf_jax.setup()" in refused[0] and "float64" in refused[0]
    assert "F32 float32" in out
