"""A figure process started before JAX: `iblf simulate`'s figures cost no import time.

Importing matplotlib and pandas and a process's first draw (its text metrics and the
mathtext parser) take about 1 s, in a command whose rollout takes about 1 s once it is
compiled. So `iblf simulate` forks this helper once its config is checked and before
the process set-up imports JAX. The helper imports what drawing needs and draws a small
figure on the machine's other core while the command imports JAX and runs; then it draws
the run's figures from the trajectory file the command wrote (`report.single_run_figures`,
the same PNG files, byte for byte, as drawing them in the command's own process:
`tests/test_drawer.py`).

- **Only where forking is safe:** the console command on Linux, with at least two cores,
  before JAX (or any thread of its) exists, and a config of the built-in plants and
  controllers (the one already read; a user's plant would import JAX in the helper too).
- **Never a lost figure.** A helper that is gone, fails, or takes longer than a minute
  and a millisecond per trajectory row is ended, and the command draws the figures itself.
- **Nothing of its own on the terminal, nothing half-written.** The helper's output goes
  to /dev/null. Ctrl-C and SIGTERM end it quietly (a signal the command ignores, it
  ignores), removing the figure file it was writing; the command's end ends it, however
  that comes (the kernel sends it SIGTERM); a figure's temporary file a killed helper
  left is removed when the command reaps it.
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import time
from pathlib import Path

# The longest wait for the helper's figures before drawing them here: a minute, and a
# millisecond more per trajectory row (the paper's 40 s run: 4001 rows, drawn in ~1.5 s).
WAIT_S, WAIT_PER_ROW_S = 60.0, 1e-3
END_S = 2.0  # how long the helper has to end on SIGTERM before SIGKILL
PR_SET_PDEATHSIG = 1  # prctl(2): the signal a process gets when its parent ends


class Drawer:
    """The command's end of a helper process (`start`)."""

    def __init__(self, pid: int, cfg, requests, replies) -> None:
        self.pid, self.cfg, self._requests, self._replies = pid, cfg, requests, replies
        self._pending: Path | None = None  # the folder of a request not yet answered

    def draw(self, trajectory: Path, cfg, out: Path, rows: int = 0) -> list[Path] | None:
        """Have the helper draw `cfg`'s figures from `trajectory` (of `rows` rows) into
        `out`; None when it could not (the caller then draws them)."""
        if cfg is not self.cfg or self._requests is None:
            return None
        self._pending = Path(out)
        try:
            self._requests.write(json.dumps({"trajectory": str(trajectory), "out": str(out)}))
            self._requests.write("\n")
            self._requests.flush()
            wait = WAIT_S + WAIT_PER_ROW_S * rows
            ready, _, _ = select.select([self._replies], [], [], wait)
            reply = json.loads(self._replies.readline() or "{}") if ready else {}
        except (OSError, ValueError):  # the helper is gone (a broken pipe, a cut reply)
            reply = {}
        if "drawn" not in reply:
            self.close()
            return None
        self._pending = None
        return [Path(p) for p in reply["drawn"]]

    def close(self) -> None:
        """End the helper and reap it: SIGTERM (it removes the file it was writing), then
        SIGKILL after `END_S`; a figure's temporary file it left is removed."""
        for pipe in (self._requests, self._replies):
            try:
                if pipe is not None:
                    pipe.close()
            except OSError:
                pass
        self._requests = self._replies = None
        if self.pid:
            _end(self.pid)
            self.pid = 0
        if self._pending is not None:  # killed mid-draw: `write_atomic`'s files of a figure
            for tmp in self._pending.glob(".*.png.*.tmp"):
                tmp.unlink(missing_ok=True)
            self._pending = None


def _end(pid: int) -> None:
    """SIGTERM to the helper, SIGKILL if it has not ended within `END_S`; reaped."""
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    deadline = time.monotonic() + END_S
    while True:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            return
        if done:
            return
        if time.monotonic() > deadline:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:
                pass
            return
        time.sleep(0.01)


def can_fork() -> bool:
    """Linux, two cores or more, and no JAX yet in this process (so no thread of its)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    return sys.platform.startswith("linux") and cores >= 2 and "jax" not in sys.modules


def start(cfg) -> Drawer | None:
    """Fork a helper that will draw `cfg`'s figures; None where that is not safe."""
    if not can_fork():
        return None
    to_helper, from_command = os.pipe()
    from_helper, to_command = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    command = os.getpid()
    # Blocked across the fork, so the helper never runs the command's handlers (its own
    # are set before they are unblocked there; a signal pending in the command stays there).
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, _ENDING)
    pid = os.fork()
    if pid == 0:  # the helper: it never returns, and never runs the command's exit code
        code = 1
        try:
            _own_signals(command, blocked)
            os.close(from_command)
            os.close(from_helper)
            _serve(cfg, os.fdopen(to_helper, "r"), os.fdopen(to_command, "w"))
            code = 0
        finally:
            os._exit(code)
    signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    os.close(to_helper)
    os.close(to_command)
    return Drawer(pid, cfg, os.fdopen(from_command, "w"), os.fdopen(from_helper, "r"))


_ENDING = {signal.SIGINT, signal.SIGTERM}  # Ctrl-C, a scheduler's or the command's end


class _Ended(BaseException):
    """The helper was told to end: `write_atomic` removes the file it was writing."""


def _ended(signum, frame) -> None:
    raise _Ended


def _own_signals(command: int, blocked) -> None:
    """The helper's signals: Ctrl-C and SIGTERM end it (one the command ignores, it
    ignores), as does the command's end (SIGTERM from the kernel, however it ends)."""
    import ctypes

    for signum in _ENDING:
        if signal.getsignal(signum) is not signal.SIG_IGN:
            signal.signal(signum, _ended)
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    if os.getppid() != command:  # the command ended before the line above
        os._exit(0)


def _quiet() -> None:
    """The helper's terminal: none."""
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    os.dup2(null, 2)
    os.close(null)


def _warm() -> None:
    """Import what drawing needs and draw once: the first draw of a process builds its
    text metrics and the mathtext parser."""
    import io

    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401

    from iblf_jax import report

    fig, ax = report.subplots(figsize=(3, 2), margins={})
    ax.plot([0.0, 1.0], [0.0, 1.0])
    ax.set(xlabel="t (s)", ylabel="$z_1$", title="warm")
    fig.savefig(io.BytesIO(), format="png", dpi=30)


def _serve(cfg, requests, replies) -> None:
    """Warm up, then draw each request's figures until the command closes the pipe."""
    _quiet()
    _warm()
    import pandas as pd

    from iblf_jax import report

    for line in requests:
        request = json.loads(line)
        try:
            traj = pd.read_parquet(request["trajectory"])
            drawn = report.single_run_figures(traj, cfg, Path(request["out"]))
            reply = {"drawn": [str(p) for p in drawn]}
        except Exception as err:  # the command draws them itself, and meets the error
            reply = {"error": f"{type(err).__name__}: {err}"}
        replies.write(json.dumps(reply) + "\n")
        replies.flush()
