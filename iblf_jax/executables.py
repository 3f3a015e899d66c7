"""Programs kept compiled: a second `iblf simulate` neither traces nor compiles, and a
second sweep of the same shape neither traces nor compiles its batches.

JAX's persistent compilation cache (`iblf_jax/cache.py`) saves the compile, but every
process still traces and lowers the program to find its key: about 1 s of a second
`iblf simulate configs/case1_paper.toml`, about 5 s of a second smoke sweep. This cache
keeps the whole executable of a single recorded run (`run.run_single`) and of a sweep's
batch (`batching.run_padded`, the one-scan path) under a key computed without tracing,
in the same private folder (`<cache>/<machine>/executables/`), and loads it back in
about 0.3 s.

- **Only what the key covers.** The key hashes every source file of the package, the
  versions of Python, JAX, jaxlib and NumPy, the backend and its device, `XLA_FLAGS`, JAX's
  configuration, the program's settings (`params.program_key`: the plant and controller
  by name, the step, the dtype, the step count), what else makes the program (the
  record interval; the batch's device mesh) and the arguments' tree, shapes, dtypes
  and shardings. So only the built-in plants and controllers use it: a user's plant or
  controller is code outside the package, traced as before (JAX's cache still saves
  its compile).
- **Bit for bit.** A hit runs the executable XLA compiled for the same program on the
  first run. Its program is named after the key (`jit_simulate_recorded_<key>` or
  `jit_batched_rollout_<key>` in JAX's compile log), so JAX's own cache does not hand
  back an executable loaded from disk to be stored again: such an executable serializes
  without its kernels (XLA:CPU). Where it does (an entry deleted while JAX's stayed),
  the program is compiled once more under a new name, and that executable is kept.
- **Damage.** An entry that does not load, fails when run, or holds another file's name
  (copied or renamed) is deleted with a one-line warning and the run goes the traced
  way; the rows are the same.
- **Size.** The entries take at most `MAX_BYTES` (2 GiB): storing one deletes the least
  recently used (loaded or stored) beyond that. A new package version makes new keys,
  so its entries replace the old ones as they are used.
- **Trusted code**, as JAX's cache: the folder is the compilation cache's, created
  private and not used when others can write it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import os
import pickle
import secrets
import stat
import sys
import warnings
from pathlib import Path

import jax
import numpy as np

from iblf_jax.errors import IblfWarning
from iblf_jax.files import write_atomic

# The layout of an entry: (FORMAT, its own file name, executable, input tree, output tree).
FORMAT = 2
_folder: list[Path | None] = [None]  # set by `cache.use_compilation_cache`
_jax_cache_hits = [0]  # counted by `_listen` while this module compiles
MAX_BYTES = 2 * 2**30  # the most the entries may take: the least recently used go first
_in_process: dict[Path, object] = {}  # entry path -> its executable, once loaded or compiled


def set_folder(folder: Path | None) -> None:
    """Where entries live (None: nowhere, the cache is off)."""
    _folder[0] = folder


def folder() -> Path | None:
    return _folder[0]


@functools.cache
def source_digest() -> str:
    """A hash of every Python source file of the package, by path and content."""
    return digest_of(Path(__file__).resolve().parent)


def digest_of(root: Path) -> str:
    """A hash of every `*.py` file under `root`, by relative path and content."""
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


# JAX settings that cannot change a program: its logging and the compilation cache's own.
_IRRELEVANT = frozenset(
    f"jax_{name}" for name in (
        "log_compiles", "explain_cache_misses", "log_checkpoint_residuals", "logging_level",
        "debug_log_modules", "compiler_detailed_logging_min_ops", "compilation_cache_dir",
        "enable_compilation_cache", "compilation_cache_max_size",
        "compilation_cache_check_contents", "raise_persistent_cache_errors",
        "persistent_cache_min_compile_time_secs", "persistent_cache_min_entry_size_bytes",
    )
)  # fmt: skip


def _settings(key) -> list[str] | None:
    """The program's settings as stable text, or None when the spec holds code from
    outside the package (a user's plant or controller)."""
    from iblf_jax.controllers.catalog import NAMES
    from iblf_jax.plants import BUILTIN

    if BUILTIN.get(key.plant.name) is not key.plant or key.controller not in NAMES:
        return None
    return [f"{f.name}={key.plant.name if f.name == 'plant' else repr(getattr(key, f.name))}"
            for f in dataclasses.fields(key)]  # fmt: skip


def entry_key(key, record_every: int, args) -> str | None:
    """The hex key of the executable of `simulate_recorded(key, record_every)` for `args`,
    or None when the cache cannot vouch for it (`_settings`)."""
    return program_digest(key, (f"record_every={record_every}",), args)


def mesh_text(mesh) -> str:
    """A device mesh as stable text: its axes and its devices' ids, in order."""
    return f"mesh={tuple(mesh.axis_names)}:{np.asarray(mesh.device_ids).tolist()}"


def program_digest(key, extra: tuple[str, ...], args) -> str | None:
    """The hex key of the executable of the program of `key`, made also of `extra`
    (settings outside `key` that change it, as text), for `args`; None when the cache
    cannot vouch for it (`_settings`)."""
    import jaxlib

    settings = _settings(key)
    if settings is None or jax.config.jax_default_device is not None:
        return None  # code from outside the package; a device of the user's choosing
    leaves, tree = jax.tree.flatten(args)
    avals = [(np.shape(x), str(getattr(x, "dtype", type(x).__name__)), _placement(x))
             for x in leaves]  # fmt: skip
    device = jax.devices()[0]
    config = sorted((k, repr(v)) for k, v in jax.config.values.items() if k not in _IRRELEVANT)
    parts = [f"format={FORMAT}", sys.version, source_digest(), jax.__version__, jaxlib.__version__,
             np.__version__, device.platform, device.client.platform_version,
             device.device_kind, os.environ.get("XLA_FLAGS", ""), repr(config), *settings,
             *extra, str(tree), repr(avals)]  # fmt: skip
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]


