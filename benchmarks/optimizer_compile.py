"""Benchmark: compile and run time of the streaming mapper's optimiser program.

The mapper solves its room graph (64 node slots, 128 edge slots, Huber loss, dense
Cholesky) with one compiled program. This script lowers that program once per process
and compiles it with XLA's default CPU emitters and with the classic emitters
(``xla_cpu_use_fusion_emitters=False``, what :func:`lexisg_jax.optim.optimize` uses for
dense single-graph solves), then times warm solves of both side by side. Every repeat is
a fresh process (a compiled program is cached in memory); compile times are CPU seconds
(user + sys of the compiling process: XLA compiles on several threads, and on a shared
machine wall time mostly measures waiting for a core).

Run from the repository root::

    python benchmarks/optimizer_compile.py               # ~2-5 min on a shared 2-core VM
    python benchmarks/optimizer_compile.py --write       # also write benchmarks/results/optimizer_compile.md
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import _machine  # benchmarks/_machine.py

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"default emitters": None, "classic emitters": {"xla_cpu_use_fusion_emitters": False}}


def _child(rooms: int, slots: int, runs: int) -> None:
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as lexisg sets both
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT))
    from lexisg_jax.optim import OptimizerConfig
    from lexisg_jax.optim.api import _graph_leaves, _solve_one_impl
    from lexisg_jax.random_graphs import random_room_graph

    cfg = OptimizerConfig(robust_loss="huber", robust_scale=3.0, dense_max_dof=512)  # the mapper's
    graph = random_room_graph(rooms, seed=0, node_capacity=slots, edge_capacity=2 * slots).graph
    c0, t0 = time.process_time(), time.perf_counter()
    lowered = jax.jit(_solve_one_impl, static_argnums=(0,)).lower(cfg, _graph_leaves(graph), None)
    out = {"trace_lower_cpu": time.process_time() - c0, "trace_lower_wall": time.perf_counter() - t0}
    compiled = {}
    for name, options in VARIANTS.items():
        c0, t0 = time.process_time(), time.perf_counter()
        compiled[name] = lowered.compile(options) if options else lowered.compile()
        out[name] = {"compile_cpu": time.process_time() - c0, "compile_wall": time.perf_counter() - t0}
    times = {name: [] for name in VARIANTS}
    for _ in range(runs):  # interleaved, so both see the same load
        for name, fn in compiled.items():
            c0 = time.process_time()
            params, info = jax.block_until_ready(fn(_graph_leaves(graph), None))
            times[name].append(time.process_time() - c0)
    for name, fn in compiled.items():
        params, info = fn(_graph_leaves(graph), None)
        out[name].update(run_cpu_ms=1e3 * statistics.median(times[name]), iterations=int(info.iterations),
                         final_cost=float(info.final_cost))
    print("CHILD_JSON " + json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=30, help="rooms in the graph (default 30)")
    ap.add_argument("--slots", type=int, default=64, help="node slots (the mapper's capacity, default 64)")
    ap.add_argument("--repeats", type=int, default=3, help="fresh processes (default 3)")
    ap.add_argument("--runs", type=int, default=15, help="warm solves per variant and process")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/optimizer_compile.md")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.rooms, args.slots, args.runs)
        return
    loads = [_machine.load()]
    results = []
    for _ in range(args.repeats):
        p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", "--rooms", str(args.rooms),
                            "--slots", str(args.slots), "--runs", str(args.runs)],
                           cwd=ROOT, capture_output=True, text=True)
        line = next((ln for ln in p.stdout.splitlines() if ln.startswith("CHILD_JSON ")), None)
        if line is None:
            raise SystemExit(f"child failed:\n{p.stderr[-3000:]}")
        results.append(json.loads(line[len("CHILD_JSON "):]))
        loads.append(_machine.load())

    def med(name: str, key: str) -> float:
        return statistics.median(r[name][key] for r in results)

    d, c = "default emitters", "classic emitters"
    rows = [f"| {name} | {med(name, 'compile_cpu'):.2f} | {med(name, 'compile_wall'):.2f} | "
            f"{med(name, 'run_cpu_ms'):.2f} | {results[0][name]['iterations']} | {results[0][name]['final_cost']:.10g} |"
            for name in VARIANTS]
    lines = [
        *_machine.report_head("The mapper's optimiser program: compile and run time", "python benchmarks/optimizer_compile.py --write"),
        f"Machine: {_machine.describe()}, shared with other jobs (load average {', '.join(loads)} at the start and "
        "after each process); XLA and OpenBLAS single-threaded, as `lexisg` sets them.",
        "",
        f"The program the streaming mapper compiles for its room graph ({args.slots} node slots, {2 * args.slots} edge "
        f"slots; here {args.rooms} rooms of a random room graph, Huber loss, dense Cholesky), lowered once per process "
        f"and compiled with each emitter setting; medians over {args.repeats} fresh processes, warm solves "
        f"{args.runs} per process, interleaved. Tracing and lowering took a median "
        f"{statistics.median(r['trace_lower_cpu'] for r in results):.2f} s of CPU time (the same for both).",
        "",
        "| XLA CPU emitters | compile, CPU s | compile, wall s | warm solve, CPU ms | LM iterations | final cost |",
        "|---|---:|---:|---:|---:|---:|",
        *rows,
        "",
        f"What it means: the classic emitters compile the optimiser's program in "
        f"{med(c, 'compile_cpu') / med(d, 'compile_cpu'):.2f} x the CPU time of the default ones, and the compiled "
        f"solve takes {med(c, 'run_cpu_ms') / med(d, 'run_cpu_ms'):.2f} x the time, with the same iterations and "
        "cost; `optimize` therefore uses them for every dense single-graph solve (the mapper's, and graphs under "
        "its dense limit). Wall times on a loaded machine are stretched by waiting for a core.",
    ]
    print("\n".join(lines))
    if args.write:
        _machine.write_report(lines, ROOT / "benchmarks" / "results" / "optimizer_compile.md")


if __name__ == "__main__":
    main()
