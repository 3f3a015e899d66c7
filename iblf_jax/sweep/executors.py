"""How chunks are executed: in this process, or on a Dask cluster.

Both executors take `ChunkTask`s (plain data) and yield an `Outcome` as each part is
written, in completion order, in the spirit of `concurrent.futures.as_completed`. The
jitted rollout is built where the task runs, never shipped. `call(fn, *args)` runs one
function where the chunks run and returns its result (the step-size audit: a Dask
sweep's client computes nothing).

- `LocalExecutor` runs the chunks one after another on this process's devices, in a
  background thread, so that the main thread stays responsive to Ctrl-C at any moment.
- `DaskExecutor` submits one task per chunk (key: `ChunkTask.key`, which names the
  part) to a running scheduler (`--scheduler tcp://HOST:PORT`) or to a `LocalCluster`
  of N single-threaded worker processes (`--scheduler local:N`). A worker that dies
  mid-chunk has its task re-run elsewhere by Dask (a part is written atomically, and a
  re-run that finds a valid part reuses it); a task that raises is retried
  `retries` times, then reported as failed while the other chunks go on.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import traceback
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from iblf_jax.errors import IblfError
from iblf_jax.schema.execution import parse_scheduler

# The task function both executors run, looked up here at each call: the package has no
# test hook of its own; a test wraps `executors.execute` (tests/faults.py).
from iblf_jax.sweep.chunks import ChunkResult, ChunkTask, execute


@dataclass(frozen=True)
class Outcome:
    task: ChunkTask
    result: ChunkResult | None  # None when the task failed
    error: str = ""


def _one_line(err: BaseException) -> str:
    text = f"{type(err).__name__}: {err}".strip()
    return text.splitlines()[0][:300] if text else type(err).__name__


class LocalExecutor:
    """Run chunks in this process, one at a time, on every local device."""

    name = "local"

    def __init__(self):
        self._stop = threading.Event()

    def run(self, tasks: Iterable[ChunkTask]) -> Iterator[Outcome]:
        done: queue.Queue = queue.Queue(maxsize=1)
        finished = object()

        def work():
            try:
                for task in tasks:
                    if self._stop.is_set():
                        break
                    try:
                        out = Outcome(task, execute(task))
                    except Exception as err:  # a failing chunk is an outcome, not a crash
                        out = Outcome(task, None, _one_line(err))
                        if os.environ.get("IBLF_DEBUG"):
                            traceback.print_exc()
                    done.put(out)
            except BaseException as err:  # KeyboardInterrupt, SystemExit: the caller's
                done.put(err)
            finally:
                done.put(finished)

        thread = threading.Thread(target=work, name="iblf-sweep", daemon=True)
        thread.start()
        try:
            while True:
                try:  # a short timeout keeps the main thread responsive to signals
                    item = done.get(timeout=0.2)
                except queue.Empty:
                    continue
                if item is finished:
                    break
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            self._stop.set()  # interrupted or closed: the worker stops before its next chunk

    def call(self, fn, *args):
        """`fn(*args)`, here."""
        return fn(*args)

    def close(self) -> None:
        self._stop.set()


def worker_environment(threads: int) -> dict[str, str]:
    """XLA settings for a worker with `threads` cores: its devices and threads follow them."""
    return {
        "IBLF_CPU_DEVICES": str(max(1, threads)),
        "XLA_FLAGS": f"--xla_force_host_platform_device_count={max(1, threads)}",
        "OMP_NUM_THREADS": str(max(1, threads)),
    }


def execute_on_worker(task: ChunkTask) -> ChunkResult:
    """A chunk on a Dask worker: the worker's process is ours to set up (`iblf_jax.setup`:
    float64, and its CPU devices when its environment does not say), then `execute`."""
    from iblf_jax.process import setup

    setup()
    return execute(task)


def call_on_worker(fn, *args):
    """`fn(*args)` on a Dask worker, its process set up as for a chunk."""
    from iblf_jax.process import setup

    setup()
    return fn(*args)


CONNECT_TIMEOUT = "20s"  # how long a scheduler address is tried before the run is refused


class DaskExecutor:
    """Run chunks as Dask tasks; results and parts land in the shared result folder."""

    name = "dask"

    def __init__(self, scheduler: str, *, retries: int = 2, window: int | None = None,
                 where: str = "--scheduler"):  # fmt: skip
        try:
            import distributed
        except ImportError:
            raise IblfError(
                "--scheduler needs Dask distributed: pip install 'iblf-jax[dask]'"
            ) from None
        kind, value = parse_scheduler(scheduler, where)
        self.retries = retries
        self._cluster = None
        if kind == "local":
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
            env = worker_environment(max(1, cores // value))
            self._cluster = distributed.LocalCluster(
                n_workers=value, threads_per_worker=1, processes=True, env=env,
                dashboard_address=None, silence_logs=logging.ERROR,
            )  # fmt: skip
            self.client = distributed.Client(self._cluster)
        else:
            try:
                self.client = distributed.Client(value, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError) as err:
                raise IblfError(f"{where} {value}: cannot connect ({err})") from None
        self.window = window
        self.address = self.client.scheduler.address

    def _in_flight(self) -> int:
        if self.window:
            return self.window
        workers = len(self.client.scheduler_info().get("workers", {})) or 1
        return max(8, 4 * workers)

    def run(self, tasks: Iterable[ChunkTask]) -> Iterator[Outcome]:
        from distributed import as_completed

        pending = iter(tasks)
        futures = {}

        def submit_next() -> bool:
            task = next(pending, None)
            if task is None:
                return False
            fut = self.client.submit(execute_on_worker, task, key=task.key, pure=False,
                                     retries=self.retries)  # fmt: skip
            futures[fut.key] = task
            ac.add(fut)
            return True

        ac = as_completed()
        for _ in range(self._in_flight()):
            if not submit_next():
                break
        for fut in ac:
            task = futures.pop(fut.key)
            try:
                result = fut.result()
                out = Outcome(task, result)
            except Exception as err:  # the task raised on every try, or its workers died
                out = Outcome(task, None, _one_line(err))
            fut.release()
            submit_next()
            yield out

    def call(self, fn, *args):
        """`fn(*args)` on a worker (retried as a chunk is); its result, here."""
        fut = self.client.submit(call_on_worker, fn, *args, pure=False, retries=self.retries)
        try:
            return fut.result()
        finally:
            fut.release()

    def close(self) -> None:
        """Close the client and a cluster of our own (idempotent)."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        try:
            self.client.close()
        finally:
            if self._cluster is not None:
                self._cluster.close()


def make_executor(scheduler: str | None, retries: int = 2, where: str = "--scheduler"):
    """`None` -> in-process; otherwise a Dask executor for the address or `local:N`
    (`where` names the setting it came from in messages)."""
    if scheduler is None:
        return LocalExecutor()
    return DaskExecutor(scheduler, retries=retries, where=where)