def _placement(x) -> str:
    """Where an argument lives: its sharding's mesh and partition, or "host"."""
    sharding = getattr(x, "sharding", None)
    if sharding is None:
        return "host"
    if isinstance(sharding, jax.sharding.NamedSharding):
        return f"{mesh_text(sharding.mesh)}:{sharding.spec}"
    return f"{type(sharding).__name__}:{sorted(d.id for d in sharding.device_set)}"


def _listen(event: str, **kwargs) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _jax_cache_hits[0] += 1


@functools.cache
def _listening() -> None:
    jax.monitoring.register_event_listener(_listen)


def _load(path: Path, devices: list):
    """The executable in `path` for `devices`, None when there is none (a damaged one
    is deleted)."""
    from jax.experimental.serialize_executable import deserialize_and_load

    try:
        if not stat.S_ISREG(path.stat().st_mode):  # a folder, a FIFO: never read
            raise OSError("not a regular file")
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as err:
        _discard(path, err)
        return None
    try:
        fmt, name, blob, in_tree, out_tree = pickle.loads(data)
        if fmt != FORMAT:
            raise ValueError(f"format {fmt!r}")
        if name != path.name:  # copied or renamed: the executable of another program
            raise ValueError(f"it holds the entry {name!r}")
        return deserialize_and_load(blob, in_tree, out_tree, execution_devices=devices)
    except Exception as err:  # any damage: the entry goes, the run traces as before
        _discard(path, err)
        return None


def _discard(path: Path, err: BaseException) -> None:
    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    try:
        path.unlink(missing_ok=True)
    except OSError:  # a folder in its place: a new entry cannot be written there either
        warnings.warn(f"cannot use the cached executable {path} ({first})", IblfWarning,
                      stacklevel=3)  # fmt: skip
        return
    warnings.warn(
        f"deleted the unusable cached executable {path} ({first})", IblfWarning, stacklevel=3
    )


def _compile_and_store(make_jit, name: str, args, path: Path):
    """Compile the program afresh and store it (unless JAX's cache supplied it)."""
    from jax.experimental.serialize_executable import serialize

    _listening()
    before = _jax_cache_hits[0]
    compiled = make_jit(name).lower(*args).compile()
    if _jax_cache_hits[0] != before:
        # JAX's cache had the program (this entry was deleted, or damaged): its copy
        # serializes without its kernels, so compile once more under a name it has not seen.
        compiled = make_jit(f"{name}_{secrets.token_hex(4)}").lower(*args).compile()
    try:
        blob, in_tree, out_tree = serialize(compiled)
        data = pickle.dumps((FORMAT, path.name, blob, in_tree, out_tree))
    except Exception as err:  # a backend or program that cannot be serialized: not kept
        warnings.warn(f"could not keep the executable in {path} ({err})", IblfWarning, stacklevel=3)
        return compiled
    try:
        write_atomic(path, lambda f: f.write(data))
    except OSError as err:
        warnings.warn(f"could not keep the executable in {path} ({err})", IblfWarning, stacklevel=3)
        return compiled
    evict(path.parent, keep=path)
    return compiled


def evict(folder: Path, keep: Path, limit: int | None = None) -> None:
    """Delete the least recently used entries of `folder` (by modification time, which
    a load renews) until they take at most `limit` bytes (`MAX_BYTES`); never `keep`."""
    limit = MAX_BYTES if limit is None else limit
    entries = []
    for path in folder.glob("*.pkl"):
        try:
            st = path.lstat()
        except OSError:
            continue
        if stat.S_ISREG(st.st_mode):
            entries.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in entries)
    for _, size, path in sorted(entries):
        if total <= limit:
            return
        if path != keep:
            path.unlink(missing_ok=True)
            total -= size


def run_cached(key, record_every: int, args, make_jit, traced_run):
    """Run a single recorded run `make_jit(name)(*args)` through the cache: load the
    stored executable, or compile and store it; `traced_run()` (the usual jitted path)
    when the cache is off or cannot vouch for the program."""
    extra = (f"record_every={record_every}",)
    return run_kept("simulate_recorded", key, extra, args, make_jit, traced_run,
                    jax.devices()[:1])  # fmt: skip


def run_kept(kind: str, key, extra: tuple[str, ...], args, make_jit, traced_run, devices):
    """Run the program `make_jit(name)(*args)` of `key` and `extra` on `devices` through
    the cache, its entry `<kind>-<key>.pkl`: load the stored executable, or compile and
    store it; `traced_run()` when the cache is off or cannot vouch for the program."""
    top = folder()
    digest = None if top is None else program_digest(key, extra, args)
    if digest is None:
        return traced_run()
    path = top / f"{kind}-{digest}.pkl"
    if path in _in_process:  # a sweep's next chunk, a search's next batch
        return _in_process[path](*args)
    compiled = _load(path, devices)
    if compiled is not None:
        try:
            out = jax.block_until_ready(compiled(*args))
        except Exception as err:  # stored but unusable (its run fails): the traced way
            _discard(path, err)
            return traced_run()
        _in_process[path] = compiled
        with contextlib.suppress(OSError):
            os.utime(path)  # recently used: the last to be evicted
        return out
    compiled = _compile_and_store(make_jit, f"{kind}_{digest[:12]}", args, path)
    _in_process[path] = compiled
    return compiled(*args)
