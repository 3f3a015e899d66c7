"""Result folders as `iblf check` and `iblf compare` read them: which command wrote a
folder, its config, its rows (complete and verified, or refused), its rules.

Reads through the store's public functions only; writes nothing.
"""

from __future__ import annotations

import json
import shlex
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from iblf_jax import metrics as mt
from iblf_jax.config import Config
from iblf_jax.errors import IblfError
from iblf_jax.schema.expect import Expect, parse_expect
from iblf_jax.sweep.plan import SweepPlan
from iblf_jax.sweep.store import Store


@dataclass(frozen=True)
class Folder:
    """A finished result folder: `kind` (`sweep`, `probability`, `search`) and its config."""

    out: Path
    kind: str
    cfg: Config
    text: str  # its config.toml

    @property
    def metric_names(self) -> tuple[str, ...]:
        return tuple(mt.metric_names(self.cfg.plant_model, self.cfg.spec().controller))

    @property
    def varied(self) -> tuple[str, ...]:
        return tuple(self.cfg.sweep.vary) if self.cfg.sweep is not None else ()


def _kind(out: Path) -> str:
    if (out / "worst.json").is_file() and (out / "table.parquet").is_file():
        return "search"
    path = out / "meta.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        meta = None
    if not isinstance(meta, dict):
        meta = None
    if (meta or {}).get("command") == "iblf probability" or (out / "levels.parquet").is_file():
        return "probability"
    if meta is None and path.exists() and not (out / "samples").is_dir():
        raise IblfError(f"{path}: damaged, and the folder holds no sweep parts: not a "
                        "finished result folder")  # fmt: skip
    return "sweep"


def open_folder(out: str | Path) -> Folder:
    """The folder `out` with its parsed `config.toml`, or an `IblfError` (not a folder,
    no config, a config that does not load)."""
    out = Path(out)
    if not out.is_dir():
        raise IblfError(f"result folder {str(out)!r} does not exist or is not a folder")
    store = Store(out)
    if not store.config_path.is_file():
        raise IblfError(f"{out}: not a result folder (no config.toml)")
    cfg, text = store.read_config()
    kind = _kind(out)
    if kind == "sweep" and cfg.sweep is None:
        raise IblfError(f"{store.config_path}: no [sweep] table: not a sweep folder")
    return Folder(out, kind, cfg, text)


def sweep_rows(folder: Folder, columns=None) -> pd.DataFrame:
    """Every row of a complete sweep folder whose parts all prove their contents, sorted
    by `sample_id`; a partial or damaged folder is refused (with the line that finishes it)."""
    store = Store(folder.out)
    plan = SweepPlan.of(folder.cfg, folder.text)
    checks = store.check_parts(list(plan.parts()), plan.fingerprint)
    bad = [c for c in checks if c.problem]
    have = sum(c.proof.rows for c in checks if c.problem is None)
    resume = (f"`iblf sweep {shlex.quote(str(store.config_path))} --resume --out "
              f"{shlex.quote(str(folder.out))}`")  # fmt: skip
    if bad:
        raise IblfError(f"{folder.out}: {len(bad)} part(s) do not hold what they claim "
                        f"({bad[0].path.name}: {bad[0].problem}); {resume} runs them "
                        "again")  # fmt: skip
    if have < plan.samples:
        raise IblfError(f"{folder.out}: a partial sweep ({have} of {plan.samples} samples on "
                        f"disk): judge a finished one; {resume} finishes it")  # fmt: skip
    return store.read_rows(columns)


def read_expect(path: str | Path, metric_names) -> Expect:
    """The `[expect]` table of a TOML file (a whole config or the table alone)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise IblfError(f"expectations file {str(path)!r} does not exist") from None
    except IsADirectoryError:
        raise IblfError(f"expectations file {str(path)!r} is a folder, not a TOML file") from None
    except OSError as err:
        raise IblfError(
            f"expectations file {str(path)!r}: cannot read it ({err.strerror})"
        ) from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise IblfError(f"{path}: not valid TOML: {str(err).splitlines()[0]}") from None
    if "expect" not in raw:
        raise IblfError(f"{path}: no [expect] table")
    return parse_expect(raw["expect"], metric_names)


def folder_expect(folder: Folder, expect: str | Path | Expect | None) -> Expect:
    """The rules to judge `folder` by: `expect` (a file or an `Expect`), else the
    folder's `expect.toml` (a sweep run with an `[expect]` table writes it)."""
    if isinstance(expect, Expect):
        return expect
    if expect is not None:
        return read_expect(expect, folder.metric_names)
    stored = Store(folder.out).expect_path
    if not stored.is_file() and folder.kind != "sweep":
        raise IblfError(f"{folder.out}: an `iblf {folder.kind}` folder keeps no expect.toml; "
                        "pass --expect FILE (the config it ran, with [expect])")  # fmt: skip
    if not stored.is_file():
        raise IblfError(f"{folder.out}: no expectations (no expect.toml: its config had no "
                        "[expect] table); pass --expect FILE")  # fmt: skip
    return read_expect(stored, folder.metric_names)


def beside(out: Path, suffix: str) -> Path:
    """`DIR-suffix`, beside `out` (never inside it), also for `out` = `.`."""
    base = out if out.name not in ("", ".", "..") else out.resolve()
    return base.with_name(f"{base.name}-{suffix}")


def rerun_line(folder: Folder, row, names=None) -> str:
    """The `iblf simulate` command that re-runs one sample alone, paths shell-quoted
    (the `summary.md` command's form, `iblf_jax.sweep.summary.rerun_command`)."""
    names = folder.varied if names is None else names
    sets = " ".join(f"--set {p}={float(row[p])!r}" for p in names)
    sid = int(row["sample_id"])
    where = beside(folder.out, f"sample{sid}")
    config = shlex.quote(str(folder.out / "config.toml"))
    return f"iblf simulate {config} --out {shlex.quote(str(where))} {sets}".rstrip()
