"""Atomic file writes (a reader never sees half a file), output-folder checks, and the
command lines a result file prints (shell-quoted, writing beside the folder)."""

from __future__ import annotations

import fnmatch
import os
import secrets
import shlex
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import BinaryIO

from iblf_jax.errors import IblfError


def _temporary(path: Path) -> tuple[int, Path]:
    """A new temporary file beside `path`, created with mode 0666 so that the kernel
    applies the process's umask, as `open` would (the umask is never read or changed)."""
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue


LOCK = ".lock"  # the owner lock (`iblf_jax.sweep.store.Store.lock`): never ours to delete


def _shape_problem(out: Path) -> str | None:
    """Why `out` cannot be an output folder (a file in its place or above it), or None."""
    for parent in (out, *out.parents):
        if parent.exists() and not parent.is_dir():
            return f"output folder {str(out)!r}: {str(parent)!r} is a file, not a folder"
        if parent.exists():
            return None
    return None


def check_writable_dir(path: str | Path) -> Path:
    """Create `path` (and its parents) or raise a one-line `IblfError` saying why not."""
    path = Path(path)
    problem = _shape_problem(path)
    if problem:
        raise IblfError(problem)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise IblfError(f"output folder {str(path)!r}: cannot create it ({err.strerror})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise IblfError(f"output folder {str(path)!r}: not writable")
    return path


def write_atomic(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Write through `write(file)` to a temporary file beside `path`, then rename it.

    The file gets the permissions the umask allows (as `open` would give it).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _temporary(path)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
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


def _present(out: Path) -> list[Path]:
    """The files under `out` (symlinks included), its owner lock left out."""
    if not out.is_dir():
        return []
    return [p for p in out.rglob("*")
            if (p.is_file() or p.is_symlink()) and p != out / LOCK]  # fmt: skip


def check_output(out: str | Path, patterns: tuple[str, ...], overwrite: bool, cmd: str,
                 resume_hint: str = "") -> list[Path]:  # fmt: skip
    """The refusals of `prepare_output`, creating and deleting nothing; returns the files
    that `prepare_output` would remove. `resume_hint` adds a `--resume` alternative to the
    "not empty" refusal (for commands that can complete an interrupted run)."""
    out = Path(out)
    problem = _shape_problem(out)
    if problem:
        raise IblfError(problem)
    present = _present(out)
    if not present:
        return []
    if not overwrite:
        raise IblfError(f"{out} is not empty; {resume_hint}use --overwrite to replace what "
                         f"{cmd} wrote there")  # fmt: skip
    foreign = [str(p.relative_to(out)) for p in present if not _ours(p, out, patterns)]
    if foreign:
        raise IblfError(
            f"--overwrite: {out} holds files {cmd} did not write: {sorted(foreign)[:5]}; "
            "nothing was deleted"
        )
    return present


def prepare_output(out: str | Path, patterns: tuple[str, ...], overwrite: bool, cmd: str,
                   resume_hint: str = "") -> Path:  # fmt: skip
    """Make `out` ready for a command that writes the files matching `patterns`.

    An empty or missing folder is created. A non-empty one needs `overwrite`; then only
    the files the command writes (the `patterns`, relative to `out`) are removed, and a
    folder holding anything else is refused before anything is deleted. The owner lock
    `out/.lock` is neither counted nor removed.
    """
    out = check_writable_dir(out)
    present = check_output(out, patterns, overwrite, cmd, resume_hint)
    for p in present:
        p.unlink()
    for d in sorted((p for p in out.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        d.rmdir()
    return out


# ---------------------------------------------------------------- re-run lines


def beside(out: str | Path, suffix: str) -> Path:
    """The folder `NAME{suffix}` beside the folder `out`, never inside it: where a re-run
    line of a result file writes. `.`, `..` (and a trailing `/`) name the folder they
    resolve to, so `--out .` works as any folder does."""
    out = Path(out)
    base = out if out.name not in ("", ".", "..") else out.resolve()
    return base.parent / f"{base.name or 'root'}{suffix}"


def shell_line(words: Iterable[object]) -> str:
    """`words` as one shell command line: each quoted (`shlex.quote`) so that a path with
    a space, a quote or a non-ASCII letter pastes back as the same word."""
    return " ".join(shlex.quote(str(w)) for w in words)


def simulate_line(folder: str | Path, target: str | Path, params: Mapping[str, float],
                  names: Iterable[str]) -> str:  # fmt: skip
    """The `iblf simulate` line that re-runs one sample of the result folder `folder`
    alone (its `config.toml`, the `names` set to `params`) into `target`."""
    sets = [w for n in names for w in ("--set", f"{n}={float(params[n])!r}")]
    return shell_line(["iblf", "simulate", Path(folder) / "config.toml", "--out", target, *sets])
