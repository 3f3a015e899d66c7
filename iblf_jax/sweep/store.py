"""Where a sweep's results live: the one module that touches a result folder.

A result folder `DIR` holds

    DIR/config.toml                 the resolved config (its SHA-256 is the fingerprint)
    DIR/expect.toml                 the config's [expect] rules (not in the fingerprint)
    DIR/meta.json                   versions, devices, timing, invocations, status counts
    DIR/.lock                       the owner lock (see `Store.lock`)
    DIR/samples/part-NNNNN.parquet  one part per chunk
    DIR/summary.md, summary.parquet, summary_bins.parquet, figures/

Guarantees (docs/guide/result-folders.md, "What the tool guarantees"):

- **One owner at a time.** A writer holds an exclusive `flock` on `DIR/.lock` for as
  long as it writes; a second writer is refused with the owner's pid, host, command and
  start time, read from the lock file. The kernel drops the lock when its process dies
  (SIGKILL included), so a dead owner never blocks: a stale `.lock` file whose lock is
  free is simply taken over.
- **Every part proves what it holds.** A part's parquet metadata records its index, its
  `sample_id` range, its row count, the fingerprint of the config that wrote it and the
  SHA-256 of its data (`data_checksum`: every column's name, type, values and nulls).
  `verify_part` checks all of these and the `sample_id` column itself; a part that is
  unreadable, truncated, copied under another name, written by another config or edited
  after it was written (one value changed, the metadata kept) is invalid, is named, and
  is re-run by `--resume`.
- **Nothing deleted that a sweep did not write**: `clear` removes only the files and
  part names listed here, and refuses (before deleting anything) a folder holding
  anything else.
- Every file is written to a temporary name and renamed; permissions follow the umask.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import re
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from iblf_jax.errors import IblfError
from iblf_jax.files import (
    check_output,
    check_writable_dir,
    prepare_output,
    write_atomic,
    write_text_atomic,
)

SAMPLES_DIR = "samples"
FIGURES_DIR = "figures"
PART = "part-{:05d}.parquet"
PART_RE = re.compile(r"part-(\d{5,})\.parquet")
LOCK = ".lock"
META_KEY = b"iblf"  # parquet schema metadata key of a part's proof
FORMAT = 2  # 2: the proof holds the data checksum (format-1 parts are re-run)
TOP_FILES = (
    "config.toml",
    "meta.json",
    "summary.md",
    "summary.parquet",
    "summary_bins.parquet",
    "expect.toml",
)
TMP_RE = re.compile(r"\..+\.[A-Za-z0-9_]+\.tmp")  # `write_atomic`'s temporary names
# The folders other commands write under `results/NAME/` by default (`iblf probability`,
# `search`, `sensitivity`) and those their re-run lines write beside them (`search-worst`,
# `probability-failure3`, `sensitivity-sample7`): a sweep in `results/NAME` neither
# counts them as its content nor deletes them.
# Files at the top of another command's result folder that a sweep never writes.
OTHER_FOLDERS = (
    ("probability", ("progress.npz", "levels.parquet", "probability.md")),
    ("search", ("trials", "worst.json", "history.parquet")),
)
DAMAGED = "meta.json.damaged-{}"  # a damaged meta.json, kept aside (`Store.set_aside_meta`)
DAMAGED_RE = re.compile(r"meta\.json\.damaged-[0-9TZ-]+")
NESTED_RE = re.compile(r"(probability|search|sensitivity)(-worst|-failure\d+|-sample\d+)?")


def fingerprint(config_text: str) -> str:
    """The SHA-256 of a resolved config's TOML: which config wrote a part."""
    return hashlib.sha256(config_text.encode()).hexdigest()


class FolderBusy(IblfError):
    """The result folder is owned by another live process."""


