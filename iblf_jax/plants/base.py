"""What a strict-feedback plant provides to the closed loop (docs/design.md §1.1)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from iblf_jax.errors import IblfError
from iblf_jax.rbf_grid import RBFNetwork

if TYPE_CHECKING:
    import jax

# f(x, p) -> (f_1(x_1), ..., f_n(x_1..x_n)) as one array of shape (n,): JAX arrays (the
# module itself imports no JAX: a config is read without it).
Drift = Callable[["jax.Array", Mapping[str, "jax.Array"]], "jax.Array"]
# b(p) -> the plant's input gain, a scalar.
InputGain = Callable[[Mapping[str, "jax.Array"]], "jax.Array"]


@dataclass(frozen=True)
class Plant:
    """A strict-feedback plant `x_i' = f_i + x_{i+1}`, `x_n' = f_n + b u + d(t)`.

    - `drift(x, p)` returns all `f_i` at once; `f_i` may only use `x_1..x_i`.
    - `input_gain(p)` is the true `b > 0`; the controller uses `b_hat` instead.
    - `networks[i]` approximates `f_{i+1}`; `None` marks an `f_i` the controller knows
      (it then uses the true `f_i` as `fhat_i` and has no weights, `p_i` or `c_theta_i`
      for that step, as for `f_1 = 0` in the paper's Case 2).
    - `constants` are the plant's own sweepable constants with their nominal values.
    - `defaults` are the case's nominal controller and run parameters (docs/design.md §5.1 names);
      anything not given falls back to `iblf_jax.params.GENERIC_DEFAULTS`.
    """

    name: str
    order: int
    drift: Drift  # compared and hashed by identity: a redefined f_i is a new plant
    input_gain: InputGain
    networks: tuple[RBFNetwork | None, ...]
    constants: tuple[tuple[str, float], ...]
    defaults: tuple[tuple[str, float], ...] = ()
    positive_constants: tuple[str, ...] = ()  # constants a config must keep > 0
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.order, int) or isinstance(self.order, bool):
            raise IblfError(f"plant {self.name!r}: order must be an int, got {self.order!r}")
        if not isinstance(self.networks, tuple):
            raise IblfError(f"plant {self.name!r}: networks must be a tuple, got {self.networks!r}")
        if self.order < 1:
            raise IblfError(f"plant {self.name!r}: order must be >= 1, got {self.order}")
        if len(self.networks) != self.order:
            raise IblfError(
                f"plant {self.name!r}: {len(self.networks)} networks for order {self.order}"
            )
        for i, net in enumerate(self.networks, start=1):
            if net is not None and net.n_inputs != i:
                raise IblfError(
                    f"plant {self.name!r}: network {i} approximates f_{i}(x_1..x_{i}) and "
                    f"needs {i} inputs, got {net.n_inputs}"
                )

    @property
    def learned(self) -> tuple[int, ...]:
        """1-based indices of the steps whose `f_i` a network approximates."""
        return tuple(i for i, net in enumerate(self.networks, start=1) if net is not None)
