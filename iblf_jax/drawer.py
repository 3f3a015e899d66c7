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
- **Never a lost figure.** A helper that is gone, fails, or takes longer than `WAIT_S` is
  ended, and the command draws the figures itself.
- **Nothing of its own on the terminal.** The helper's output goes to /dev/null and it
  ends quietly on Ctrl-C or SIGTERM; the command ends it when it ends, however it ends.
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
from pathlib import Path

WAIT_S = 300.0  # the longest wait for the helper's figures before drawing them here
PR_SET_PDEATHSIG = 1  # prctl(2): the signal a process gets when its parent ends


class Drawer:
    """The command's end of a helper process (`start`)."""

    def __init__(self, pid: int, cfg, requests, replies) -> None:
        self.pid, self.cfg, self._requests, self._replies = pid, cfg, requests, replies

    def draw(self, trajectory: Path, cfg, out: Path) -> list[Path] | None:
        """Have the helper draw `cfg`'s figures from `trajectory` into `out`; None when it
        could not (the caller then draws them)."""
        if cfg is not self.cfg or self._requests is None:
            return None
        try:
            self._requests.write(json.dumps({"trajectory": str(trajectory), "out": str(out)}))
            self._requests.write("\n")
            self._requests.flush()
            ready, _, _ = select.select([self._replies], [], [], WAIT_S)
            reply = json.loads(self._replies.readline() or "{}") if ready else {}
        except (OSError, ValueError):  # the helper is gone (a broken pipe, a cut reply)
            reply = {}
        if "drawn" not in reply:
            self.close()
            return None
        return [Path(p) for p in reply["drawn"]]

    def close(self) -> None:
        """End the helper (at once) and reap it."""
        for pipe in (self._requests, self._replies):
            try:
                if pipe is not None:
                    pipe.close()
            except OSError:
                pass
        self._requests = self._replies = None
        if self.pid:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                os.waitpid(self.pid, 0)
            except ChildProcessError:
                pass
            self.pid = 0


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
    pid = os.fork()
    if pid == 0:  # the helper: it never returns, and never runs the command's exit code
        code = 1
        try:
            os.close(from_command)
            os.close(from_helper)
            _serve(cfg, command, os.fdopen(to_helper, "r"), os.fdopen(to_command, "w"))
            code = 0
        finally:
            os._exit(code)
    os.close(to_helper)
    os.close(to_command)
    return Drawer(pid, cfg, os.fdopen(from_command, "w"), os.fdopen(from_helper, "r"))


def _quiet(command: int) -> None:
    """The helper's terminal: none; Ctrl-C and SIGTERM end it without a word, and so
    does the end of the command (process `command`), however it ends."""
    import ctypes

    for signum in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(signum) is not signal.SIG_IGN:  # one the command ignores: too
            signal.signal(signum, signal.SIG_DFL)
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != command:  # the command ended before the line above
        os._exit(0)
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


def _serve(cfg, command: int, requests, replies) -> None:
    """Warm up, then draw each request's figures until the command closes the pipe."""
    _quiet(command)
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
