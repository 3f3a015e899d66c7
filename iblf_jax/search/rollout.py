"""The batched evaluator, now part of the failure event: `iblf_jax.failure` (re-exported)."""

from iblf_jax.failure import Evaluator, checked_relative_margins, rollout  # noqa: F401
