"""Fault injection for the tests: a wrapper of the chunk task, never in the package.

`IBLF_TEST_HOOKS` names a JSON file read before each chunk. Keys: `delay_s` (sleep before
each chunk), `raise_at` (parts whose task always raises), `exit_at` (parts whose first
worker dies: `os._exit` once, remembered by creating the file `exit_marker`), `hold_at`
(parts that wait while the file `hold` exists), and two pauses outside the sweep:
`trial_pause` (a search waits after writing each trial) and `simulate_pause` (`iblf
simulate` waits holding its folder, before it runs), each until the file it names exists
(at most 300 s). Unset, nothing happens.

`install()` wraps the task function the executors run (`executors.execute`), the
search's trial writer (`search.trials.write_trial`) and the simulation's writer
(`run.simulate_into`), the functions the package calls through their modules; in a CLI
process `install_cli()` does it when a command starts (inside `cli.main`, so that a
Ctrl-C meets the command's own handling), and a Dask worker does it through this file
as its preload (`dask_setup`).
"""

from __future__ import annotations

import functools
import json
import os
import time
from pathlib import Path

PATH = Path(__file__).resolve()


def _hooks() -> dict:
    path = os.environ.get("IBLF_TEST_HOOKS")
    if not path:
        return {}
    try:
        hooks = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    return hooks if isinstance(hooks, dict) else {}


def pause(key: str) -> None:
    """Wait while the file that the hook file names under `key` does not exist (300 s)."""
    until = _hooks().get(key)
    if not isinstance(until, str):
        return
    t0 = time.monotonic()
    while not Path(until).exists() and time.monotonic() - t0 < 300:
        time.sleep(0.05)


def apply(index: int) -> None:
    """The faults the hook file asks for at part `index`."""
    hooks = _hooks()
    if not hooks:
        return
    if index in hooks.get("raise_at", ()):
        raise RuntimeError(f"test hook: part {index} always raises")
    if index in hooks.get("exit_at", ()):
        try:  # exit once: the first worker to reach the part dies, its re-run succeeds
            fd = os.open(hooks["exit_marker"], os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            os.close(fd)
            os._exit(17)
        except FileExistsError:
            pass
    if index in hooks.get("hold_at", ()):
        while os.path.exists(hooks["hold"]):
            time.sleep(0.05)
    time.sleep(float(hooks.get("delay_s", 0.0)))


def wrap(execute):
    """`execute(task, ...)` with the faults of `task.index` first."""

    @functools.wraps(execute)
    def faulty(task, *args, **kwargs):
        apply(task.index)
        return execute(task, *args, **kwargs)

    faulty.faulty = True
    return faulty


def _paused(function, key: str, after: bool):
    @functools.wraps(function)
    def paused(*args, **kwargs):
        if not after:
            pause(key)
        result = function(*args, **kwargs)
        if after:
            pause(key)
        return result

    paused.faulty = True
    return paused


def install() -> None:
    """Wrap the task function of this process's executors and the search's and the
    simulation's writers (once)."""
    from iblf_jax import run
    from iblf_jax.search import trials
    from iblf_jax.sweep import executors

    if not getattr(executors.execute, "faulty", False):
        executors.execute = wrap(executors.execute)
    if not getattr(trials.write_trial, "faulty", False):
        trials.write_trial = _paused(trials.write_trial, "trial_pause", after=True)
    if not getattr(run.simulate_into, "faulty", False):
        run.simulate_into = _paused(run.simulate_into, "simulate_pause", after=False)


def install_cli() -> None:
    """Have every `iblf` command of this process `install()` first; with
    `IBLF_TEST_STARTED` set, the file it names is created once `cli.main` has its
    start-up signal handling (when it reads its arguments), so a test can time a signal
    from there instead of from the process start (which a loaded machine delays)."""
    from iblf_jax import cli

    started = os.environ.get("IBLF_TEST_STARTED")
    if started:
        parser = cli._parser

        def announcing():
            Path(started).touch()
            return parser()

        cli._parser = announcing

    def installing(command):
        def run(args):
            install()
            return command(args)

        return run

    for name, command in list(cli.COMMANDS.items()):
        cli.COMMANDS[name] = installing(command)


def dask_setup(worker) -> None:
    """Dask's preload hook: a worker started with this file as its preload has the faults."""
    install()


def worker_preload_env() -> dict[str, str]:
    """Environment that makes the Dask workers a process starts preload this file."""
    return {"DASK_DISTRIBUTED__WORKER__PRELOAD": json.dumps([str(PATH)])}
