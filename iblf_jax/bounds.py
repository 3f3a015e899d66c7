"""A margin against its bound, defined once: which bound parameter each margin column is
measured against (docs/design.md §4).

A margin is `bound - |q|` (`metrics.margins`, a controller's `error_margins`); relative to
its bound it is 1 at the centre and 0 on the bound. The metrics (`margin_rel_min`, the
relative margins of a state), the search objective (`objective.bounded`,
`constraint_margin`, the gradient's soft margin) and the step-size audit read the bound
of a margin from here. Pure Python: no JAX.
"""

from __future__ import annotations


def state_bounds(n: int) -> tuple[tuple[str, str, str], ...]:
    """`(group, margin column, bound parameter)` of `x_1..x_n`, `u`, `alpha_{1,d}..alpha_{n,d}`
    in `metrics.margins` order: `kc_i` for `x_i`, `uc` for `u`, `kc_{i+1}` for
    `alpha_{i,d}`, and `uc` for `alpha_{n,d}` (its margin `(vc - |alpha_{n,d}|) / b_hat` is
    in units of u)."""
    x = [("x", f"margin_x{i}", f"kc{i}") for i in range(1, n + 1)]
    alpha = [("alpha_d", f"margin_alpha{i}d", f"kc{i + 1}") for i in range(1, n)]
    return (*x, ("u", "margin_u", "uc"), *alpha, ("alpha_d", f"margin_alpha{n}d", "uc"))


def error_bounds(n: int) -> tuple[tuple[str, str], ...]:
    """`(margin column, bound parameter)` of the errors `z_1..z_{n+1}` of a controller with
    bounds on them (`blf`): `kb_i`; `margin_z{n+1}` is in units of u, like `kb{n+1}`."""
    return tuple((f"margin_z{i}", f"kb{i}") for i in range(1, n + 2))


def checked(groups, error_bounded: bool, n: int) -> tuple[tuple[str, str], ...]:
    """`(margin column, bound parameter)` of every quantity a controller bounds: the
    groups of its `CHECKED`, in `state_bounds` order, then its error bounds if any."""
    out = tuple((m, b) for g, m, b in state_bounds(n) if g in groups)
    return out + (error_bounds(n) if error_bounded else ())
