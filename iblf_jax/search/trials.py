"""A search's finished trials on disk: `DIR/trials/METHOD-TRIAL.parquet`, each with a proof.

A trial is written atomically the moment it ends, so Ctrl-C or SIGKILL loses only the
trials still running. Its parquet file holds the objective of every simulation in the
order run (`simulation`, `objective`); its parquet metadata (key `iblf_trial`) is the
proof: method, trial, seed, budget, the fingerprint of the `config.toml` that wrote it,
the row count and a SHA-256 of the objective values, plus the best point (unit-cube
coordinates, exact: JSON floats round-trip) and the trial's wall time. `read_trial`
checks every one of these, so `iblf search --resume` keeps only trials that this config
would compute again, bit for bit (same seed), and runs the others.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from iblf_jax.files import write_atomic

DIR = "trials"
PATTERN = f"{DIR}/*-*.parquet"  # what `--overwrite` may delete under DIR
META_KEY = b"iblf_trial"
FORMAT = 1


@dataclass
class Trial:
    method: str
    trial: int
    values: np.ndarray  # objective of every simulation, in the order run
    best_unit: np.ndarray  # the unit-cube point of the best value
    wall_s: float
    info: dict = field(default_factory=dict)

    @property
    def best(self) -> float:
        return float(np.min(self.values))

    def needed(self, target: float) -> int | None:
        """Simulations until the best-so-far first reached `target` (None: never)."""
        hit = np.flatnonzero(self.values <= target)
        return int(hit[0]) + 1 if hit.size else None


@dataclass(frozen=True)
class Planned:
    """A trial the config asks for: which method, which trial, its seed and budget."""

    method: str
    trial: int
    seed: int
    budget: int

    @property
    def name(self) -> str:
        return f"{self.method}-{self.trial}.parquet"


def path_of(out: Path, planned: Planned) -> Path:
    return Path(out) / DIR / planned.name


def checksum(values: np.ndarray) -> str:
    """SHA-256 of the objective values as little-endian float64."""
    return hashlib.sha256(np.ascontiguousarray(values, dtype="<f8").tobytes()).hexdigest()


def write_trial(out: Path, planned: Planned, trial: Trial, fp: str) -> Path:
    """Write a finished trial atomically, its proof in the parquet metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    values = np.asarray(trial.values, dtype=np.float64)
    proof = {"format": FORMAT, "method": planned.method, "trial": planned.trial,
             "seed": planned.seed, "budget": planned.budget, "fingerprint": fp,
             "rows": len(values), "checksum": checksum(values),
             "best_unit": [float(x) for x in np.asarray(trial.best_unit, dtype=np.float64)],
             "wall_s": float(trial.wall_s), "info": trial.info}  # fmt: skip
    table = pa.table({"simulation": np.arange(1, len(values) + 1, dtype=np.int64),
                      "objective": values})  # fmt: skip
    table = table.replace_schema_metadata({META_KEY: json.dumps(proof).encode()})
    return write_atomic(path_of(out, planned), lambda f: pq.write_table(table, f))


def read_trial(out: Path, planned: Planned, fp: str) -> Trial | str:
    """The trial on disk if it is the one `planned` asks for under config `fp`, else
    the problem with it (one phrase)."""
    import pyarrow.parquet as pq

    path = path_of(out, planned)
    try:
        pf = pq.ParquetFile(path)
        raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
        if raw is None:
            return "no proof of its contents in its metadata"
        proof = json.loads(raw)
        if proof.get("format") != FORMAT:
            return "unknown trial format"
        if proof["fingerprint"] != fp:
            return "written by a different config"
        claims = (proof["method"], proof["trial"], proof["seed"], proof["budget"])
        if claims != (planned.method, planned.trial, planned.seed, planned.budget):
            return (f"claims {proof['method']} trial {proof['trial']} (seed {proof['seed']}, "
                    f"budget {proof['budget']}); expected {planned.method} trial "
                    f"{planned.trial} (seed {planned.seed}, budget {planned.budget})")  # fmt: skip
        rows = int(proof["rows"])
        if pf.metadata.num_rows != rows or not 0 < rows <= planned.budget:
            return f"{pf.metadata.num_rows} rows, its proof says {rows}"
        values = pf.read(columns=["objective"]).column(0).to_numpy().astype(np.float64)
        if checksum(values) != proof["checksum"]:
            return "its objective values do not match their checksum"
        best_unit = np.asarray(proof["best_unit"], dtype=np.float64)
        return Trial(planned.method, planned.trial, values, best_unit, float(proof["wall_s"]),
                     dict(proof.get("info", {})))  # fmt: skip
    except FileNotFoundError:
        return "missing"
    except (OSError, ValueError, KeyError, TypeError) as err:  # pyarrow's errors included
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        return f"unreadable ({first[:120]})"


def remove_temporaries(out: Path) -> None:
    """Remove the temporary files of trial writes killed mid-way (the caller owns `out`)."""
    folder = Path(out) / DIR
    if folder.is_dir():
        for p in folder.glob(".*.tmp"):
            p.unlink(missing_ok=True)


def fingerprints(out: Path) -> list[str]:
    """The config fingerprint of every trial file under `out` whose proof reads."""
    import pyarrow.parquet as pq

    found = []
    for path in sorted((Path(out) / DIR).glob("*-*.parquet")):
        try:
            proof = json.loads((pq.read_schema(path).metadata or {})[META_KEY])
            found.append(str(proof["fingerprint"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return found
