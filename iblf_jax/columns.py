"""The names of a run's metric columns (docs/design.md §4), without JAX: a config's
`[search]` and `[expect]` tables are checked against them before JAX is loaded.
`iblf_jax.metrics` computes the values."""

from __future__ import annotations

from typing import TYPE_CHECKING

from iblf_jax.controllers import error_bounded

if TYPE_CHECKING:
    from iblf_jax.plants.base import Plant


def metric_names(plant: Plant, controller: str) -> tuple[str, ...]:
    """The numeric metric columns of docs/design.md §4 for this plant and controller, in
    table order (a controller with bounds on its errors, `blf`, adds `margin_z1` ..
    `margin_z{n+1}`: `kb_i - |z_i|`, the last in units of u)."""
    n = plant.order
    names = [f"margin_x{i}" for i in range(1, n + 1)] + ["margin_u"]
    names += [f"margin_alpha{i}d" for i in range(1, n + 1)]
    if error_bounded(controller):
        names += [f"margin_z{i}" for i in range(1, n + 2)]
    names += ["margin_rel_min", "z1_max", "z1_tail_max", "z1_tail_rms", "z1_iae"]
    names += [f"f_err{i}_tail_max" for i in plant.learned]
    names += [f"theta{i}_ratio_max" for i in plant.learned]
    names += [f"filter_err{i}_max" for i in range(1, n + 1)]
    names += ["u_abs_max", "udot_abs_max", "u_rms"]
    return tuple(names)
