"""Users' own plants and controllers named in a config: `"package.module:NAME"`.

A config's `plant` (or `simulation.controller`) is either a registered name (`case1`,
`iblf`, ...) or a reference to an object in an importable module, imported when the
config is loaded, so a typo is a one-line error before anything is written. The module
must be importable wherever the config is loaded: installed, on `PYTHONPATH`, or in the
current folder (the `iblf` command looks there, as `python -m` does); on a Dask cluster,
on every worker too.
"""

from __future__ import annotations

import importlib

from iblf_jax.errors import IblfError


def is_reference(name: str) -> bool:
    """Whether `name` names an object in a module (`"pkg.mod:NAME"`), not a registry entry."""
    return ":" in name


def load(ref: str, key: str) -> object:
    """The object `NAME` of module `pkg.mod` for `ref = "pkg.mod:NAME"`; `key` is the
    config key for the message (`plant`, `simulation.controller`)."""
    module_name, _, attr = ref.partition(":")
    if not module_name or not attr or ":" in attr:
        raise IblfError(f"{key} = {ref!r}: a reference is written 'package.module:NAME'")
    try:
        module = importlib.import_module(module_name)
    except Exception as err:
        why = f"{type(err).__name__}: {err}".splitlines()[0]
        raise IblfError(
            f"{key} = {ref!r}: cannot import module {module_name!r} ({why}); it must be "
            "installed, on PYTHONPATH or in the current folder"
        ) from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise IblfError(f"{key} = {ref!r}: module {module_name!r} has no {attr!r}") from None
