"""`iblf simulate`'s figure process (`iblf_jax/drawer.py`).

The helper, forked by a process that has not imported JAX, draws the same PNG files,
byte for byte, as `report.single_run_figures` in this process, while its parent imports
none of JAX, matplotlib or pandas; a helper killed, or failing on a missing trajectory,
makes `draw` answer None (the command then draws itself) and is reaped; the command,
killed by SIGTERM while its helper lives, leaves no process behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from iblf_jax import report
from iblf_jax.config import load_config

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs/case1_paper.toml"
FIGURES = sorted(f"{name}.png" for name in report.FIGURES)

# The helper's own conditions but JAX (this process has it; the probes do not).
FORKS = sys.platform.startswith("linux") and len(os.sched_getaffinity(0)) >= 2
pytestmark = pytest.mark.skipif(not FORKS, reason="the helper needs Linux and two cores")

PROBE = r"""
import json, os, signal, sys
from pathlib import Path
from iblf_jax import drawer
from iblf_jax.config import load_config
config, traj, out, mode = sys.argv[1:]
cfg = load_config(config)
helper = drawer.start(cfg)
pid = helper.pid
if mode == "killed":
    os.kill(pid, signal.SIGKILL)
if mode == "pending":  # killed while drawing: what write_atomic had begun is removed
    Path(out).mkdir(parents=True)
    (Path(out) / ".weights.png.0123456789ab.tmp").write_bytes(b"half a figure")
    helper._pending, drawn = Path(out), None
else:
    drawn = helper.draw(Path(traj if mode != "missing" else out + "/missing.parquet"), cfg,
                        Path(out))
helper.close()
try:
    os.kill(pid, 0)
    reaped = False
except ProcessLookupError:
    reaped = True
print(json.dumps({"drawn": None if drawn is None else sorted(p.name for p in drawn),
                  "heavy": sorted(m for m in ("jax", "matplotlib", "pandas") if m in sys.modules),
                  "reaped": reaped}))
"""


def trajectory(cfg) -> pd.DataFrame:
    """A made-up trajectory with the columns of `run.trajectory_table` (figures only)."""
    t = np.linspace(0.0, cfg.simulation.t_final, 401)
    n, learned = cfg.plant_model.order, cfg.plant_model.learned
    names = ["t", *(f"x{i}" for i in range(1, n + 1)), "u", "yd",
             *(f"z{i}" for i in range(1, n + 2)),
             *(f"{a}{i}" for i in range(1, n + 1) for a in ("alpha", "f", "fhat")),
             *(f"alpha{i}d" for i in range(1, n + 1)),
             *(f"theta{i}_norm" for i in learned)]  # fmt: skip
    return pd.DataFrame(
        {c: t if c == "t" else np.sin(t * (k + 1)) * 0.1 for k, c in enumerate(names)}
    )


def probe(tmp_path, mode):
    cfg = load_config(CONFIG)
    traj = tmp_path / "trajectory.parquet"
    trajectory(cfg).to_parquet(traj, index=False)
    out = tmp_path / "helper"
    done = subprocess.run([sys.executable, "-c", PROBE, str(CONFIG), str(traj), str(out), mode],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return cfg, traj, out, json.loads(done.stdout)


def test_the_helper_draws_the_same_files_while_its_parent_imports_nothing_heavy(tmp_path):
    cfg, traj, out, seen = probe(tmp_path, "draw")
    assert seen == {"drawn": FIGURES, "heavy": [], "reaped": True}
    here = tmp_path / "here"
    report.single_run_figures(pd.read_parquet(traj), cfg, here)
    for name in FIGURES:
        assert (out / name).read_bytes() == (here / name).read_bytes(), name


@pytest.mark.parametrize("mode", ["killed", "missing", "pending"])
def test_a_helper_that_cannot_draw_says_so_and_is_reaped(tmp_path, mode):
    _, _, out, seen = probe(tmp_path, mode)
    assert seen == {"drawn": None, "heavy": [], "reaped": True}
    assert not any(out.glob("*.png")) and not any(out.glob(".*"))


def test_sigterm_to_the_command_leaves_no_helper(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env["IBLF_CACHE_DIR"] = "off"
    exe = Path(sys.executable).with_name("iblf")
    proc = subprocess.Popen([str(exe), "simulate", str(CONFIG), "--out", str(tmp_path / "run")],
                            env=env, cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    deadline = time.monotonic() + 120
    while not children.read_text().split() and time.monotonic() < deadline:
        time.sleep(0.05)  # the helper is forked once the config is read
    assert children.read_text().split(), "no helper started"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and err.decode().strip().endswith("(SIGTERM)"), err
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)  # a process of the command's group is still there
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the helper outlived the command")
