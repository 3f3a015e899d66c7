"""Search methods in the style of evosax: `init(seed) -> state`, `ask(state)`, `tell(...)`.

Every method works in the unit cube of the box (`box.Box`) and minimises. The state is
a pure value (NamedTuples of arrays and numbers); `ask` returns `(points, needs_grad,
state)`, the points a `(m, dim)` batch that the driver evaluates as one vmapped call,
and `tell(state, points, values, grads)` folds the results in. `values` are always
finite (the objectives map failures explicitly, `objective.py`); `grads` are given only
where `ask` asked for them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from iblf_jax.designs.sampling import sobol_rows
from iblf_jax.errors import IblfError

METHODS = ("random", "sobol", "cmaes", "gradient")  # optimisers
FALSIFIERS = ("subset",)  # walks its samples down to the threshold (subset simulation)


def _finite(values) -> np.ndarray:
    """Non-finite values as the worst finite value (a guard: objectives never give NaN)."""
    v = np.asarray(values, dtype=np.float64)
    return np.where(np.isfinite(v), v, np.finfo(np.float64).max / 4)


def sobol_points(dim: int, seed: int, start: int, count: int) -> np.ndarray:
    """Points `start .. start + count - 1` of the scrambled Sobol' sequence of `seed`
    (the sweep's own chunk-wise Sobol' rows)."""
    return sobol_rows(dim, seed, start, start + count)


# ---------------------------------------------------------------- baselines


class RandomState(NamedTuple):
    key: jax.Array


@dataclass(frozen=True)
class Random:
    """i.i.d. uniform points in the box (the falsification baseline)."""

    dim: int
    batch: int = 64

    def init(self, seed: int) -> RandomState:
        return RandomState(jax.random.key(seed))

    def ask(self, state: RandomState):
        key, sub = jax.random.split(state.key)
        points = np.asarray(jax.random.uniform(sub, (self.batch, self.dim), jnp.float64))
        return points, False, RandomState(key)

    def tell(self, state, points, values, grads=None):
        return state


class SobolState(NamedTuple):
    seed: int
    index: int


@dataclass(frozen=True)
class Sobol:
    """A scrambled Sobol' sequence, a batch at a time."""

    dim: int
    batch: int = 64

    def init(self, seed: int) -> SobolState:
        return SobolState(seed, 0)

    def ask(self, state: SobolState):
        points = sobol_points(self.dim, state.seed, state.index, self.batch)
        return points, False, SobolState(state.seed, state.index + self.batch)

    def tell(self, state, points, values, grads=None):
        return state


# ---------------------------------------------------------------- CMA-ES


def reflect(z):
    """R^d -> [0, 1]^d by mirror reflection at the faces (period 2).

    Continuous, the identity inside the cube, and it reaches every face exactly (worst
    cases often sit on a face), with no flat region outside as clipping would give.
    """
    r = np.mod(z, 2.0)
    return np.where(r > 1.0, 2.0 - r, r)


class CMAState(NamedTuple):
    es: object  # the evosax state
    key: jax.Array
    z: np.ndarray | None  # the last population asked for, in R^d
    best: float  # best value of this restart
    stall: int  # generations without an improvement of `best` by `tol`
    restarts: int


@dataclass(frozen=True)
class CMAES:
    """evosax CMA-ES on `R^d`, mapped into the box by `reflect`; restarts when it stalls.

    It starts at the centre with `sigma = std_init` (unit-cube units). A restart (after
    `patience` generations without improving by `tol`, or when sigma falls below
    `std_min`) draws a new mean uniformly in the box and resets the distribution.
    """

    dim: int
    batch: int = 32
    std_init: float = 0.3
    patience: int = 10
    tol: float = 1e-6
    std_min: float = 1e-4

    def _es(self):
        return _evosax_cma(self.dim, self.batch)

    def _params(self):
        return self._es()[0].default_params.replace(std_init=jnp.asarray(self.std_init))

    def _fresh(self, key, mean):
        return self._es()[1](key, jnp.asarray(mean), self._params())

    def init(self, seed: int) -> CMAState:
        key, sub = jax.random.split(jax.random.key(seed))
        return CMAState(self._fresh(sub, np.full(self.dim, 0.5)), key, None, np.inf, 0, 0)

    def ask(self, state: CMAState):
        key, sub = jax.random.split(state.key)
        z, es = self._es()[2](sub, state.es, self._params())
        z = np.asarray(z, dtype=np.float64)
        return reflect(z), False, state._replace(es=es, key=key, z=z)

    def tell(self, state: CMAState, points, values, grads=None):
        values = _finite(values)
        key, sub, fresh = jax.random.split(state.key, 3)
        es, _ = self._es()[3](sub, jnp.asarray(state.z), jnp.asarray(values), state.es,
                                self._params())  # fmt: skip
        best = float(values.min())
        if np.isfinite(state.best):
            improved = best < state.best - self.tol * max(1.0, abs(state.best))
        else:  # the first generation of a (re)start improves on nothing yet (inf - inf: NaN)
            improved = bool(np.isfinite(best))
        stall = 0 if improved else state.stall + 1
        state = state._replace(es=es, key=key, best=min(best, state.best), stall=stall)
        if stall >= self.patience or float(es.std) < self.std_min:
            mean = np.asarray(jax.random.uniform(fresh, (self.dim,), jnp.float64))
            key, sub = jax.random.split(key)
            state = CMAState(self._fresh(sub, mean), key, None, np.inf, 0, state.restarts + 1)
        return state


