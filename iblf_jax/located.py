"""The frozen projection with its switches located inside the step:
`simulation.projection = "located"` (docs/design.md §1.9).

The frozen step decides each network's mode of (39) at the step's start and holds it.
A network that reaches its sphere inside the step is integrated with the interior law
to the step's end (and rescaled after), one that should be released keeps sliding: an
error of first order in `dt` at every switch, which the filter chain amplifies
(docs/design.md §3.6). The located step takes the frozen step as a trial, finds the
first switch in it (`events`: a network caught at the root of a quadratic in
`|theta|^2`, or released at the zero of its outward push), and where there is one
integrates `[t, t + s h]` with the start's modes, puts a caught network onto its
sphere, and integrates `[t + s h, t + h]` with the modes decided there, a released
network forced interior (`split_step`). Samples without a switch keep the trial.

`located_step` does this for one sample, computing the split step every step and
selecting it; `located_batch_step` runs the split only for the samples of a batch that
need it, `GROUP` at a time. `substep(t, y, p, spec, h=None, sliding=None, release=None)
-> rk4.Step` is the rollout's own RK4 step (`integrate.reference_substep` or
`rk4_factored.factored_substep`), so both paths locate the same way.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from iblf_jax.rk4 import first_bad

# Samples per pass of the split step in a batch: one SIMD block (batching.LANES), so
# the small batch never runs XLA:CPU's scalar remainder loop.
GROUP = 16


def crossing_fraction(n0, inner, n1, c_sq, h):
    """The fraction `s` of the step at which `|theta|^2` reaches `c_sq`.

    `|theta(t + s h)|^2` is approximated by the quadratic `q(s) = n0 + a s + b s^2` with
    its value `n0` and slope `a = 2 h theta . theta'` at the start and its value `n1` at
    the end (the trial step's, before the rescale). For a crossing, `q(0) < c_sq < q(1)`,
    so `q` reaches `c_sq` once in `(0, 1)` first: at `s = 2 r / (a + sqrt(a^2 + 4 b r))`,
    `r = c_sq - n0 > 0`, the form of the root that does not cancel (for `b > 0` the
    positive root, for `b < 0` the smaller one; `a > 0` then).
    """
    a = 2.0 * h * inner
    b = n1 - n0 - a
    r = c_sq - n0
    denom = a + jnp.sqrt(jnp.maximum(a * a + 4.0 * b * r, 0.0))
    s = 2.0 * r / jnp.where(denom > 0, denom, 1.0)
    return jnp.clip(jnp.where(denom > 0, s, 1.0), 0.0, 1.0)


def onto_sphere(theta, c_theta):
    """`theta` scaled to `|theta| = c_theta` (the state at the located instant)."""
    norm = jnp.sqrt(jnp.sum(theta * theta))
    return theta * (c_theta / jnp.where(norm > 0, norm, 1.0))


def leaving_fraction(push0, push1):
    """The fraction of the step at which the outward push `theta . y` falls through 0,
    linear between the start (`push0 > 0`) and the last stage state (`push1 <= 0`).

    Leaving the sphere is smooth (the normal rate passes through zero), so a rough
    instant is enough: its error enters the state squared.
    """
    return push0 / jnp.where(push0 > push1, push0 - push1, 1.0)


class Event(NamedTuple):
    """What a trial step says of the events inside it, per sample."""

    any: jnp.ndarray  # some network reached or left its sphere inside the step
    s: jnp.ndarray  # the fraction of the step at the first event (1: none)
    enter: tuple  # per network: it reaches its sphere at `s`
    release: tuple  # per network: it leaves its sphere at `s`


def events(trial, p, spec) -> Event:
    """The first event of the trial step: a network reaching its sphere (eq. 39 switches
    on) or leaving it (the unprojected rate turns inward)."""
    h = spec.dt
    out = trial.out
    enter, leave, fractions = [], [], []
    for k, i in enumerate(spec.plant.learned):
        c_sq = p[f"c_theta{i}"] ** 2
        mode, n1, push1 = out.sliding[k], trial.norm_sq_end[k], trial.push_end[k]
        enter_k = ~mode & (n1 > c_sq)
        leave_k = mode & (push1 <= 0)
        f_in = crossing_fraction(out.theta_norm_sq[k], trial.inner[k], n1, c_sq, h)
        f_out = leaving_fraction(out.push[k], push1)
        fractions.append(jnp.where(enter_k, f_in, jnp.where(leave_k, f_out, 1.0)))
        enter.append(enter_k)
        leave.append(leave_k)
    s = functools.reduce(jnp.minimum, fractions)
    first = [f == s for f in fractions]
    return Event(
        any=functools.reduce(jnp.logical_or, [*enter, *leave]),
        s=s,
        enter=tuple(e & now for e, now in zip(enter, first, strict=True)),
        release=tuple(l_ & now for l_, now in zip(leave, first, strict=True)),
    )


def split_step(substep, t, y, p, spec, modes, ev: Event):
    """The step split at the event: `[t, t + s h]` with the start's `modes`, the network
    that reached its sphere put onto it, then `[t + s h, t + h]` with the modes decided
    there (the network that left it released). Returns `(y_next, crossed, nonfinite)`."""
    h = spec.dt
    first = substep(t, y, p, spec, h=ev.s * h, sliding=modes)
    c_theta = [p[f"c_theta{i}"] for i in spec.plant.learned]
    theta = tuple(
        jnp.where(e, onto_sphere(th, c), th)
        for e, th, c in zip(ev.enter, first.y.theta, c_theta, strict=True)
    )
    at_event = first.y._replace(theta=theta)
    second = substep(t + ev.s * h, at_event, p, spec, h=(1.0 - ev.s) * h, release=ev.release)
    crossed, nonfinite = first_bad(
        (first.crossed, first.nonfinite), (second.crossed, second.nonfinite)
    )
    return second.y, crossed, nonfinite


def located_step(substep, t, y, p, spec):
    """One step of `projection = "located"` for one sample; returns an `integrate.Step`.

    Computes the split step whatever the event test says (a traced sample cannot skip
    it), so it costs several frozen steps; `located_batch_step` runs the split only for
    the samples of a batch that need it.
    """
    trial = substep(t, y, p, spec)
    if not spec.plant.learned:
        return trial
    ev = events(trial, p, spec)
    y_split, crossed, nonfinite = split_step(substep, t, y, p, spec, trial.out.sliding, ev)
    pick = lambda a, b: jax.tree.map(lambda u, v: jnp.where(ev.any, u, v), a, b)  # noqa: E731
    crossed, nonfinite = pick((crossed, nonfinite), (trial.crossed, trial.nonfinite))
    return trial._replace(y=pick(y_split, trial.y), crossed=crossed, nonfinite=nonfinite)


def located_batch_step(substep, t, ys, ps, alive, spec, group: int = GROUP):
    """`located_step` over a batch (leaves with a leading batch axis), the split step run
    only for the samples with an event, `group` at a time.

    Every sample takes the trial step; those with an event (and still alive) are
    gathered, `group` per pass, into one small batch that takes the split step, and
    scattered back. A sample's result is what `located_step` gives it: it does not
    depend on which other samples have events. Returns `(y_next, outputs, crossed,
    nonfinite)`, each batched.
    """
    trial = jax.vmap(lambda y, p: substep(t, y, p, spec))(ys, ps)
    if not spec.plant.learned:
        return trial.y, trial.out, trial.crossed, trial.nonfinite
    ev = jax.vmap(lambda tr, p: events(tr, p, spec))(trial, ps)
    size = alive.shape[0]
    split = jax.vmap(lambda y, p, m, e: split_step(substep, t, y, p, spec, m, e))

    def one_pass(state):
        y_next, crossed, nonfinite, todo = state
        idx = jnp.nonzero(todo, size=group, fill_value=0)[0]
        dest = jnp.where(jnp.arange(group) < jnp.sum(todo), idx, size)  # size: dropped
        take = lambda tree: jax.tree.map(lambda a: a[idx], tree)  # noqa: E731
        got = split(take(ys), take(ps), take(trial.out.sliding), take(ev))
        put = lambda dst, src: dst.at[dest].set(src, mode="drop")  # noqa: E731
        y_next, crossed, nonfinite = jax.tree.map(put, (y_next, crossed, nonfinite), got)
        return y_next, crossed, nonfinite, todo.at[dest].set(False, mode="drop")

    start = (trial.y, trial.crossed, trial.nonfinite, ev.any & alive)
    y_next, crossed, nonfinite, _ = jax.lax.while_loop(lambda st: jnp.any(st[3]), one_pass, start)
    return y_next, trial.out, crossed, nonfinite


def dispatch(substep, t, y, p, spec, tableau=None):
    """The step a rollout takes for its spec: `(y_next, outputs, crossed, nonfinite)`,
    located for `projection = "located"`, else the substep itself."""
    if spec.projection == "located":
        res = located_step(substep, t, y, p, spec)
    else:
        res = substep(t, y, p, spec, tableau=tableau)
    return res.y, res.out, res.crossed, res.nonfinite
