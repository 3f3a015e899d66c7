"""How long a run will take, and the memory it may use, before it starts: estimates.

A run costs `sample-steps` (samples x RK4 steps); on a CPU the rollout runs at about
`CPU_RATE[dtype]` sample-steps per second per core (the sweep's factored step measured on
2 cores: 540-620 ns per sample-step, benchmarks/run.py), and a gradient through the
rollout (the search's `gradient` method, float64) costs about `GRADIENT_COST` forward
steps. On other backends (GPU) the rate depends on the device too much to state, so no
estimate is made there. The `iblf` command asks before a run whose estimate exceeds
`execution.confirm_above_s` (docs/design.md, "Long runs"); the estimate never changes
what a run computes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from iblf_jax.errors import IblfError

CPU_RATE = {"float32": 0.85e6, "float64": 0.5e6}  # sample-steps per second per CPU core
GRADIENT_COST = 4.0  # a value-and-gradient step over a forward step (float64)


@dataclass(frozen=True)
class Estimate:
    seconds: float
    sample_steps: float
    basis: str  # how it was estimated, for the message

    def describe(self, shown: str | None = None) -> str:
        """`about TIME (N sample-steps; basis)`; `shown` replaces the rounded TIME."""
        shown = human(self.seconds) if shown is None else shown
        return f"about {shown} ({self.sample_steps:.3g} sample-steps; {self.basis})"


def mem_available() -> int | None:
    """Host memory available to a new allocation (`MemAvailable`, bytes), or None where
    the system does not say (the size guards of sweeps and searches then pass)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def human(seconds: float) -> str:
    """`0.042 s`, `3.4 s`, `42 s`, `12 min`, `2.0 h`."""
    if seconds < 10:
        return f"{seconds:.2g} s"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _cpu_cores() -> int | None:
    """Local CPU devices, or None on another backend (no estimate is made there)."""
    import jax

    if jax.default_backend() != "cpu":
        return None
    return len(jax.local_devices())


def of_sample_steps(steps: float, dtype: str, gradient_steps: float = 0.0) -> Estimate | None:
    cores = _cpu_cores()
    if cores is None:
        return None
    rate = CPU_RATE[dtype] * cores
    seconds = steps / rate + gradient_steps * GRADIENT_COST / (CPU_RATE["float64"] * cores)
    basis = f"at a nominal {CPU_RATE[dtype]:.2g} per second per core on {cores} CPU core(s)"
    return Estimate(seconds, steps + gradient_steps, basis)


def sweep(cfg) -> Estimate | None:
    """A sweep (or a sensitivity study's derived sweep) of `cfg`."""
    from iblf_jax.sweep.plan import sample_count

    spec = cfg.spec()
    return of_sample_steps(float(sample_count(cfg)) * spec.steps_total, spec.dtype)


def search(cfg) -> Estimate | None:
    """Every trial of every method of `cfg.search` at its full budget."""
    s, spec = cfg.search, cfg.spec()
    sims = float(s.budget) * s.trials
    forward = sims * sum(m != "gradient" for m in s.methods)
    gradient = sims * sum(m == "gradient" for m in s.methods)
    return of_sample_steps(forward * spec.steps_total, spec.dtype, gradient * spec.steps_total)


def _count(k: int, what: str) -> str:
    """`1 level`, `3 levels`."""
    return f"{k} {what}" + ("" if k == 1 else "s")


def probability(cfg) -> Estimate | None:
    """`iblf probability` of `cfg` at the most simulations its settings allow: `samples`
    (montecarlo); `N + (max_levels - 1)(1 - p0) N` (subset: every level run, every chain
    step moved), plus `final_samples` (subset-is); `max_levels N + final_samples` (ce)."""
    from iblf_jax.schema.probability import Probability

    s, spec = cfg.probability or Probability(), cfg.spec()
    n, levels = s.per_level, s.max_levels
    if s.estimator == "montecarlo":
        sims, how = s.samples, _count(s.samples, "sample")
    elif s.estimator == "ce":
        sims = levels * n + s.final_samples
        how = f"{_count(levels, 'level')} of {n} and {s.final_samples} for the estimate"
    else:
        moved = n - round(s.p0 * n)  # each later level moves its chains' new states only
        sims = n + (levels - 1) * moved
        how = f"{n} at the first level" + (
            f" and {moved} at each of {_count(levels - 1, 'more level')}" if levels > 1 else ""
        )
        if s.estimator == "subset-is":
            sims += s.final_samples
            how += f", then {_count(s.final_samples, 'importance sample')}"
    est = of_sample_steps(float(sims) * spec.steps_total, spec.dtype)
    if est is None:
        return None
    return replace(est, basis=f"at most {sims} simulations: {how}; {est.basis}")


def check(estimate: Estimate | None, limit: float, yes: bool, command: str, ask=None) -> str:
    """Refuse (or ask) before a run estimated above `limit` seconds.

    `yes` skips the question; `ask(prompt) -> bool` asks it (the CLI passes one only when
    its standard input is a terminal); without either, a long run is refused with a
    `IblfError` that says how to run it anyway. Returns the line to print before a long
    run that goes ahead ('' for a run within the limit).
    """
    if estimate is None or not math.isfinite(limit) or estimate.seconds <= limit:
        return ""
    shown = human(estimate.seconds)
    if shown == human(limit):  # rounded alike: the digits that say which is larger
        shown = f"{estimate.seconds:.6g} s"
    what = f"this run is estimated at {estimate.describe(shown)}"
    if yes or (ask is not None and ask(f"{command}: {what}; run it? [y/N] ")):
        return f"{command}: {what}; running it"
    raise IblfError(
        f"{what}, above execution.confirm_above_s = {limit:g} s; pass --yes (or raise "
        "execution.confirm_above_s) to run it; nothing was written"
    )
