"""The sharded batched solve equals the one-device solve (4 forced CPU devices).

XLA's device count is fixed when JAX starts, so the check runs in a fresh interpreter
with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` set before the import.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import lexisg_jax as lx
from lexisg_jax import experiments as ex
from lexisg_jax.experiments.sharding import sharded_optimize, sharded_solve_and_score

assert len(jax.devices()) == 4, jax.devices()
scenes = ex.make_scenes(6, (5, 8), seed=3, progress=False)   # 6 scenes: padded to 8 over 4 devices
one = ex.solve_and_score(scenes)
four = sharded_solve_and_score(scenes)
for name in ("ate_rmse", "ate_initial", "initial_cost", "final_cost"):
    a, b = np.asarray(getattr(one, name)), getattr(four, name)
    assert a.shape == b.shape == (6,), (name, a.shape, b.shape)
    assert np.all(np.abs(a - b) <= 1e-12 * np.maximum(1.0, np.abs(a))), (name, a, b)
for name in ("iterations", "converged", "status"):
    assert np.array_equal(np.asarray(getattr(one, name)), getattr(four, name)), name
assert bool(np.all(four.converged))

graphs = ex.build_graphs(scenes)
solved1, info1 = lx.optimize(graphs)
solved4, info4 = sharded_optimize(graphs)
d = np.abs(np.asarray(solved1.poses.wxyz_xyz_logs) - solved4.poses.wxyz_xyz_logs).max()
assert d <= 1e-12, d
assert np.array_equal(np.asarray(info1.iterations), info4.iterations)
print("max pose difference", d)
"""


def test_sharded_solve_equals_one_device():
    # single-threaded Eigen: with forced host devices XLA:CPU's shared Eigen pool can wedge
    # on vmapped while loops (seen as a hang with every thread asleep)
    flags = "--xla_force_host_platform_device_count=4 --xla_cpu_multi_thread_eigen=false"
    # NPROC: XLA's CPU client pool gets more threads than devices (a pool of one thread per
    # core can hang: every thread waits inside a device's while loop)
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", NPROC="8")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "max pose difference" in out.stdout
