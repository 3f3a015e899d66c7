"""A sweep planned once: what every step of a sweep reads instead of deriving it again.

`SweepPlan.of(cfg)` runs the design check once (the sample count), fixes the config text
and the fingerprint that name the folder's parts, and cuts the samples into chunks. The
runner, the store's part checks, the chunk tasks and the summary all take the plan.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from iblf_jax.config import Config, to_toml
from iblf_jax.designs.sampling import check_design
from iblf_jax.errors import IblfError
from iblf_jax.sweep.store import fingerprint


def sample_count(cfg: Config) -> int:
    """Samples in a sweep: `sweep.samples`, or the grid size for method `grid`."""
    if cfg.sweep is None:
        raise IblfError("the config has no [sweep] table: nothing to sweep")
    sw = cfg.sweep
    return check_design(dict(sw.vary), sw.method, sw.samples)


@dataclass(frozen=True)
class SweepPlan:
    """The config of a sweep, the text and fingerprint its folder holds, its sample count
    and its chunk size (the last chunk may be shorter; every chunk runs at `chunk_size`)."""

    cfg: Config
    text: str  # `DIR/config.toml`, whose fingerprint every part carries
    fingerprint: str
    samples: int
    chunk_size: int

    @classmethod
    def of(cls, cfg: Config, text: str | None = None) -> SweepPlan:
        """Plan `cfg`; `text`: the config as a folder holds it (default `to_toml(cfg)`)."""
        n = sample_count(cfg)
        text = to_toml(cfg) if text is None else text
        return cls(cfg, text, fingerprint(text), n, min(cfg.sweep.chunk_size, n))

    @property
    def n_parts(self) -> int:
        return -(-self.samples // self.chunk_size)

    def parts(self) -> Iterator[tuple[int, int, int]]:
        """`(part index, first sample_id, one past the last)` of every chunk, lazily."""
        n, size = self.samples, self.chunk_size
        for index in range(self.n_parts):
            yield index, index * size, min(n, (index + 1) * size)