@dataclass(frozen=True)
class PartProof:
    """What a part claims to hold, stored in its parquet metadata."""

    index: int
    start: int
    stop: int
    fingerprint: str
    invocation: str = ""  # which run wrote it (meta.json's invocations)
    compute_s: float = 0.0  # seconds its chunk took to run
    written: str = ""  # ISO time of the write
    checksum: str = ""  # `data_checksum` of the rows, filled in by `Store.write_part`

    @property
    def rows(self) -> int:
        return self.stop - self.start

    def to_json(self) -> bytes:
        d = {"format": FORMAT, "part": self.index, "start": self.start, "stop": self.stop,
             "rows": self.rows, "fingerprint": self.fingerprint, "checksum": self.checksum,
             "invocation": self.invocation,
             "compute_s": self.compute_s, "written": self.written}  # fmt: skip
        return json.dumps(d).encode()

    @classmethod
    def from_json(cls, raw: bytes) -> PartProof:
        d = json.loads(raw)
        if d.get("format") != FORMAT:
            raise ValueError(f"part format {d.get('format')!r}, this version writes {FORMAT}")
        if d["rows"] != d["stop"] - d["start"] or not d.get("checksum"):
            raise ValueError("inconsistent part proof")
        return cls(int(d["part"]), int(d["start"]), int(d["stop"]), str(d["fingerprint"]),
                   str(d.get("invocation", "")), float(d.get("compute_s", 0.0)),
                   str(d.get("written", "")), str(d["checksum"]))  # fmt: skip


@dataclass(frozen=True)
class PartCheck:
    """The verdict on one part file: `None` problem means valid."""

    index: int
    path: Path
    problem: str | None
    proof: PartProof | None = None


