"""Controller variants, one module each, picked by the static `Spec.controller`.

Every variant is a module with the same interface, the `Controller` protocol of
`iblf_jax.controllers.base` (`iblf`: the paper's design; `blf`, `quadratic`: baselines):

- `control_law(x, v, alpha_d, yd, yd_dot, fhat, p, *, init=False) -> base.Law`:
  steps 1..n (virtual controls, command filters), step n+1 (the input rate `v'`) and
  the gain `g_i` of each step's adaptive law `theta_i' = Proj(p_i Phi_i g_i z_i)`;
- `plant_input(u, p)`: the input the plant receives; `end_of_step_input(u, p)`: the input
  state after each RK4 step (identity but for the quadratic design's clip);
- `error_margins(t, state, p)`: `bound - |z_i|` for the variant's bounds on the errors
  (empty where it has none), checked like the state bounds;
- `CHECKED`: which of the groups `"x"`, `"u"`, `"alpha_d"` end a run when crossed;
- `ERROR_BOUNDED`: whether `error_margins` is non-empty (`fail_var` then names `z_i`);
- `extra_param_names(n)`, `extra_defaults(values, n)`: flat parameters beyond docs/design.md §5.1.

The closed loop asks for the module once, at trace time; no vector field branches on a
controller's name. Equations: `docs/baselines.md`. A config is checked without importing
the modules: the built-in variants' names and own parameters are in `catalog` (no JAX).
"""

from __future__ import annotations

import importlib

from iblf_jax.controllers.catalog import ERROR_BOUNDED, EXTRA, NAMES
from iblf_jax.errors import IblfError
from iblf_jax.references import is_reference, load


def get_controller(name: str):
    """The variant registered as `name` (`iblf`, `blf`, `quadratic`: its module, imported
    here, with JAX), or the object a reference `"package.module:NAME"` names (a module or
    any object with the members of the `Controller` protocol; `iblf_jax.references`)."""
    if is_reference(name):
        from iblf_jax.controllers.base import MEMBERS

        law = load(name, "simulation.controller")
        missing = [m for m in MEMBERS if not hasattr(law, m)]
        if missing:
            raise IblfError(
                f"simulation.controller = {name!r} lacks {', '.join(missing)} of the "
                "Controller interface (iblf_jax.controllers.base)"
            )
        return law
    if name not in NAMES:
        raise IblfError(
            f"controller = {name!r} is not a known controller; allowed: {', '.join(NAMES)}"
        )
    return importlib.import_module(f"iblf_jax.controllers.{name}")


# What a config reads of a controller: a built-in one's from `catalog` (no JAX), a
# user's from its object.


def extra_param_names(controller: str, n: int) -> tuple[str, ...]:
    """The controller's flat parameters beyond docs/design.md §5.1."""
    if controller in NAMES:
        return EXTRA[controller][0](n)
    return get_controller(controller).extra_param_names(n)


def extra_defaults(controller: str, values: dict[str, float], n: int) -> dict[str, float]:
    """The defaults of `extra_param_names(controller, n)` from the nominal `values`."""
    if controller in NAMES:
        return EXTRA[controller][1](values, n)
    return get_controller(controller).extra_defaults(values, n)


def error_bounded(controller: str) -> bool:
    """Whether the controller bounds its errors `z_i` (its `ERROR_BOUNDED`)."""
    if controller in NAMES:
        return ERROR_BOUNDED[controller]
    return get_controller(controller).ERROR_BOUNDED


def __getattr__(name: str):
    # `CONTROLLERS` (name -> module) and `Controller` import the modules, and JAX, on use.
    if name == "CONTROLLERS":
        return {n: get_controller(n) for n in NAMES}
    if name == "Controller":
        from iblf_jax.controllers.base import Controller

        return Controller
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "CONTROLLERS", "NAMES", "Controller", "error_bounded", "extra_defaults",
    "extra_param_names", "get_controller",
]  # fmt: skip
