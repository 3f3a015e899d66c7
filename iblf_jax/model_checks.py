"""A plant and a controller checked against what the rollout needs, when a config is loaded.

`check_model` (called by `config.parse_config` before any default is computed) runs two
checks, for the built-in models and users' own alike (docs/design.md §5.3):

- `check_names`: the names a plant's `constants` and a controller's `extra_param_names`
  add to the flat parameters. Each is a sweepable parameter and a column of the result
  rows, so it must be an identifier (it is written in `--set NAME=VALUE` re-run lines),
  given once, with a finite real nominal value, and clash with no other name: a constant
  `k1` would replace the gain, one named `status` or `z1_max` would vanish from the rows.
- `check_functions`: `drift`, `input_gain` and each of the controller's functions traced
  once with `jax.eval_shape` on scalar parameters (nothing computed, nothing compiled),
  what each returns compared with what the closed loop needs (shape, real float dtype,
  the run's dtype), then the closed loop itself (its rates against its state), and last
  the strict-feedback structure (`f_i` uses only `x_1..x_i`). A function that raises
  while traced is one line naming it, instead of an error inside the JIT.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from iblf_jax.closed_loop import State, initial_state, vector_field
from iblf_jax.controllers import CONTROLLERS, get_controller
from iblf_jax.errors import IblfError
from iblf_jax.metrics import metric_names
from iblf_jax.params import default_params, param_names
from iblf_jax.plants import BUILTIN
from iblf_jax.plants.base import Plant

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")

# Columns written beside the parameters, in tables with one column per parameter (the
# metric columns are `metrics.metric_names`).
ROW_COLUMNS = ("sample_id", "status", "t_fail", "fail_var")  # sweep/chunks.py, every row
WORST_COLUMNS = ("metric", "worst", "over")  # sweep/summary.py, the worst-case table
FAILURE_COLUMNS = ("failure", "objective", "command")  # probability/run.py, failures.parquet
CHECKED_GROUPS = ("x", "u", "alpha_d")  # what a controller's CHECKED may hold


def check_model(
    plant: Plant, controller: str, dtype: str = "float64", reserved: Mapping[str, str] = {}
) -> None:
    """Both checks; `reserved` maps further names no parameter may have to what they are
    (the config's static settings)."""
    check_names(plant, controller, reserved)
    check_functions(plant, controller, dtype)


# ---------------------------------------------------------------- names


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def _label(controller: str) -> str:
    return f"simulation.controller = {controller!r}"


def _pairs(plant: Plant, field: str) -> tuple[tuple[str, object], ...]:
    """`plant.constants` or `plant.defaults`, checked to be a tuple of `(name, value)`
    pairs with identifier names and finite real values."""
    items = getattr(plant, field)
    label = f"plant {plant.name!r}"
    noun = "constant" if field == "constants" else "default"
    if not isinstance(items, tuple):
        raise IblfError(f"{label}: {field} = {items!r}; needed: a tuple of (name, value) pairs")
    for item in items:
        if not isinstance(item, tuple) or len(item) != 2:
            raise IblfError(f"{label}: {field} holds {item!r}; needed: (name, value) pairs")
        name, value = item
        if not isinstance(name, str) or not _IDENTIFIER.fullmatch(name):
            raise IblfError(
                f"{label}: {noun} name {name!r} must be an identifier (letters, digits and "
                "'_', not starting with a digit)"
            )
        if not _is_number(value) or not math.isfinite(value):
            raise IblfError(f"{label}: {noun} {name} = {value!r}; needed: a finite real number")
    return items


def _extra_names(controller: str, n: int) -> tuple[str, ...]:
    """The controller's `extra_param_names(n)`, checked to be a tuple of identifiers."""
    law = get_controller(controller)
    names = _call(f"{_label(controller)}: extra_param_names(n)", law.extra_param_names, n)
    if not isinstance(names, tuple | list) or not all(isinstance(x, str) for x in names):
        raise IblfError(
            f"{_label(controller)}: extra_param_names({n}) returned {names!r}; needed: a tuple "
            "of names"
        )
    for name in names:
        if not _IDENTIFIER.fullmatch(name):
            raise IblfError(
                f"{_label(controller)}: extra_param_names({n}) gives {name!r}; a parameter name "
                "is an identifier (letters, digits and '_', not starting with a digit)"
            )
    return tuple(names)


def check_names(plant: Plant, controller: str, reserved: Mapping[str, str] = {}) -> None:
    """The plant's constants and the controller's own parameters against every other name
    (`reserved`: more names that are taken, with what they are)."""
    label = f"plant {plant.name!r}"
    constants = _pairs(plant, "constants")
    defaults = _pairs(plant, "defaults")
    extra = _extra_names(controller, plant.order)
    taken: dict[str, str] = dict(reserved)  # name -> what it already is
    for name in ROW_COLUMNS:
        taken[name] = "a column of every result row"
    for name in metric_names(plant, controller):
        taken[name] = "a metric column of the result rows"
    for name in WORST_COLUMNS:
        taken[name] = "a column of the sweep's worst-case table"
    for name in FAILURE_COLUMNS:
        taken[name] = "a column of the probability's failures.parquet"
    own = {name for name, _ in constants}
    bare = dataclasses.replace(plant, constants=(), defaults=(), positive_constants=())
    for name in param_names(bare, "iblf"):  # every controller's (the IBLF has no own ones)
        taken[name] = f"the controller parameter {name}"
    for name in extra:
        if name in taken:
            raise IblfError(
                f"{_label(controller)}: its parameter {name!r} (extra_param_names) is also "
                f"{taken[name]}; rename it"
            )
        taken[name] = f"a parameter of {_label(controller)}"
    seen: set[str] = set()
    for name, _ in constants:
        if name in seen:
            raise IblfError(f"{label}: constant {name!r} is given twice")
        if name in taken:
            raise IblfError(
                f"{label}: constant {name!r} is also {taken[name]}; rename the constant"
            )
        seen.add(name)
    if not isinstance(plant.positive_constants, tuple):
        raise IblfError(
            f"{label}: positive_constants = {plant.positive_constants!r}; needed: a tuple of "
            "constant names"
        )
    for name in plant.positive_constants:
        if name not in own:
            raise IblfError(
                f"{label}: positive_constants names {name!r}, not one of its constants "
                f"{sorted(own)}"
            )
    for name, _ in defaults:
        if name in own:
            raise IblfError(
                f"{label}: defaults gives {name!r}, a constant: its nominal value is the one "
                "in constants"
            )


# ---------------------------------------------------------------- functions


def _call(what: str, fn, *args, **kw):
    """`fn(*args, **kw)`, any exception it raises as one line naming `what`."""
    try:
        return fn(*args, **kw)
    except IblfError:
        raise
    except Exception as err:
        why = f"{type(err).__name__}: {err}".splitlines()[0] if str(err) else type(err).__name__
        raise IblfError(f"{what} raised {why}") from None


def _trace(what: str, fn, *args):
    """`jax.eval_shape(fn, *args)`, an exception while tracing as one line naming `what`."""
    return _call(what, jax.eval_shape, fn, *args)


def _expect(what: str, value, shape: tuple[int, ...], needed: str, dtype) -> None:
    """`value` (from `eval_shape`) has `shape`, a real float dtype, the run's `dtype`."""
    if not hasattr(value, "shape"):
        raise IblfError(
            f"{what} returned a {type(value).__name__}; needed: an array of shape {shape} "
            f"({needed})"
        )
    if tuple(value.shape) != shape:
        raise IblfError(
            f"{what} returned shape {tuple(value.shape)}; needed: shape {shape} ({needed})"
        )
    weak = getattr(value, "weak_type", False)  # a Python number: takes the run's dtype
    if weak and jnp.issubdtype(value.dtype, jnp.integer):
        return
    if not jnp.issubdtype(value.dtype, jnp.floating):
        raise IblfError(
            f"{what} returned dtype {value.dtype}; needed: a real floating dtype ({needed})"
        )
    if value.dtype != dtype and not weak:
        raise IblfError(
            f"{what} returned dtype {value.dtype} in a {dtype.name} run; needed: {dtype.name} "
            "(a constant of another dtype promotes the state)"
        )


def check_functions(plant: Plant, controller: str, dtype: str = "float64") -> None:
    """Trace the plant's and the controller's functions once (`jax.eval_shape`, scalar
    parameters of `dtype`, float32 while JAX's 64-bit mode is off) and check what each
    returns; once per plant, controller and dtype. The built-in pairs are not traced
    (`tests/test_user_models.py` traces them)."""
    if controller in CONTROLLERS and BUILTIN.get(plant.name) is plant:
        return
    if dtype == "float64" and not jax.config.read("jax_enable_x64"):
        dtype = "float32"  # the run itself is refused later (`process.require_x64`)
    try:
        hash(plant)
    except TypeError:
        raise IblfError(
            f"plant {plant.name!r} is not hashable: its networks, constants, defaults and "
            "positive_constants must be tuples"
        ) from None
    _check_functions(plant, controller, dtype)


@functools.lru_cache(maxsize=64)
def _check_functions(plant: Plant, controller: str, dtype: str) -> None:
    n = plant.order
    f = jnp.dtype(dtype)
    scalar = jax.ShapeDtypeStruct((), f)
    vec = jax.ShapeDtypeStruct((n,), f)
    p = {name: scalar for name in param_names(plant, controller)}
    pl = f"plant {plant.name!r}"
    fx = _trace(f"{pl}: drift(x, p)", plant.drift, vec, p)
    _expect(f"{pl}: drift(x, p) with x of shape ({n},)", fx, (n,), f"f_1..f_{n}", f)
    b = _trace(f"{pl}: input_gain(p)", plant.input_gain, p)
    _expect(f"{pl}: input_gain(p)", b, (), "the scalar gain b", f)

    law = get_controller(controller)
    cl = _label(controller)
    checked = law.CHECKED
    if not isinstance(checked, tuple | list | frozenset | set) or not set(checked) <= set(
        CHECKED_GROUPS
    ):
        raise IblfError(
            f"{cl}: CHECKED = {checked!r}; needed: a tuple of some of {list(CHECKED_GROUPS)}"
        )
    if not isinstance(law.ERROR_BOUNDED, bool):
        raise IblfError(f"{cl}: ERROR_BOUNDED = {law.ERROR_BOUNDED!r}; needed: True or False")
    for init in (True, False):
        _check_law(law, cl, init, vec, scalar, p, f)
    for name in ("plant_input", "end_of_step_input"):
        u = _trace(f"{cl}: {name}(u, p)", getattr(law, name), scalar, p)
        _expect(f"{cl}: {name}(u, p)", u, (), "the scalar input", f)
    theta = tuple(jax.ShapeDtypeStruct((net.size,), f) for net in plant.networks if net is not None)
    state = State(vec, scalar, vec, theta)
    m = _trace(f"{cl}: error_margins(t, state, p)", law.error_margins, scalar, state, p)
    if law.ERROR_BOUNDED:
        _expect(f"{cl}: error_margins(t, state, p)", m, (n + 1,), "bound - |z_i|, i = 1..n+1", f)
    elif tuple(getattr(m, "shape", (None,))) != (0,):  # margins nothing would check
        got = f"shape {tuple(m.shape)}" if hasattr(m, "shape") else f"a {type(m).__name__}"
        raise IblfError(
            f"{cl}: ERROR_BOUNDED = False, but error_margins(t, state, p) returned {got}; "
            f"needed: an empty array, or ERROR_BOUNDED = True (then {n + 1} margins, "
            "bound - |z_i|, which end a run when crossed)"
        )

    # the closed loop as the rollout calls it: its rates must have the state's shapes
    both = f"{pl} with {cl}"
    y0 = _trace(f"{both}: the initial state", lambda p: initial_state(p, plant, law), p)

    def rates_at(t, y, p):
        return vector_field(t, y, p, plant, law=law)[0]

    rates = _trace(f"{both}: the closed loop", rates_at, scalar, y0, p)
    for key, a, r in _leaves(y0, rates):
        if r is None or (a.shape, a.dtype) != (r.shape, r.dtype):
            got = "nothing" if r is None else f"shape {tuple(r.shape)} and dtype {r.dtype}"
            raise IblfError(
                f"{both}: the closed loop's rate of {key} has {got}; needed: the state's "
                f"shape {tuple(a.shape)} and dtype {a.dtype}"
            )
    _check_extra_defaults(plant, controller)
    _check_strict_feedback(plant, controller, f)


_LAW = (
    ("steps.z", 1),
    ("steps.alpha", 1),
    ("steps.alpha_d", 1),
    ("steps.alpha_d_dot", 1),
    ("gain", 1),
    ("z_last", 0),
    ("v_dot", 0),
)  # fmt: skip  (field, 1: shape (n,), 0: ())


def _check_law(law, cl: str, init: bool, vec, scalar, p, dtype) -> None:
    """`control_law` returns a `Law` of `(n,)` steps and gains, scalar `z_last`, `v_dot`."""
    call = f"{cl}: control_law(x, v, alpha_d, yd, yd_dot, fhat, p, init={init})"
    alpha_d = None if init else vec  # as closed_loop.initial_state calls it

    def at(x, v, a_d, yd, yd_dot, fhat, p):
        return law.control_law(x, v, a_d, yd, yd_dot, fhat, p, init=init)

    out = _trace(call, at, vec, scalar, alpha_d, scalar, scalar, vec, p)
    for path, rank in _LAW:
        value = out
        for attr in path.split("."):
            if not hasattr(value, attr):
                raise IblfError(
                    f"{call} returned a {type(out).__name__} without .{path}; needed: a "
                    "controllers.base.Law"
                )
            value = getattr(value, attr)
        _expect(f"{call} .{path}", value, vec.shape[:rank], "controllers.base.Law", dtype)


def _leaves(state, rates):
    """`(name, state leaf, rate leaf or None)` for every leaf of the state."""
    for field in type(state)._fields:
        a, r = getattr(state, field), getattr(rates, field, None)
        if field == "theta":
            r = tuple(r) if isinstance(r, tuple | list) else ()
            for k, leaf in enumerate(a):
                yield f"theta[{k}]", leaf, r[k] if k < len(r) else None
        else:
            yield field, a, r if hasattr(r, "shape") else None


def _check_extra_defaults(plant: Plant, controller: str) -> None:
    """`extra_defaults(values, n)` gives a finite number for each of `extra_param_names`."""
    law, cl, n = get_controller(controller), _label(controller), plant.order
    names = _extra_names(controller, n)
    values = default_params(plant, "iblf")
    out = _call(f"{cl}: extra_defaults(values, n)", law.extra_defaults, dict(values), n)
    if not isinstance(out, Mapping) or sorted(out) != sorted(names):
        got = sorted(out) if isinstance(out, Mapping) else repr(out)
        raise IblfError(
            f"{cl}: extra_defaults(values, {n}) returned {got}; needed: a dict with a value "
            f"for each of {list(names)}"
        )
    for name, value in out.items():
        if not _is_number(value) or not math.isfinite(value):
            raise IblfError(
                f"{cl}: extra_defaults gives {name} = {value!r}; needed: a finite number"
            )


def _check_strict_feedback(plant: Plant, controller: str, dtype) -> None:
    """`f_i` uses only `x_1..x_i` (`x[0]..x[i-1]`): `d f_i / d x_j = 0` for `j > i`, at two
    random states inside the nominal bounds (forward-mode derivatives are exactly zero
    where `f_i` does not use `x_j`). An off-by-one index (`x[1]` for `x_1`) fails here."""
    n = plant.order
    if n < 2:
        return
    nominal = default_params(plant, controller)
    p = {k: jnp.asarray(v, dtype) for k, v in nominal.items()}
    kc = np.array([nominal[f"kc{i}"] for i in range(1, n + 1)])
    points = np.random.default_rng(0).uniform(-0.5, 0.5, (2, n)) * kc
    try:
        jac = jax.jit(jax.jacfwd(plant.drift))
        jacobians = [np.asarray(jac(jnp.asarray(x, dtype), p)) for x in points]
    except Exception:  # not differentiable (a callback, an integer cast): not checked
        return
    for x, d in zip(points, jacobians, strict=True):
        rows, cols = np.nonzero(np.triu(d, 1))
        if len(rows):
            i, j = int(rows[0]) + 1, int(cols[0]) + 1
            raise IblfError(
                f"plant {plant.name!r}: drift's f_{i} depends on x_{j} (d f_{i}/d x_{j} = "
                f"{d[i - 1, j - 1]:.3g} at x = {np.round(x, 3).tolist()}); a strict-feedback "
                "f_i uses only x_1..x_i, i.e. x[0]..x[i-1]"
            )
