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
controller's name. Equations: `docs/baselines.md`.
"""

from __future__ import annotations

from iblf_jax.controllers import blf, iblf, quadratic
from iblf_jax.controllers.base import MEMBERS, Controller
from iblf_jax.errors import IblfError
from iblf_jax.references import is_reference, load

CONTROLLERS: dict[str, Controller] = {"iblf": iblf, "blf": blf, "quadratic": quadratic}
NAMES = tuple(CONTROLLERS)


def get_controller(name: str) -> Controller:
    """The variant registered as `name` (`iblf`, `blf`, `quadratic`), or the object a
    reference `"package.module:NAME"` names (a module or any object with the members of
    the `Controller` protocol; `iblf_jax.references`)."""
    if is_reference(name):
        law = load(name, "simulation.controller")
        missing = [m for m in MEMBERS if not hasattr(law, m)]
        if missing:
            raise IblfError(
                f"simulation.controller = {name!r} lacks {', '.join(missing)} of the "
                "Controller interface (iblf_jax.controllers.base)"
            )
        return law
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise IblfError(
            f"controller = {name!r} is not a known controller; allowed: {', '.join(NAMES)}"
        ) from None


__all__ = ["CONTROLLERS", "NAMES", "Controller", "get_controller"]
