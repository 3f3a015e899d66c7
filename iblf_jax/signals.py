"""The exogenous signals of the closed loop: the reference `yd(t)` and the disturbance `d(t)`.

They belong to the task, not to a controller: every variant tracks the same `yd` and
the plant receives the same `d` (docs/design.md §1.1).
"""

from __future__ import annotations

import jax.numpy as jnp


def reference(t, p):
    """`yd = yd_amp sin(yd_freq t)` and its analytic derivative."""
    w = p["yd_freq"]
    return p["yd_amp"] * jnp.sin(w * t), p["yd_amp"] * w * jnp.cos(w * t)


def disturbance(t, p):
    """`d(t) = d_amp sin(d_freq t + d_phase)` on the last equation (matched channel)."""
    return p["d_amp"] * jnp.sin(p["d_freq"] * t + p["d_phase"])