@functools.lru_cache(maxsize=16)
def _evosax_cma(dim: int, batch: int):
    """evosax's CMA-ES and its jitted init / ask / tell, built once per shape."""
    from evosax.algorithms import CMA_ES

    es = CMA_ES(population_size=batch, solution=jnp.zeros(dim))
    return es, jax.jit(es.init), jax.jit(es.ask), jax.jit(es.tell)


# ---------------------------------------------------------------- projected gradient


class GradState(NamedTuple):
    phase: str  # "starts" (the Sobol batch), then "descend"
    seed: int
    pool: np.ndarray  # Sobol candidates not used yet, best first
    x: np.ndarray  # (starts, dim) the points asked for
    x_best: np.ndarray  # (starts, dim) the best point of each start since its (re)start
    best: np.ndarray  # (starts,) its value
    scale: np.ndarray  # (starts,) step scale (halved on every rejected step)
    opt: object  # optax Adam state over the points
    stall: np.ndarray  # (starts,) steps without improvement
    restarts: int


@dataclass(frozen=True)
class Gradient:
    """Multi-start projected Adam on the unit cube (`optax.projections.projection_box`).

    The first ask is a Sobol batch of `sobol` points (values only); the best `starts` of
    them start the descent, the rest wait in a pool. Each later ask returns the current
    points with `needs_grad`; the driver returns the values and gradients (one
    differentiated rollout per start). A step that makes a start worse (typically: it
    jumped over the feasibility boundary, where the gradient says nothing) is rejected:
    the point goes back halfway towards that start's best point and its step scale is
    halved, a backtracking line search that homes in on a boundary by bisection. A start
    that has not improved in `patience` steps restarts at the best unused Sobol point
    (Adam moments reset).
    """

    dim: int
    starts: int = 8
    sobol: int = 64
    learning_rate: float = 0.02
    patience: int = 15
    tol: float = 1e-9

    def _adam(self):
        import optax

        return optax.adam(self.learning_rate)

    def init(self, seed: int) -> GradState:
        e, z = np.zeros((0, self.dim)), np.zeros(0)
        return GradState("starts", seed, e, e, e, z, z, None, np.zeros(0, int), 0)

    def ask(self, state: GradState):
        if state.phase == "starts":
            return sobol_points(self.dim, state.seed, 0, self.sobol), False, state
        return state.x, True, state

    def tell(self, state: GradState, points, values, grads=None):
        import optax

        values = _finite(values)
        points = np.asarray(points, dtype=np.float64)
        if state.phase == "starts":
            order = np.argsort(values, kind="stable")
            k = min(self.starts, len(order))
            x = points[order[:k]]
            return GradState("descend", state.seed, points[order[k:]], x, x.copy(),
                             values[order[:k]], np.ones(k), self._adam().init(jnp.asarray(x)),
                             np.zeros(k, int), 0)  # fmt: skip
        finite_best = np.where(np.isfinite(state.best), state.best, np.inf)
        with np.errstate(invalid="ignore"):  # inf - inf right after a restart
            improved = values < finite_best - self.tol * np.maximum(1.0, np.abs(finite_best))
        improved |= ~np.isfinite(state.best)
        worse, better = values > state.best, values < state.best
        best = np.where(better, values, state.best)
        x_best = np.where(better[:, None], points, state.x_best)
        stall = np.where(improved, 0, state.stall + 1)
        scale = np.where(worse, 0.5 * state.scale, state.scale)
        g = jnp.asarray(np.where(np.isfinite(grads), grads, 0.0))
        updates, opt = self._adam().update(g, state.opt, jnp.asarray(points))
        step = np.asarray(updates, dtype=np.float64) * scale[:, None]
        # accepted: a projected Adam step from here; rejected: halfway back to the best
        x = np.where(worse[:, None], 0.5 * (points + x_best), points + step)
        x = np.array(optax.projections.projection_box(jnp.asarray(x), 0.0, 1.0), np.float64)
        pool, restarts = state.pool, state.restarts
        stalled = np.flatnonzero(stall >= self.patience)
        if stalled.size:
            if len(pool) < stalled.size:  # refill from further along the same sequence
                more = sobol_points(self.dim, state.seed, self.sobol * (restarts + 1), self.sobol)
                pool = np.concatenate([pool, more])
            x[stalled], pool = pool[: stalled.size], pool[stalled.size :]
            x_best, best, stall, scale = x_best.copy(), best.copy(), stall.copy(), scale.copy()
            x_best[stalled], best[stalled], stall[stalled], scale[stalled] = (
                x[stalled],
                np.inf,
                0,
                1,
            )
            opt = _reset_rows(opt, stalled)
            restarts += int(stalled.size)
        return state._replace(x=x, x_best=x_best, best=best, scale=scale, opt=opt, stall=stall,
                              pool=pool, restarts=restarts)  # fmt: skip