class Store:
    """A result folder: paths, atomic writes, the owner lock, part proofs, `meta.json`."""

    def __init__(self, out: str | Path):
        self.out = Path(out)
        self._lock_fd: int | None = None

    # ------------------------------------------------------------ paths

    @property
    def config_path(self) -> Path:
        return self.out / "config.toml"

    @property
    def expect_path(self) -> Path:
        """The `[expect]` rules of the last run (`iblf check`), beside `config.toml`."""
        return self.out / "expect.toml"

    @property
    def meta_path(self) -> Path:
        return self.out / "meta.json"

    @property
    def samples(self) -> Path:
        return self.out / SAMPLES_DIR

    @property
    def figures(self) -> Path:
        return self.out / FIGURES_DIR

    @property
    def lock_path(self) -> Path:
        return self.out / LOCK

    def part_path(self, index: int) -> Path:
        return self.samples / PART.format(index)

    def exists(self) -> bool:
        return self.config_path.is_file()

    def other_command(self) -> str | None:
        """The other command whose result folder this is (`probability`, `search`), from
        the files only that command writes at its top level; None for a sweep's folder
        (a sensitivity folder is one) or an empty one."""
        for command, names in OTHER_FOLDERS:
            if any((self.out / n).exists() for n in names):
                return command
        return None

    def ever_owned(self) -> bool:
        """Has a run held this folder (its `config.toml` or its lock file is there)?"""
        return self.exists() or self.lock_path.exists()

    def is_empty(self) -> bool:
        return not self.out.exists() or not any(self.out.iterdir())

    def contents(self) -> list[Path]:
        """What the folder holds, less its owner lock and the other commands' default
        folders (`NESTED_RE`), which a sweep ignores."""
        if not self.out.is_dir():
            return []
        return [p for p in self.out.iterdir()
                if p.name != LOCK and not (p.is_dir() and NESTED_RE.fullmatch(p.name))]  # fmt: skip

    def check_shape(self) -> None:
        """Refuse a folder whose `samples/` or `figures/` is not a folder (before compute:
        no part could be written there)."""
        for folder in (self.samples, self.figures):
            if folder.exists() and not folder.is_dir():
                raise IblfError(
                    f"{folder} is a file, not the folder a sweep writes into; move it out "
                    f"of {self.out} (nothing was run), then run the command again"
                )

    # ------------------------------------------------------------ the owner lock

    def owner(self) -> str:
        """Who holds (or last held) the lock, from the lock file; '' when unknown."""
        try:
            info = json.loads(self.lock_path.read_text())
        except (OSError, ValueError):
            return ""
        return (f"pid {info.get('pid')} on {info.get('host')} since {info.get('since')}"
                f" ({info.get('command')})")  # fmt: skip

    def acquire(self, what: str) -> None:
        """Take the folder's owner lock or refuse, naming the live owner.

        `what` says what the caller is about to do (for the message). Creates the folder.
        """
        if self._lock_fd is not None:
            return
        check_writable_dir(self.out)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            owner = self.owner() or "another process"
            raise FolderBusy(
                f"{self.out} is being written by {owner}; refusing to {what} until it ends "
                "(one writer at a time)"
            ) from None
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "since": datetime.now(UTC).isoformat(timespec="seconds"),
                "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300]}  # fmt: skip
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._lock_fd = fd
        self._clean_temporaries()

    def release(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    @contextlib.contextmanager
    def lock(self, what: str) -> Iterator[Store]:
        """`with store.lock("run a sweep"):` the folder is ours inside the block."""
        held = self._lock_fd is not None
        self.acquire(what)
        try:
            yield self
        finally:
            if not held:
                self.release()

    def _clean_temporaries(self) -> None:
        """Remove the temporary files of writes killed mid-way (we own the folder now)."""
        for folder in (self.out, self.samples, self.figures):
            if folder.is_dir():
                for p in folder.iterdir():
                    if p.is_file() and TMP_RE.fullmatch(p.name):
                        p.unlink(missing_ok=True)

    # ------------------------------------------------------------ clearing

    def foreign(self, also: Sequence[str] = ()) -> list[str]:
        """What the folder holds that a sweep did not write (`also`: as in `clear`), which
        `--overwrite` refuses to delete: other files, and a folder where a file of ours
        belongs (a `meta.json/` folder: unlinking it would fail half-way)."""
        ours = (*TOP_FILES, *also)
        foreign = []
        for p in self.contents():
            named = p.name in ours or TMP_RE.fullmatch(p.name) or DAMAGED_RE.fullmatch(p.name)
            if named and (p.is_symlink() or not p.is_dir()):
                continue
            if p.name == SAMPLES_DIR and p.is_dir():
                foreign += [f"{SAMPLES_DIR}/{q.name}" for q in p.iterdir()
                            if not (q.is_file() and (PART_RE.fullmatch(q.name)
                                                     or TMP_RE.fullmatch(q.name)))]  # fmt: skip
            elif p.name == FIGURES_DIR and p.is_dir():
                foreign += [f"{FIGURES_DIR}/{q.name}" for q in p.iterdir()
                            if not (q.is_file() and (q.suffix == ".png"
                                                     or TMP_RE.fullmatch(q.name)))]  # fmt: skip
            else:
                foreign.append(p.name + ("/" if p.is_dir() else ""))
        return sorted(foreign)

    def refuse_foreign(self, also: Sequence[str] = ()) -> None:
        """Refuse `--overwrite` of a folder holding what a sweep did not write."""
        if foreign := self.foreign(also):
            raise IblfError(
                f"--overwrite: {self.out} holds files a sweep did not write: "
                f"{foreign[:5]}; nothing was deleted"
            )

    def clear(self, also: Sequence[str] = ()) -> None:
        """Remove what a sweep writes, and nothing else; refuse before deleting anything.

        `also`: top-level files that the command running the sweep writes beside it (the
        sensitivity analysis' own), removed with the rest under the same lock.
        """
        ours = (*TOP_FILES, *also)
        self.refuse_foreign(also)
        for name in ours:
            (self.out / name).unlink(missing_ok=True)
        for p in self.out.iterdir():
            if DAMAGED_RE.fullmatch(p.name) and p.is_file():
                p.unlink()
        for folder in (self.samples, self.figures):
            if folder.is_dir():
                for q in folder.iterdir():
                    q.unlink()
                folder.rmdir()

    # ------------------------------------------------------------ parts

    def write_part(self, rows: pd.DataFrame, proof: PartProof) -> Path:
        """Write a chunk's rows atomically, with its proof in the parquet metadata."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if len(rows) != proof.rows or not np.array_equal(
            rows["sample_id"].to_numpy(), np.arange(proof.start, proof.stop)
        ):
            raise RuntimeError(f"part {proof.index}: rows do not match {proof.start}..{proof.stop}")
        table = pa.Table.from_pandas(rows, preserve_index=False)
        proof = dataclasses.replace(proof, checksum=data_checksum(table))
        table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                               META_KEY: proof.to_json()})  # fmt: skip
        return write_atomic(self.part_path(proof.index), lambda f: pq.write_table(table, f))

    def part_files(self) -> dict[int, Path]:
        """Part index -> path of every `part-NNNNN.parquet` on disk (other names ignored)."""
        if not self.samples.is_dir():
            return {}
        out = {}
        for p in self.samples.iterdir():
            m = PART_RE.fullmatch(p.name)
            if m and p.is_file():
                out[int(m.group(1))] = p
        return dict(sorted(out.items()))

    def verify_part(self, index: int, start: int, stop: int, fp: str) -> PartCheck:
        """Is `part-{index}` the part it claims to be, for this plan and this config?"""
        import pyarrow.parquet as pq

        path = self.part_path(index)
        try:
            pf = pq.ParquetFile(path)
            raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
            if raw is None:
                return PartCheck(index, path, "no proof of its contents in its metadata")
            proof = PartProof.from_json(raw)
            if proof.fingerprint != fp:
                return PartCheck(index, path, "written by a different config", proof)
            if (proof.index, proof.start, proof.stop) != (index, start, stop):
                return PartCheck(index, path, f"claims part {proof.index}, samples "
                                 f"{proof.start}..{proof.stop - 1}; expected samples "
                                 f"{start}..{stop - 1}", proof)  # fmt: skip
            if pf.metadata.num_rows != stop - start:
                return PartCheck(index, path, f"{pf.metadata.num_rows} rows, expected "
                                 f"{stop - start}", proof)  # fmt: skip
            table = pf.read()
            ids = table.column("sample_id").to_numpy()
            if not np.array_equal(ids, np.arange(start, stop)):
                return PartCheck(index, path, f"its sample_ids are not {start}..{stop - 1}", proof)
            if data_checksum(table) != proof.checksum:
                return PartCheck(index, path, "its data differ from what was written (the "
                                 "checksum in its proof does not match)", proof)  # fmt: skip
        except (OSError, ValueError, KeyError, TypeError) as err:  # pyarrow's errors included
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            return PartCheck(index, path, f"unreadable ({first[:120]})")
        return PartCheck(index, path, None, proof)

    def check_parts(self, plan: Sequence[tuple[int, int, int]], fp: str) -> list[PartCheck]:
        """Verify every part file on disk against `plan` (index, start, stop).

        A part file whose index is outside the plan is invalid too.
        """
        planned = {i: (a, b) for i, a, b in plan}
        checks = []
        for index, path in self.part_files().items():
            if index not in planned:
                checks.append(PartCheck(index, path, "not a part of this sweep's plan"))
            else:
                checks.append(self.verify_part(index, *planned[index], fp))
        return checks

    def remove_part(self, index: int) -> None:
        self.part_path(index).unlink(missing_ok=True)

    def iter_parts(self, columns: Sequence[str] | None = None) -> Iterator[pd.DataFrame]:
        """The rows of each part on disk, in part order (bounded memory: one part at a time)."""
        import pyarrow.parquet as pq

        for path in self.part_files().values():
            yield pq.read_table(path, columns=list(columns) if columns else None).to_pandas()

    def read_rows(self, columns: Sequence[str] | None = None) -> pd.DataFrame:
        """All rows on disk (or just `columns`), sorted by `sample_id`."""
        frames = list(self.iter_parts(columns))
        if not frames:
            raise IblfError(f"{self.out}: no result parts under {self.samples}")
        rows = pd.concat(frames, ignore_index=True)
        if "sample_id" in rows:
            rows = rows.sort_values("sample_id", kind="stable").reset_index(drop=True)
        return rows

    # ------------------------------------------------------------ config and meta

    def read_config_text(self) -> str:
        try:
            return self.config_path.read_text()
        except OSError as err:
            raise IblfError(f"{self.config_path}: cannot read ({err.strerror})") from None

    def read_config(self):
        """`(Config, text)` of `config.toml`; an `IblfError` naming the file when it does
        not load."""
        import tomllib

        from iblf_jax.config import parse_config

        text = self.read_config_text()
        try:
            return parse_config(tomllib.loads(text)), text
        except (ValueError, UnicodeDecodeError) as err:
            why = str(err).splitlines()[0] if str(err) else type(err).__name__
            edit = self.config_edit(fingerprint(text))
            if edit is not None:  # edited by hand after the parts were written
                raise IblfError(
                    f"{edit.describe()} (as it is now it does not load: {why})"
                ) from None
            raise IblfError(f"{self.config_path}: {why}") from None

    def write_config(self, text: str) -> None:
        write_text_atomic(self.config_path, text)

    def read_meta(self) -> dict:
        """`meta.json` as a dict; `{}` when it is missing or damaged (`meta_problem`)."""
        try:
            meta = json.loads(self.meta_path.read_text())
        except (OSError, ValueError):
            return {}
        return meta if isinstance(meta, dict) else {}

    def meta_problem(self) -> str | None:
        """Why `meta.json` is not a readable record: not JSON, not an object, a record of
        invocations that is not a list of records with ids; `None` when it is one, or
        when there is no `meta.json`."""
        try:
            meta = json.loads(self.meta_path.read_text())
        except FileNotFoundError:
            return None
        except OSError as err:
            return f"cannot read it: {err.strerror}"
        except ValueError as err:  # UnicodeDecodeError included
            return f"not JSON: {str(err).splitlines()[0][:80]}"
        if not isinstance(meta, dict):
            return "not a JSON object"
        invs = meta.get("invocations", [])
        if not isinstance(invs, list) or not all(map(_is_record, invs)):
            return "its record of invocations is not a list of records with ids"
        return None

    def set_aside_meta(self) -> Path:
        """Rename `meta.json` to `meta.json.damaged-TIME` (kept, never overwritten; a
        sweep's `--overwrite` removes it with the rest); returns the new path."""
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        aside, k = self.out / DAMAGED.format(stamp), 1
        while aside.exists():
            aside, k = self.out / DAMAGED.format(f"{stamp}-{k}"), k + 1
        os.replace(self.meta_path, aside)
        return aside

    def write_meta(self, meta: dict) -> None:
        write_text_atomic(self.meta_path, json.dumps(meta, indent=2))

    def status_counts(self) -> dict[str, int]:
        """Status counts over the parts on disk, one column read at a time."""
        counts: dict[str, int] = {}
        for part in self.iter_parts(["status"]):
            for k, v in part["status"].value_counts().items():
                counts[k] = counts.get(k, 0) + int(v)
        return counts

    def proofs(self) -> Iterator[PartProof]:
        """The proof of every part on disk whose proof reads (its metadata only)."""
        import pyarrow.parquet as pq

        for path in self.part_files().values():
            try:
                raw = (pq.read_schema(path).metadata or {}).get(META_KEY)
                proof = PartProof.from_json(raw) if raw else None
            except (OSError, ValueError, KeyError, TypeError):
                proof = None
            if proof is not None:
                yield proof

    def config_edit(self, fp: str) -> ConfigEdit | None:
        """Was `config.toml` (fingerprint `fp`) changed after its parts were written? So
        it was when every part whose proof reads names one other fingerprint and
        `meta.json` records no other (a hand edit; parts of another sweep copied in would
        not all agree with `meta.json`)."""
        proofs = list(self.proofs())
        written = {proof.fingerprint for proof in proofs}
        meta = self.read_meta()
        if len(written) != 1 or fp in written or meta.get("fingerprint") not in (None, *written):
            return None
        (old,) = written
        text = meta.get("config_toml")
        text = text if isinstance(text, str) and fingerprint(text) == old else None
        return ConfigEdit(self, len(proofs), old, fp, text)

    def invocation_records(self) -> dict[str, dict]:
        """Per invocation id: the samples, compute seconds and last write time of its parts."""
        out: dict[str, dict] = {}
        for proof in self.proofs():
            if not proof.invocation:
                continue
            rec = out.setdefault(proof.invocation, {"samples": 0, "compute_s": 0.0, "last": "",
                                                    "parts": 0})  # fmt: skip
            rec["samples"] += proof.rows
            rec["compute_s"] += proof.compute_s
            rec["last"] = max(rec["last"], proof.written)
            rec["parts"] += 1
        return out

    # ------------------------------------------------------------ the record of invocations

    def start_invocation(self, inv: str, executor: str) -> tuple[dict, dict]:
        """`meta.json` read back with a new invocation `inv` appended as running, after
        settling the ones whose process is gone (`settle_killed`); `(meta, its record)`.
        Called under the lock; the caller writes the meta. A damaged `meta.json` is kept
        aside; an invocation whose parts are on disk but which the record does not list
        (a damaged, missing or truncated record) is listed again from its part proofs
        (`recover_invocations`), with a one-line warning."""
        problem = self.meta_problem()
        meta = self.read_meta() if problem is None else {}
        self.recover_invocations(meta, problem)
        self.settle_killed(meta)
        record = {"id": inv, "pid": os.getpid(), "host": socket.gethostname(),
                  "executor": executor, "start_time": now_iso(), "state": "running",
                  "samples_run": 0, "wall_time_s": 0.0}  # fmt: skip
        meta.setdefault("invocations", []).append(record)
        return meta, record

    def recover_invocations(self, meta: dict, problem: str | None) -> None:
        """List again, in `meta`, every invocation that wrote a part on disk and that its
        record of invocations lacks; `problem`: why `meta.json` was unreadable (it is then
        kept aside as `meta.json.damaged-TIME`). Warns in one line when it does anything.

        A recovered invocation has state `recovered`: its id, its pid and start time (the
        id is `PID-NANOSECONDS` at its start), its last part's write time, its samples and
        compute seconds. How it ended, its host and executor, and any invocation whose
        parts were all replaced since, are not known.
        """
        records = self.invocation_records()
        invs = meta.setdefault("invocations", [])
        known = {i["id"] for i in invs}
        lost = {k: v for k, v in records.items() if k not in known}
        aside = self.set_aside_meta() if problem is not None else None
        if not lost and aside is None:
            return
        for inv, rec in lost.items():
            pid, _, ns = inv.partition("-")
            start = (datetime.fromtimestamp(int(ns) / 1e9, UTC).isoformat()
                     if ns.isdigit() else rec["last"])  # fmt: skip
            wall = (datetime.fromisoformat(rec["last"]) - datetime.fromisoformat(start)
                    ).total_seconds() if rec["last"] and start else 0.0  # fmt: skip
            invs.append({"id": inv, "pid": int(pid) if pid.isdigit() else None, "host": None,
                         "executor": None, "start_time": start, "end_time": rec["last"],
                         "state": "recovered", "samples_run": rec["samples"],
                         "compute_s": rec["compute_s"], "wall_time_s": max(wall, 0.0)})  # fmt: skip
        invs.sort(key=lambda i: _when(i.get("start_time")))
        if aside is not None:
            what = f"{self.meta_path} is damaged ({problem}); it is kept as {aside.name}, and"
        elif not self.meta_path.is_file():
            what = f"{self.meta_path} is missing;"
        else:
            what = f"{self.meta_path} does not list every invocation that wrote a part;"
        parts = sum(r["parts"] for r in lost.values())
        print(
            f"iblf: warning: {what} the record of {len(lost)} earlier invocation(s) is "
            f"rebuilt from the proofs of their {parts} part(s) on disk",
            file=sys.stderr,
        )
        meta["rebuilt"] = {"time": now_iso(), "problem": problem or "missing invocations",
                           "kept_as": aside.name if aside else None,
                           "recovered": sorted(lost)}  # fmt: skip

    def settle_killed(self, meta: dict) -> None:
        """Invocations recorded as running whose process is gone (we hold the lock now):
        mark them killed and recover their samples and time from the proofs of the parts
        they wrote."""
        records = None
        for inv in meta.get("invocations", []):
            if inv.get("state") != "running":
                continue
            records = records if records is not None else self.invocation_records()
            rec = records.get(inv["id"], {"samples": 0, "compute_s": 0.0, "last": ""})
            inv.update(state="killed", samples_run=rec["samples"], compute_s=rec["compute_s"],
                       end_time=rec["last"] or inv["start_time"])  # fmt: skip
            if rec["last"]:
                t0 = datetime.fromisoformat(inv["start_time"])
                inv["wall_time_s"] = (datetime.fromisoformat(rec["last"]) - t0).total_seconds()
            else:
                inv["wall_time_s"] = 0.0

    def reconcile_invocations(self, meta: dict) -> None:
        """Every finished invocation's samples and compute time as its parts credit them (a
        Dask worker may write a part that its client never heard of: an interrupted client,
        a worker that finished after the client left)."""
        records = self.invocation_records()
        for inv in meta.get("invocations", []):
            if inv.get("state") == "running":
                continue
            rec = records.get(inv["id"], {"samples": 0, "compute_s": 0.0})
            inv.update(samples_run=rec["samples"], compute_s=rec["compute_s"])


@dataclass(frozen=True)
class ConfigEdit:
    """`config.toml` was changed after its parts were written (`Store.config_edit`)."""

    store: Store
    parts: int
    written: str  # the fingerprint every part proves
    now: str  # config.toml's
    text: str | None  # the config that wrote them, as `meta.json` keeps it (if it does)

    def restore_line(self) -> str | None:
        """A shell line that puts the config that wrote the parts back (from
        `meta.json`'s copy), or None when `meta.json` holds none."""
        if self.text is None:
            return None
        from iblf_jax.files import shell_line

        code = ("import json, pathlib, sys; d = pathlib.Path(sys.argv[1]); "
                "(d / 'config.toml').write_text(json.loads((d / 'meta.json')"
                ".read_text('utf-8'))['config_toml'], 'utf-8')")  # fmt: skip
        return shell_line([sys.executable, "-c", code, self.store.out])

    def describe(self) -> str:
        """One line: what changed, and how to put it back."""
        store = self.store
        head = (f"{store.config_path} was changed after its parts were written: the "
                f"{self.parts} part(s) all prove the config with SHA-256 {self.written[:12]}, "
                f"config.toml's is {self.now[:12]}")  # fmt: skip
        if self.text is not None:
            head += f" ({config_diff(self.text, store.read_config_text(), ('written', 'now'))})"
        from iblf_jax.files import shell_line

        resume = shell_line(["iblf", "sweep", "CONFIG", "--resume", "--out", store.out])
        back = f"`{resume}` with the config the sweep was run with puts it back"
        if self.text is not None:
            back = f"put it back with `{self.restore_line()}` (meta.json keeps it), or {back}"
        return (f"{head}; {back}; --overwrite starts the sweep again under the edited "
                "config")  # fmt: skip


def config_diff(old: str, new: str, names: tuple[str, str] = ("on disk", "vs now")) -> str:
    """The lines that differ between two config texts, briefly: `names` label the lines
    only in `old` and those only in `new`."""
    a = [line for line in old.splitlines() if line.strip()]
    b = [line for line in new.splitlines() if line.strip()]
    gone = [line for line in a if line not in b]
    added = [line for line in b if line not in a]
    return f"{names[0]} {gone[:4]} {names[1]} {added[:4]}"


def _when(iso) -> datetime:
    """An ISO time as a datetime for sorting (the earliest possible when not known)."""
    try:
        return datetime.fromisoformat(iso)
    except (TypeError, ValueError):
        return datetime.min.replace(tzinfo=UTC)


def _is_record(inv) -> bool:
    """An invocation's record: a JSON object with an `id` (a string, or null: not known)."""
    return isinstance(inv, dict) and "id" in inv and isinstance(inv["id"], str | None)


def data_checksum(table) -> str:
    """SHA-256 over every column of a pyarrow table, in order: its name, its type, its
    values and its nulls (the same before writing and after reading back)."""
    h = hashlib.sha256()
    for name, column in zip(table.column_names, table.columns, strict=True):
        h.update(f"{name}\0{column.type}\0".encode())
        values = column.to_numpy(zero_copy_only=False)
        if values.dtype == object:
            h.update("\0".join("\1" if v is None else str(v) for v in values).encode())
        else:
            h.update(np.ascontiguousarray(values).tobytes())
        h.update(np.asarray(column.is_null()).tobytes())
    return h.hexdigest()


def now_iso() -> str:
    return datetime.now(UTC).isoformat()


def new_invocation_id() -> str:
    return f"{os.getpid()}-{time.time_ns()}"


@contextlib.contextmanager
def owned_output(out: str | Path, patterns: tuple[str, ...], overwrite: bool, cmd: str,
                 what: str, resume_hint: str = "") -> Iterator[Path]:  # fmt: skip
    """`with owned_output(...) as out:` the folder is this process's, prepared for `cmd`.

    The owner lock (`Store.lock`, refusing a second writer with a line that names the
    owner) is taken before anything is written or deleted and held to the end of the
    block. A folder without a lock file is checked first, so that a refused command
    creates nothing; the checks are repeated under the lock.
    """
    store = Store(out)
    if not store.lock_path.exists():
        check_output(store.out, patterns, overwrite, cmd, resume_hint)
    with store.lock(what):
        yield prepare_output(out, patterns, overwrite, cmd, resume_hint)
