"""The batched solve+score of many scenes sharded over 1, 2 and 4 host devices.

Run from the repository root:

    python benchmarks/sharding.py                        # 64 scenes of 12-24 rooms
    python benchmarks/sharding.py --scenes 128 --repeats 7 --out benchmarks/results/sharding.md

For each device count ``d`` a fresh interpreter starts with
``XLA_FLAGS=--xla_force_host_platform_device_count=d`` (XLA fixes the device count at start),
draws the same SIMULATED scenes (:func:`lexisg_jax.experiments.make_scenes`, fixed seed) and
times :func:`lexisg_jax.experiments.sharding.sharded_solve_and_score` over a ``d``-device
mesh: the first call (compile included) and the median and minimum of ``--repeats`` warm
calls, float64. It also checks that the scores equal the 1-device ones (max difference of
ATE and final cost). Forced host devices share the machine's cores: on a CPU this shows the
sharding's overhead and how XLA splits one process's threads, not the speed-up of real
separate devices. Every run sets ``--xla_cpu_multi_thread_eigen=false``: with several forced
host devices, XLA:CPU's shared Eigen thread pool can wedge on these vmapped while loops (a
2-device run of 64 scenes hung with every thread asleep without it). On the 2-core
development VM a 2-device run still hangs with the flag (in ``device_get`` of the result,
every thread asleep), so ``--devices 1 4`` is what was measured there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from lexisg_jax import experiments as ex
from lexisg_jax.experiments.sharding import sharded_solve_and_score

scenes_n, lo, hi, repeats = (int(a) for a in sys.argv[1:5])
scenes = ex.make_scenes(scenes_n, (lo, hi), seed=0, progress=False)
t0 = time.perf_counter()
out = sharded_solve_and_score(scenes)
first = time.perf_counter() - t0
times = []
for _ in range(repeats):
    t0 = time.perf_counter()
    sharded_solve_and_score(scenes)
    times.append(time.perf_counter() - t0)
print(json.dumps(dict(devices=len(jax.devices()), first=first, median=statistics.median(times), min=min(times),
                      ate=np.asarray(out.ate_rmse).tolist(), cost=np.asarray(out.final_cost).tolist(),
                      iterations=int(np.asarray(out.iterations).max()), converged=bool(np.all(out.converged)))))
"""


def run(devices: int, args) -> dict:
    flags = f"--xla_force_host_platform_device_count={devices} --xla_cpu_multi_thread_eigen=false"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-c", CHILD, str(args.scenes), str(args.rooms[0]), str(args.rooms[1]), str(args.repeats)]
    out = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, check=True, timeout=1800)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=64)
    p.add_argument("--rooms", type=int, nargs=2, default=(12, 24))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--devices", type=int, nargs="+", default=(1, 2, 4))
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    load0 = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else ["?"] * 3
    rows = [run(d, args) for d in args.devices]
    load1 = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else ["?"] * 3
    import numpy as np

    base = rows[0]
    lines = [
        f"`python benchmarks/sharding.py --scenes {args.scenes} --rooms {args.rooms[0]} {args.rooms[1]} "
        f"--repeats {args.repeats}`; {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load average {' '.join(load0)} before, {' '.join(load1)} after (shared machine); float64; "
        f"{args.scenes} simulated scenes, all converged: {all(r['converged'] for r in rows)}.",
        "",
        "| host devices | first call (s, compile incl.) | warm median (s) | warm min (s) | median vs 1 device "
        "| max diff ATE / cost vs 1 device |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        d_ate = np.abs(np.subtract(r["ate"], base["ate"])).max()
        d_cost = np.abs(np.subtract(r["cost"], base["cost"])).max()
        lines.append(f"| {r['devices']} | {r['first']:.1f} | {r['median']:.3f} | {r['min']:.3f} | "
                     f"{r['median'] / base['median']:.2f}x | {d_ate:.1e} / {d_cost:.1e} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text("# Sharded batched solve over host devices\n\n" + text)


if __name__ == "__main__":
    main()
