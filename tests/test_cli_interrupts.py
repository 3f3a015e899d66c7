"""Ctrl-C inside a finalizer: the `iblf` command still ends at once, with 130 and one line.

Python cannot raise out of a `__del__`, a `gc.callbacks` entry (JAX registers
`_xla_gc_callback`, which runs at every collection) or a weakref callback: it prints
"Exception ignored in ..." with a traceback and drops the exception. A Ctrl-C whose
handler runs there must neither show that traceback nor be lost until the command ends.
Each case is made to happen, not waited for: the finalizer sends SIGINT to its own
process and runs bytecode, so the handler runs inside it. A `__del__` or gc callback
also runs to its end (the interrupt is deferred, not raised there: JAX's callback frees
device buffers); a weakref callback's interrupt is dropped quietly and sent again.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = r"""
import gc, os, signal, sys, time, weakref
signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal delivers it
sys.argv = ["iblf", "summarize", "unused"]
import iblf_jax.cli as cli  # installs the early handler of the `iblf` command

where, marker = os.environ["WHERE"], os.environ["MARKER"]
fired = []

def ctrl_c_here():
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(100_000):  # bytecode: Python runs the handler in this frame
        pass

def finished():  # the finalizer ran to its end: the interrupt did not cut it short
    open(os.environ["FINISHED"], "w").close()

class Finalized:
    def __del__(self):
        ctrl_c_here()
        finished()

class Target:
    pass

def gc_callback(phase, info):
    if phase == "start" and not fired:
        fired.append(1)
        ctrl_c_here()
        finished()

def command(args):
    if where == "gc":
        gc.callbacks.append(gc_callback)
        gc.collect()
    elif where == "del":
        Finalized()  # freed at once: its __del__ runs here
    else:
        target = Target()
        ref = weakref.ref(target, lambda r: ctrl_c_here())
        del target
    for _ in range(300):  # 30 s of work that the Ctrl-C must cut short
        time.sleep(0.1)
    open(marker, "w").close()

cli.COMMANDS["summarize"] = command
sys.exit(cli.main())
"""


@pytest.mark.parametrize("where", ["gc", "del", "weakref"])
def test_ctrl_c_inside_a_finalizer_ends_the_command_quietly(tmp_path, where):
    marker, finished = tmp_path / "ran-to-the-end", tmp_path / "finalizer-finished"
    env = {**os.environ, "WHERE": where, "MARKER": str(marker), "FINISHED": str(finished)}
    env.pop("IBLF_TEST_HOOKS", None)
    proc = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr == "iblf: interrupted\n"  # no "Exception ignored", no traceback
    assert not marker.exists(), "the interrupt waited for the command to end"
    if where != "weakref":  # a finalizer it recognises (JAX's gc callback) is not cut short
        assert finished.exists(), "the interrupt was raised inside the finalizer"
