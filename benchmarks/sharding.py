"""The batched solve+score of many scenes sharded over 1, 2 and 4 host devices.

Run from the repository root:

    python benchmarks/sharding.py                        # 64 scenes of 12-24 rooms
    python benchmarks/sharding.py --scenes 128 --repeats 7 --out benchmarks/results/sharding.md
    python benchmarks/sharding.py --scenes 16 --rooms 8 16 --mode forced --pool-threads 8

For each device count ``d`` a fresh interpreter starts with
``XLA_FLAGS=--xla_force_host_platform_device_count=d`` (XLA fixes the device count at start),
draws the same SIMULATED scenes (:func:`lexisg_jax.experiments.make_scenes`, fixed seed) and
times :func:`lexisg_jax.experiments.sharding.sharded_solve_and_score` over a ``d``-device
mesh: the first call (compile included) and the median and minimum of ``--repeats`` warm
calls, float64. It also checks that the scores equal the 1-device ones (max difference of
ATE and final cost). Forced host devices share the machine's cores: on a CPU this shows the
sharding's overhead and how XLA splits one process's threads, not the speed-up of real
separate devices. Every run sets ``--xla_cpu_multi_thread_eigen=false``.

``--mode forced`` (one interpreter, forced host devices) runs the devices on the thread
pool of XLA's CPU client, one thread per core by default. A device's LM while loop holds a
pool thread while it waits for its body, so with as many devices as threads every thread
waits and the call never returns: on a 2-core VM, 2 devices hang with the default pool and
finish with ``--pool-threads 8`` (``NPROC=8``). ``--mode processes`` starts one interpreter
per device instead, joined by ``jax.distributed.initialize`` on localhost (gloo collectives
gather the scores). A run that does not finish within ``--timeout`` is reported as hung.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, os, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
if os.environ.get("BENCH_PROCESS_ID") is not None:  # one process per device, jax.distributed on localhost
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address="localhost:" + os.environ["BENCH_PORT"],
                               num_processes=int(os.environ["BENCH_PROCESSES"]),
                               process_id=int(os.environ["BENCH_PROCESS_ID"]))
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


def _env(**extra) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.update(extra)
    return env


def _cmd(args) -> list:
    return [sys.executable, "-c", CHILD, str(args.scenes), str(args.rooms[0]), str(args.rooms[1]), str(args.repeats)]


def run(devices: int, args) -> dict:
    """One interpreter with ``devices`` forced host devices (``--pool-threads``: the CPU
    client's thread pool size, ``NPROC``)."""
    flags = f"--xla_force_host_platform_device_count={devices} --xla_cpu_multi_thread_eigen=false"
    extra = {"XLA_FLAGS": flags}
    if args.pool_threads:
        extra["NPROC"] = str(args.pool_threads)
    try:
        out = subprocess.run(_cmd(args), env=_env(**extra), cwd=ROOT, capture_output=True, text=True, check=True,
                             timeout=args.timeout)
    except subprocess.TimeoutExpired:
        return {"devices": devices, "mode": "forced", "hung": True}
    return dict(json.loads(out.stdout.strip().splitlines()[-1]), mode="forced")


def run_processes(devices: int, args) -> dict:
    """``devices`` interpreters of one CPU device each, joined by ``jax.distributed`` on
    localhost (gloo collectives for the final gather)."""
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    procs = [subprocess.Popen(_cmd(args), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                              env=_env(XLA_FLAGS="--xla_cpu_multi_thread_eigen=false", BENCH_PORT=str(port),
                                       BENCH_PROCESSES=str(devices), BENCH_PROCESS_ID=str(k)))
             for k in range(devices)]
    try:
        outs = [p.communicate(timeout=args.timeout)[0] for p in procs]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        return {"devices": devices, "mode": "processes", "hung": True}
    if any(p.returncode for p in procs):
        raise RuntimeError(f"a {devices}-process run failed: return codes {[p.returncode for p in procs]}")
    return dict(json.loads(outs[0].strip().splitlines()[-1]), mode="processes")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=64)
    p.add_argument("--rooms", type=int, nargs=2, default=(12, 24))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--devices", type=int, nargs="+", default=(1, 2, 4))
    p.add_argument("--mode", choices=("forced", "processes", "both"), default="both",
                   help="forced host devices in one process, one process per device, or both")
    p.add_argument("--pool-threads", type=int, default=0,
                   help="forced mode: the CPU client's thread pool size (NPROC; 0: XLA's default, the core count)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds before a run counts as hung")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    load0 = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else ["?"] * 3
    rows = []
    for d in args.devices:
        if args.mode in ("forced", "both") or d == 1:
            rows.append(run(d, args))
        if args.mode in ("processes", "both") and d > 1:
            rows.append(run_processes(d, args))
    load1 = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else ["?"] * 3
    import numpy as np

    base = rows[0]
    done = [r for r in rows if not r.get("hung")]
    command = "python benchmarks/sharding.py " + " ".join(sys.argv[1:])
    lines = [
        f"`{command}`; {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load average {' '.join(load0)} before, {' '.join(load1)} after (shared machine); float64; "
        f"{args.scenes} simulated scenes of {args.rooms[0]}-{args.rooms[1]} rooms, all converged: "
        f"{all(r['converged'] for r in done)}.",
        "",
        "| devices | how | first call (s, compile incl.) | warm median (s) | warm min (s) | median vs 1 device "
        "| max diff ATE / cost vs 1 device |",
        "|---|---|---|---|---|---|---|",
    ]
    how = {"forced": "forced host devices, one process", "processes": "one process per device (jax.distributed)",
           "one": "one device"}
    for r in rows:
        if r.get("hung"):
            lines.append(f"| {r['devices']} | {how[r['mode']]} | hung (no result in {args.timeout:.0f} s) | | | | |")
            continue
        d_ate = np.abs(np.subtract(r["ate"], base["ate"])).max()
        d_cost = np.abs(np.subtract(r["cost"], base["cost"])).max()
        mode = "one" if r["devices"] == 1 else r["mode"]
        lines.append(f"| {r['devices']} | {how[mode]} | {r['first']:.1f} | {r['median']:.3f} | {r['min']:.3f} | "
                     f"{r['median'] / base['median']:.2f}x | {d_ate:.1e} / {d_cost:.1e} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text("# Sharded batched solve over host devices\n\n" + text)


if __name__ == "__main__":
    main()