def _reset_rows(opt_state, rows):
    """Adam's moments of the restarted starts set to zero (the step count is shared)."""

    def reset(leaf):
        if hasattr(leaf, "ndim") and leaf.ndim == 2:
            return jnp.asarray(leaf).at[rows].set(0.0)
        return leaf

    return jax.tree.map(reset, opt_state)


# ---------------------------------------------------------------- subset simulation


class SubsetState(NamedTuple):
    seed: int
    calls: int  # asks so far (each ask draws from its own generator: a pure state)
    u: np.ndarray  # (k, dim) this level's samples in standard normal space so far
    y: np.ndarray  # (k,) their values
    chains_u: np.ndarray  # (chains, dim) the chains' current states (empty at level 0)
    chains_y: np.ndarray  # (chains,)
    threshold: float  # the level's threshold b_j (inf at level 0)
    levels: int  # levels begun
    asked: np.ndarray | None  # the normal-space points of the last ask


@dataclass(frozen=True)
class Subset:
    """Subset simulation as a falsifier (`iblf_jax.probability.subset`, Au-Beck 2001).

    Level 0 draws `chains / p0` i.i.d. points (in batches of `chains`); each later level
    keeps the `chains` lowest values of the previous level as seeds below the level's
    threshold (the midpoint of the `chains`-th and next values) and advances all its
    chains together, one componentwise-Metropolis step per ask, in standard normal space
    mapped into the box by `Phi` (every point lies in the box). The levels walk the
    population down to the lowest values: a falsification is any sample at or below the
    search's threshold, and the search stops there (`stop_at_threshold`).
    """

    dim: int
    chains: int = 4
    p0: float = 0.2  # on the rare Case 1 box: 5 of 5 trials falsified, against 4 of 5 at 0.1
    proposal_std: float = 1.0

    @property
    def per_level(self) -> int:
        return round(self.chains / self.p0)

    def init(self, seed: int) -> SubsetState:
        e = np.zeros((0, self.dim))
        return SubsetState(seed, 0, e, np.zeros(0), e, np.zeros(0), np.inf, 1, None)

    def ask(self, state: SubsetState):
        from iblf_jax.probability.subset import metropolis_proposal, to_unit

        rng = np.random.default_rng([state.seed, state.calls])
        if len(state.chains_u) == 0:  # level 0: i.i.d. standard normal
            u = rng.standard_normal((self.chains, self.dim))
        else:
            u = metropolis_proposal(state.chains_u, self.proposal_std, rng)
        return to_unit(u), False, state._replace(calls=state.calls + 1, asked=u)

    def tell(self, state: SubsetState, points, values, grads=None):
        values, u = _finite(values), state.asked
        if len(state.chains_u):  # a chain step: keep a candidate only below the threshold
            keep = values <= state.threshold
            cu = np.where(keep[:, None], u, state.chains_u)
            cy = np.where(keep, values, state.chains_y)
            state = state._replace(chains_u=cu, chains_y=cy)
            u, values = cu, cy
        lu, ly = np.concatenate([state.u, u]), np.concatenate([state.y, values])
        if len(ly) < self.per_level:
            return state._replace(u=lu, y=ly)
        order = np.argsort(ly, kind="stable")  # the level is complete: the next one's seeds
        nc = self.chains
        b = 0.5 * (ly[order[nc - 1]] + ly[order[nc]])
        seeds = order[:nc]
        e = np.zeros((0, self.dim))
        return state._replace(u=np.concatenate([e, lu[seeds]]), y=ly[seeds],
                              chains_u=lu[seeds], chains_y=ly[seeds], threshold=float(b),
                              levels=state.levels + 1)  # fmt: skip


def make_method(name: str, dim: int, batch: int, **options):
    """A method object by name (`METHODS`), population / batch of `batch` points."""
    if name == "random":
        return Random(dim, batch)
    if name == "sobol":
        return Sobol(dim, batch)
    if name == "cmaes":
        return CMAES(dim, batch, **options)
    if name == "gradient":
        return Gradient(dim, **options)
    if name == "subset":
        return Subset(dim, **options)
    allowed = ", ".join(METHODS + FALSIFIERS)
    raise IblfError(f"search.methods: {name!r} is not a method; allowed: {allowed}")
