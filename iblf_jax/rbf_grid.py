"""The grid of a raised-cosine RBF network: its centres and radii (eq. 5), without JAX.

A plain, hashable description, so that a plant and a config are read without importing
JAX; `iblf_jax.rbf` computes the network's features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iblf_jax.errors import IblfError


@dataclass(frozen=True)
class RBFNetwork:
    """A tensor-product grid of raised-cosine neurons over the inputs `x_1..x_i`.

    `centres[j]` lists the centres along input j and `radii[j]` is their common radius
    `sigma`. Neuron `s` is the product of one factor per input (eq. 5), ordered with the
    first input slowest (row-major over the grid). Hashable, so it can sit in the static
    part of a compiled rollout.
    """

    centres: tuple[tuple[float, ...], ...]
    radii: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.centres) != len(self.radii):
            raise IblfError(
                f"RBFNetwork: {len(self.centres)} centre lists but {len(self.radii)} radii"
            )
        if any(len(c) == 0 for c in self.centres):
            raise IblfError("RBFNetwork: every input needs at least one centre")
        if any(not r > 0 for r in self.radii):
            raise IblfError(f"RBFNetwork: radii must be > 0, got {self.radii}")

    @classmethod
    def grid(cls, centres, radii) -> RBFNetwork:
        """Build from array-likes: `grid([c_x1, c_x2], [sigma_x1, sigma_x2])`."""
        return cls(
            tuple(tuple(float(c) for c in np.ravel(cs)) for cs in centres),
            tuple(float(r) for r in radii),
        )

    @property
    def n_inputs(self) -> int:
        return len(self.centres)

    @property
    def size(self) -> int:
        return int(np.prod([len(c) for c in self.centres]))
