"""The search objectives, now part of the failure event: `iblf_jax.failure` (re-exported)."""

from iblf_jax.failure import (  # noqa: F401
    DIRECTIONS,
    FAIL_VALUE,
    OBJECTIVES,
    Objective,
    bounded,
    constraint_margin,
    evaluate,
    falsified,
    is_ok,
    objective_of,
    tracking_clause,
)
