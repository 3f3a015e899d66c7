"""Users' own plants and controllers named in a config: `"package.module:NAME"`.

A config's `plant` (or `simulation.controller`) is either a registered name (`case1`,
`iblf`, ...) or a reference to an object in an importable module, imported when the
config is loaded, so a typo is a one-line error before anything is written. The module
must be importable wherever the config is loaded: installed, on `PYTHONPATH`, or in the
current folder; on a Dask cluster, on every worker too.

The current folder serves only the reference's own top-level package, and only when
nothing else on the import path has that name: the folder is never put on `sys.path`,
so a `random.py` or `numpy.py` lying there is never imported by anything else. A
reference whose top-level name exists both in the current folder and elsewhere (an
installed or standard module) is refused, since it is unclear which one was meant.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import os
import sys
from pathlib import Path

from iblf_jax.errors import IblfError


def is_reference(name: str) -> bool:
    """Whether `name` names an object in a module (`"pkg.mod:NAME"`), not a registry entry."""
    return ":" in name


def _local_spec(top: str, folder: str):
    """The spec of a module or package `top` in `folder` alone (nothing else searched)."""
    return importlib.machinery.PathFinder.find_spec(top, [folder])


def _where(spec) -> set[Path]:
    """The files or folders a spec loads from, resolved (a package: its folders)."""
    places = list(spec.submodule_search_locations or ()) or [spec.origin]
    return {Path(p).resolve() for p in places if p and p not in ("built-in", "frozen")}


def _import_top(top: str, folder: str) -> None:
    """Make the top-level package `top` importable: from the import path as Python finds
    it, or else from `folder` (the current folder), into `sys.modules` and nowhere else."""
    local = _local_spec(top, folder)
    if local is None:
        return  # the import path alone decides (and names a missing module)
    loaded = sys.modules.get(top)
    found = importlib.util.find_spec(top) if loaded is None else getattr(loaded, "__spec__", None)
    if found is not None and _where(found) & _where(local):
        return  # the same files (the current folder on the import path, or loaded before)
    if loaded is not None or found is not None:
        other = (found.origin or next(iter(_where(found)), None)) if found else None
        raise IblfError(
            f"module {top!r} in the current folder ({folder}) has the name of another "
            f"module ({other or 'imported already'}); rename the one in the current folder"
        )
    module = importlib.util.module_from_spec(local)
    sys.modules[top] = module
    try:
        local.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(top, None)
        raise


def _import(module_name: str):
    _import_top(module_name.partition(".")[0], os.getcwd())
    return importlib.import_module(module_name)


def _is_missing(err: BaseException, module_name: str) -> bool:
    """Is `err` "no module named" the reference's module or one of its parents (not a
    module that the user's module itself imports)?"""
    if not isinstance(err, ModuleNotFoundError) or not err.name:
        return False
    return module_name == err.name or module_name.startswith(err.name + ".")


def load(ref: str, key: str) -> object:
    """The object `NAME` of module `pkg.mod` for `ref = "pkg.mod:NAME"`; `key` is the
    config key for the message (`plant`, `simulation.controller`). Anything the module
    raises while it is imported, `sys.exit` included, is one line naming the reference."""
    module_name, _, attr = ref.partition(":")
    if not module_name or not attr or ":" in attr:
        raise IblfError(f"{key} = {ref!r}: a reference is written 'package.module:NAME'")
    try:
        module = _import(module_name)
    except IblfError as err:
        raise IblfError(f"{key} = {ref!r}: {err}") from None
    except KeyboardInterrupt:  # Ctrl-C stays Ctrl-C
        raise
    except BaseException as err:  # SystemExit, GeneratorExit, a module's own BaseException
        text = str(err).splitlines()[0] if str(err) else ""
        why = type(err).__name__ + (f": {text}" if text else "")
        if _is_missing(err, module_name):
            raise IblfError(
                f"{key} = {ref!r}: cannot import module {module_name!r} ({why}); it must be "
                "installed, on PYTHONPATH or in the current folder"
            ) from None
        raise IblfError(
            f"{key} = {ref!r}: importing module {module_name!r} failed ({why})"
        ) from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise IblfError(f"{key} = {ref!r}: module {module_name!r} has no {attr!r}") from None
