"""iblf-jax: IBLF backstepping neural control with state and input constraints.

Importing the package enables float64 in JAX (`jax_enable_x64`): every array the package
builds is cast to the dtype of its config, so float32 runs stay float32.

On a CPU, XLA runs one computation on one core. Unless `XLA_FLAGS` already says otherwise
(or `IBLF_CPU_DEVICES` is set), importing the package before JAX starts asks XLA for one
CPU device per core, so a sweep can shard its batch across all cores. It has no effect
on GPUs, nor once JAX has already started its backends.
"""

import os
import signal
import sys


def _early_interrupt(signum, frame) -> None:  # the `iblf` command only, see below
    os.write(2, b"iblf: interrupted\n")
    os._exit(130)


def _cli_interrupts_exit_quietly() -> None:
    """While the `iblf` command starts (importing JAX takes seconds), Ctrl-C ends it at
    once with exit code 130 and one line, not a traceback; `cli.main` then installs the
    ordinary handler. Library users (`import iblf_jax`) are never affected."""
    argv = getattr(sys, "orig_argv", sys.argv)
    if os.path.basename(sys.argv[0]) != "iblf" and "iblf_jax.cli" not in argv:
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not ignored by a parent
        try:
            signal.signal(signal.SIGINT, _early_interrupt)
        except ValueError:  # not the main thread
            pass


_cli_interrupts_exit_quietly()


def _one_cpu_device_per_core() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = os.environ.get("IBLF_CPU_DEVICES")
    if wanted is None and "xla_force_host_platform_device_count" in flags:
        return  # the user's own setting wins
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    count = wanted or str(cores or 1)
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


_one_cpu_device_per_core()

import jax  # noqa: E402  (after the XLA flags above)

jax.config.update("jax_enable_x64", True)

from iblf_jax.integrate import compiled_simulate, simulate, simulate_recorded  # noqa: E402
from iblf_jax.params import Spec, as_params, default_params, param_names  # noqa: E402
from iblf_jax.plants import CASE1, MANIPULATOR, Plant, get_plant, register  # noqa: E402
from iblf_jax.rbf import RBFNetwork  # noqa: E402

__all__ = [
    "CASE1",
    "MANIPULATOR",
    "Plant",
    "RBFNetwork",
    "Spec",
    "as_params",
    "compiled_simulate",
    "default_params",
    "get_plant",
    "param_names",
    "register",
    "simulate",
    "simulate_recorded",
]
