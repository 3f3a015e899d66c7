"""The user's persistent compilation cache: a second run of a command compiles nothing.

JAX can keep every executable it compiles in a folder and read it back in the next
process instead of compiling again (its persistent compilation cache). The key is JAX's
own (the program, the compile options and XLA flags, the JAX and jaxlib versions, the
backend and its devices), so a hit is the executable XLA would have built and a run's
rows are bit for bit those of a run without it. The `iblf` command and `iblf_jax.setup()`
turn it on; importing the package does not.

- **Where.** `$IBLF_CACHE_DIR`, else `$XDG_CACHE_HOME/iblf-jax`, else
  `~/.cache/iblf-jax`; `IBLF_CACHE_DIR=off` (or empty) turns it off. A cache the user
  chose for JAX itself (`JAX_COMPILATION_CACHE_DIR`, or `jax_compilation_cache_dir` set
  before `setup()`) is theirs: it is left as it is.
- **Split by machine.** Executables go in a subfolder named after the JAX version, the
  machine and a hash of the host CPU (its model and feature flags, `/proc/cpuinfo`) and
  of `JAX_PLATFORMS`: XLA compiles CPU code for the host's own instruction set, which
  JAX's key does not record, so a home folder shared by a cluster's login and compute
  nodes would otherwise hand one node code built for another.
- **Whole programs.** Its `executables/` subfolder keeps the executable of each
  single recorded run (`iblf simulate`) and sweep batch under a key computed without
  tracing (`iblf_jax/executables.py`), so a second run neither traces nor compiles it.
- **Trusted code.** A cached executable runs as the user: the folder is created private
  (mode 0700), and a folder owned by another user or writable by anyone else (group
  included) is not used: one line says why and the command runs without the cache.
"""

from __future__ import annotations

import hashlib
import os
import platform
import stat
from pathlib import Path

ENV = "IBLF_CACHE_DIR"
OFF = ("", "off")  # values of IBLF_CACHE_DIR that turn the cache off
# Every program is cached, the small ones too: a second run then compiles nothing.
MIN_COMPILE_TIME_S = 0.0
# The lines of /proc/cpuinfo's first processor that decide which code XLA emits.
_CPU_KEYS = ("vendor_id", "cpu family", "model", "model name", "flags", "Features",
             "CPU implementer", "CPU architecture", "CPU variant", "CPU part")  # fmt: skip


def cache_root(environ=os.environ) -> Path | None:
    """The cache's top folder (`IBLF_CACHE_DIR`, `XDG_CACHE_HOME`, `~/.cache`), or None
    when it is turned off."""
    if ENV in environ:
        value = environ[ENV].strip()
        return None if value.lower() in OFF else Path(value).expanduser().absolute()
    xdg = environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"  # XDG: absolute only
    return base / "iblf-jax"


def host_cpu() -> str:
    """The host CPU's model and feature flags (from `/proc/cpuinfo` where there is one)."""
    try:
        first = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
    except OSError:
        return platform.processor()
    lines = [line for line in first.splitlines() if line.split(":")[0].strip() in _CPU_KEYS]
    return "\n".join(" ".join(line.split()) for line in lines)


def machine_folder(environ=os.environ) -> str:
    """The subfolder of this machine's executables: `jax-VERSION-MACHINE-HASH`."""
    import jax
    import jaxlib

    key = "\n".join([platform.machine(), host_cpu(), jax.__version__, jaxlib.__version__,
                     environ.get("JAX_PLATFORMS", "")])  # fmt: skip
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return f"jax-{jax.__version__}-{platform.machine() or 'unknown'}-{digest}"


def private_folder(folder: Path) -> str | None:
    """Create `folder` private to the user (mode 0700) if it is missing; the reason it
    cannot be trusted or used (None when it can): not a folder, another user's, writable
    by others, not writable by the user."""
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = folder.stat()
    except OSError as err:
        return f"cannot create the compilation cache {folder} ({err.strerror or err})"
    if not stat.S_ISDIR(st.st_mode):
        return f"the compilation cache {folder} is not a folder"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"the compilation cache {folder} belongs to another user (uid {st.st_uid})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return (f"the compilation cache {folder} can be written by others "
                f"(mode {stat.S_IMODE(st.st_mode):o}); a cached program runs as you")  # fmt: skip
    if not os.access(folder, os.W_OK | os.X_OK):  # read-only (a mode, a read-only mount)
        return f"the compilation cache {folder} cannot be written"
    return None


def use_compilation_cache(environ=os.environ) -> str | None:
    """Point JAX's persistent compilation cache at this user's and machine's folder
    (before the first compile); returns the one-line reason it is not used, or None."""
    import jax

    if environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return None  # the user's own JAX cache
    root = cache_root(environ)
    if root is None:
        return None
    from iblf_jax import executables

    folder = root / machine_folder(environ)
    kept = folder / "executables"  # whole single runs (iblf_jax/executables.py)
    for each in (root, folder, kept):
        problem = private_folder(each)
        if problem:
            return f"{problem}; running without it (set {ENV}=off to turn it off)"
    jax.config.update("jax_compilation_cache_dir", str(folder))
    executables.set_folder(kept)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return None
