"""A user-defined controller variant: the paper's IBLF law with a rate-limited input.

An actuator that cannot slew faster than `du_max` (units of u per second): the IBLF
law's input rate `u'` (step n+1, eq. 35) is clipped to `[-du_max, du_max]`. Nothing else
changes; the barrier no longer guarantees the bounds once the limit bites, and a sweep
over `du_max` shows where that happens. Any object with the members of the
`iblf_jax.controllers.base.Controller` protocol is a controller; this one is a class of
static methods, named in a config as

    [simulation]
    controller = "examples.order3.controller:RateLimited"
"""

from __future__ import annotations

# --8<-- [start:controller]
import jax.numpy as jnp

from iblf_jax.controllers import iblf


class RateLimited:
    """The IBLF design (`iblf_jax.controllers.iblf`) with `|u'| <= du_max`."""

    CHECKED = iblf.CHECKED
    ERROR_BOUNDED = iblf.ERROR_BOUNDED
    plant_input = staticmethod(iblf.plant_input)
    end_of_step_input = staticmethod(iblf.end_of_step_input)
    error_margins = staticmethod(iblf.error_margins)

    @staticmethod
    def extra_param_names(n: int) -> tuple[str, ...]:
        return (*iblf.extra_param_names(n), "du_max")

    @staticmethod
    def extra_defaults(values: dict[str, float], n: int) -> dict[str, float]:
        return {**iblf.extra_defaults(values, n), "du_max": 1e3}

    @staticmethod
    def control_law(x, v, alpha_d, yd, yd_dot, fhat, p, *, init: bool = False):
        law = iblf.control_law(x, v, alpha_d, yd, yd_dot, fhat, p, init=init)
        vmax = p["b_hat"] * p["du_max"]  # the law's state is v = b_hat u
        return law._replace(v_dot=jnp.clip(law.v_dot, -vmax, vmax))


# --8<-- [end:controller]
