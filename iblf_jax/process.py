"""Process settings, made only when a caller asks: importing `iblf_jax` changes nothing.

A library leaves the process to its caller (as diffrax does). The `iblf` command
(`cli.main`), a Dask worker running a chunk (`sweep/chunks.execute`), the test suite
(`tests/conftest.py`) and the scripts under `benchmarks/` and `experiments/` call
`setup()` first; a notebook that wants the same calls it before its first JAX
computation:

    import iblf_jax
    iblf_jax.setup()          # one XLA CPU device per core, float64 available

- **CPU devices.** On a CPU, XLA runs one computation on one core. Unless `XLA_FLAGS`
  already says otherwise (or `IBLF_CPU_DEVICES` is set), `setup` asks XLA for one CPU
  device per core, so a sweep can shard its batch across all cores. It only takes effect
  before JAX starts its backends (the first computation); it has no effect on GPUs. Rows
  do not depend on the device count (docs/design.md, "Result folders": batches).
- **float64.** `setup` turns on `jax_enable_x64`; every array the package builds is cast
  to the dtype of its config, so float32 runs stay float32. Without it a float64 run is
  refused (`require_x64`) with a line that says how to turn it on.
- **Compilation cache.** `setup` points JAX's persistent compilation cache at the user's
  cache folder (`iblf_jax/cache.py`: `~/.cache/iblf-jax/`, `IBLF_CACHE_DIR=off` turns it
  off), so a second run of the same program reads its executable instead of compiling.

The interrupt handler of the `iblf` command is the command's own (`cli.main`).
"""

from __future__ import annotations

import os
import warnings

from iblf_jax.errors import IblfError

DEVICES_FLAG = "xla_force_host_platform_device_count"


def cpu_device_flags(environ=os.environ) -> str | None:
    """The `XLA_FLAGS` value that asks for one CPU device per core (or
    `IBLF_CPU_DEVICES`), or None when the user's own setting already decides."""
    flags = environ.get("XLA_FLAGS", "")
    wanted = environ.get("IBLF_CPU_DEVICES")
    if wanted is None and DEVICES_FLAG in flags:
        return None  # the user's own setting wins
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    count = wanted or str(cores or 1)
    return f"{flags} --{DEVICES_FLAG}={count}".strip()


def setup(*, x64: bool = True, cpu_devices: bool = True, compilation_cache: bool = True) -> None:
    """Set up this process for iblf-jax: one XLA CPU device per core, float64 on, the
    user's persistent compilation cache (a folder that cannot be trusted: a warning, and
    no cache).

    Idempotent. Call it before the first JAX computation (the device count is read when
    JAX starts its backends).
    """
    if cpu_devices and (flags := cpu_device_flags()) is not None:
        os.environ["XLA_FLAGS"] = flags
    if x64:
        import jax

        jax.config.update("jax_enable_x64", True)
    if compilation_cache:
        from iblf_jax.cache import use_compilation_cache

        if problem := use_compilation_cache():
            warnings.warn(problem, stacklevel=2)


def require_x64(dtype: str) -> None:
    """Refuse a float64 run while JAX's 64-bit mode is off (arrays would silently be
    float32)."""
    if dtype != "float64":
        return
    import jax

    if not jax.config.jax_enable_x64:
        raise IblfError(
            "simulation.dtype = 'float64' needs JAX's 64-bit mode, which is off in this "
            "process: call iblf_jax.setup() (or jax.config.update('jax_enable_x64', True)) "
            "before the first JAX computation, or use simulation.dtype = 'float32'"
        )
