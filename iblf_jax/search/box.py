"""The search box, now part of the failure event: `iblf_jax.failure.Box` (re-exported)."""

from iblf_jax.failure import Box  # noqa: F401
