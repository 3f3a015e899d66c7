"""Atomic file writes (a reader never sees half a file) and output-folder checks."""

from __future__ import annotations

import fnmatch
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


# Read once: `mkstemp` creates 0600 files, which a write then widens to what the umask allows.
FILE_MODE = 0o666 & ~_umask()


def check_writable_dir(path: str | Path) -> Path:
    """Create `path` (and its parents) or raise a one-line `ValueError` saying why not."""
    path = Path(path)
    for parent in (path, *path.parents):
        if parent.exists() and not parent.is_dir():
            raise ValueError(
                f"output folder {str(path)!r}: {str(parent)!r} is a file, not a folder"
            )
        if parent.exists():
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(
            f"output folder {str(path)!r}: cannot create it ({err.strerror})"
        ) from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(f"output folder {str(path)!r}: not writable")
    return path


def write_atomic(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Write through `write(file)` to a temporary file beside `path`, then rename it.

    The file gets the permissions the umask allows (as `open` would give it).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), FILE_MODE)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_atomic(path, lambda f: f.write(text.encode()))


def _ours(path: Path, root: Path, patterns: tuple[str, ...]) -> bool:
    """Does `path` match one of `patterns` (relative to `root`, `*` within one folder)?"""
    parts = path.relative_to(root).parts
    if path.name.startswith(".") and path.name.endswith(".tmp"):
        return True  # a temporary file of a killed write
    for pattern in patterns:
        pp = pattern.split("/")
        if len(pp) == len(parts) and all(map(fnmatch.fnmatchcase, parts, pp)):
            return True
    return False


def prepare_output(out: str | Path, patterns: tuple[str, ...], overwrite: bool, cmd: str) -> Path:
    """Make `out` ready for a command that writes the files matching `patterns`.

    An empty or missing folder is created. A non-empty one needs `overwrite`; then only
    the files the command writes (the `patterns`, relative to `out`) are removed, and a
    folder holding anything else is refused before anything is deleted.
    """
    out = check_writable_dir(out)
    present = [p for p in out.rglob("*") if p.is_file() or p.is_symlink()]
    if not present:
        return out
    if not overwrite:
        raise ValueError(f"{out} is not empty; use --overwrite to replace what {cmd} wrote there")
    foreign = [str(p.relative_to(out)) for p in present if not _ours(p, out, patterns)]
    if foreign:
        raise ValueError(
            f"--overwrite: {out} holds files {cmd} did not write: {sorted(foreign)[:5]}; "
            "nothing was deleted"
        )
    for p in present:
        p.unlink()
    for d in sorted((p for p in out.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        d.rmdir()
    return out
