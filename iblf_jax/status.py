"""The status codes of a rollout, with their table values and messages (docs/design.md §3.3).

One owner for what a `status` is: the code the rollout carries (an integer, first match
wins within a state, in this order), the string a result table holds (`label`) and what it
means (`message`). `metrics.classify` assigns the codes; `metrics.decode` writes the
labels; every reader of a table compares with `OK_LABEL`.
"""

from __future__ import annotations

import enum


class StatusCode(enum.IntEnum):
    """A sample's outcome; the integer is the rollout's code, `label` the table value."""

    OK = 0
    STATE_VIOLATION = 1
    INPUT_VIOLATION = 2
    INFEASIBLE = 3
    NONFINITE = 4
    MAX_STEPS = 5

    @property
    def label(self) -> str:
        """The value in a result table's `status` column: `ok`, `state_violation`, ..."""
        return self.name.lower()

    @property
    def message(self) -> str:
        """What the status means, in one line."""
        return _MESSAGES[self]


_MESSAGES = {
    StatusCode.OK: "nothing crossed and nothing non-finite, up to t_final",
    StatusCode.STATE_VIOLATION: "a state reached its constraint, |x_i| >= kc_i",
    StatusCode.INPUT_VIOLATION: "the input reached its constraint, |u| >= uc",
    StatusCode.INFEASIBLE: "a filtered virtual control reached its bound, |alpha_{i,d}| >= "
    "kc_{i+1} or |alpha_{n,d}| >= vc (the law is undefined there); for blf also |z_i| >= kb_i",
    StatusCode.NONFINITE: "a variable turned non-finite, with no bound crossed",
    StatusCode.MAX_STEPS: "the error-controlled step (integrator = tsit5) took "
    "simulation.max_steps steps before t_final: the run is unfinished, not a failure of "
    "the controller",
}

LABELS = tuple(s.label for s in StatusCode)  # indexed by code: the table values
OK_LABEL = StatusCode.OK.label  # the table value of a sample that kept every promise
NO_VAR = -1  # the `fail_var` index of a sample that did not fail
