"""Every controller variant implements the written interface, and nothing falls back to one.

The interface is `iblf_jax.controllers.base.Controller` (a Protocol); each variant is a
module checked here member by member against it, with the same parameter names. The
closed loop and the failure checks take the variant from the caller (`Spec.law`): none of
them may default to the IBLF.
"""

from __future__ import annotations

import inspect

import pytest

from iblf_jax import closed_loop, metrics
from iblf_jax.controllers import CONTROLLERS
from iblf_jax.controllers.base import Controller

METHODS = [n for n, v in vars(Controller).items() if inspect.isfunction(v) and n[0] != "_"]
CONSTANTS = dict(Controller.__annotations__)


def test_the_protocol_names_what_the_closed_loop_uses():
    assert set(METHODS) == {"control_law", "plant_input", "end_of_step_input", "error_margins",
                            "extra_param_names", "extra_defaults"}  # fmt: skip
    assert set(CONSTANTS) == {"CHECKED", "ERROR_BOUNDED"}


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_variant_implements_the_protocol(name):
    law = CONTROLLERS[name]
    for method in METHODS:
        want = list(inspect.signature(getattr(Controller, method)).parameters)[1:]  # no self
        assert list(inspect.signature(getattr(law, method)).parameters) == want, (name, method)
    assert isinstance(law.ERROR_BOUNDED, bool)
    assert isinstance(law.CHECKED, tuple) and set(law.CHECKED) <= {"x", "u", "alpha_d"}


TAKE_A_LAW = [closed_loop.closed_loop, closed_loop.vector_field, closed_loop.initial_state,
              metrics.violations, metrics.no_violations]  # fmt: skip


@pytest.mark.parametrize("function", TAKE_A_LAW, ids=lambda f: f.__name__)
def test_no_silent_default_law(function):
    assert inspect.signature(function).parameters["law"].default is inspect.Parameter.empty
