"""The search box: `[sweep.vary]` ranges as the unit cube, log ranges in log space."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from iblf_jax.designs.vary import VarySpec
from iblf_jax.schema.search import check_box


@dataclass(frozen=True)
class Box:
    """Names and `(low, high, log)` per searched parameter; unit coordinates in `[0, 1]`."""

    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    log: tuple[bool, ...]

    @classmethod
    def from_vary(cls, vary: Mapping[str, VarySpec]) -> Box:
        check_box(vary)
        return cls(
            names=tuple(vary),
            low=tuple(s.low for s in vary.values()),
            high=tuple(s.high for s in vary.values()),
            log=tuple(s.scale == "log" for s in vary.values()),
        )

    @property
    def dim(self) -> int:
        return len(self.names)

    def _ends(self, xp):
        lo = [math.log(a) if g else a for a, g in zip(self.low, self.log, strict=True)]
        hi = [math.log(b) if g else b for b, g in zip(self.high, self.log, strict=True)]
        return xp.asarray(lo), xp.asarray(hi)

    def to_values(self, unit, xp=np):
        """Unit coordinates `(..., dim)` -> parameter values `(..., dim)` (traceable)."""
        lo, hi = self._ends(xp)
        unit = xp.clip(unit, 0.0, 1.0)
        y = lo + unit * (hi - lo)
        log = xp.asarray(self.log)
        low, high = xp.asarray(self.low), xp.asarray(self.high)
        values = xp.clip(xp.where(log, xp.exp(y), y), low, high)
        # the faces exactly (exp(log(low)) may round past low, inside the range)
        return xp.where(unit <= 0.0, low, xp.where(unit >= 1.0, high, values))

    def to_unit(self, values, xp=np):
        lo, hi = self._ends(xp)
        log = xp.asarray(self.log)
        y = xp.where(log, xp.log(xp.where(log, values, 1.0)), values)
        return (y - lo) / (hi - lo)
