"""The interface every controller variant implements, and the values its law returns.

A variant is a module (`iblf_jax.controllers.iblf`, `blf`, `quadratic`) that satisfies
the `Controller` protocol structurally; the closed loop asks `Spec.law` for it once, at
trace time, so no vector field branches on a controller's name. What is not a control
law lives elsewhere and is shared by all variants: the reference and disturbance signals
(`iblf_jax.signals`) and the adaptive law (38) with its projection (39)
(`iblf_jax.adaptation`), which takes each step's gain `g_i` from `Law.gain`.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax.numpy as jnp


class Steps(NamedTuple):
    """Backstepping quantities of steps 1..n (arrays of shape (n,))."""

    z: jnp.ndarray  # z_i = x_i - alpha_{i-1,d}
    alpha: jnp.ndarray  # virtual controls alpha_i, eqs. (15), (26)
    alpha_d: jnp.ndarray  # filter states alpha_{i,d}
    alpha_d_dot: jnp.ndarray  # filter rates, eqs. (16), (27)


class Law(NamedTuple):
    """What a controller variant computes at one state.

    `gain[i]` is `g_i` with `dV_i/dz_i = g_i z_i` for step i's Lyapunov function: the
    adaptive law (38) is `theta_i' = Proj(p_i Phi_i g_i z_i)` (IBLF: `g_i = beta_i`).
    """

    steps: Steps
    gain: jnp.ndarray  # (n,)
    z_last: jnp.ndarray  # z_{n+1} = v - alpha_{n,d}, units of v
    v_dot: jnp.ndarray


class Controller(Protocol):
    """A controller variant (`iblf_jax.controllers.CONTROLLERS`); equations in
    docs/design.md §1 (IBLF) and `docs/baselines.md` (BLF, quadratic).

    - `CHECKED`: which of the groups `"x"`, `"u"`, `"alpha_d"` end a run when crossed
      (`metrics.violations`);
    - `ERROR_BOUNDED`: whether `error_margins` is non-empty (`fail_var` then names `z_i`).
    """

    CHECKED: tuple[str, ...]
    ERROR_BOUNDED: bool

    def control_law(self, x, v, alpha_d, yd, yd_dot, fhat, p, *, init: bool = False) -> Law:
        """Steps 1..n (virtual controls, command filters), step n+1 (the input rate
        `v'`) and the gain `g_i` of each step's adaptive law. With `init=True` each
        filter starts at its target (Lemma 3, docs/design.md §1.10); `alpha_d` is ignored."""
        ...

    def plant_input(self, u, p):
        """The input the plant receives."""
        ...

    def end_of_step_input(self, u, p):
        """The input state after each RK4 step (identity but for the quadratic's clip)."""
        ...

    def error_margins(self, t, state, p) -> jnp.ndarray:
        """`bound - |z_i|` for the variant's bounds on the errors (empty where none)."""
        ...

    def extra_param_names(self, n: int) -> tuple[str, ...]:
        """Flat parameters beyond docs/design.md §5.1 that the variant needs."""
        ...

    def extra_defaults(self, values: dict[str, float], n: int) -> dict[str, float]:
        """Defaults of `extra_param_names(n)` from the nominal values."""
        ...


# What a user's controller (`simulation.controller = "pkg.mod:NAME"`) must have.
MEMBERS = (
    *Controller.__annotations__,
    *(name for name in vars(Controller) if not name.startswith("_")),
)
