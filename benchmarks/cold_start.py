"""Benchmark: the demo from a cold start, and where its compile time goes.

Three fresh processes of ``lexisg demo`` (the simulated front end, default size):

1. **cold**: an empty compilation cache folder (``LEXISG_JAX_CACHE``): JAX compiles every
   kernel; the wall time of the whole command;
2. **warm**: the same cache folder again (kernels read from the persistent cache);
3. **instrumented**: no persistent cache, the demo run twice in one process, with
   ``jax.monitoring`` listeners on every compilation (tracing, lowering and XLA compile
   time per function) and the mapper's calls of the optimiser wrapped, so that every
   compilation is attributed to the optimiser or to the rest. The second demo in the same
   process reuses the in-memory compiled kernels: its optimiser time is the optimiser's
   warm time, and the first run's optimiser time minus the second's is what compiling
   cost the optimiser.

Run from the repository root::

    python benchmarks/cold_start.py               # ~5-10 min on a shared 2-core VM
    python benchmarks/cold_start.py --write       # also write benchmarks/results/cold_start.md
    python benchmarks/cold_start.py --demo-args "--rooms 3 --width 80 --height 60"   # a smaller demo
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _machine  # benchmarks/_machine.py

ROOT = Path(__file__).resolve().parents[1]
COLD_TARGET_S = 90.0
OPT_COMPILE_TARGET_S = 5.0


def _child(out: str, demo_args: list[str]) -> None:
    """Run the demo twice in this process, attributing every compilation."""
    import collections
    import io
    from contextlib import redirect_stdout

    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as lexisg sets both
    import jax
    import jax.monitoring

    sys.path.insert(0, str(ROOT))
    import lexisg_jax.mapper.solve as solve  # where the mapper calls the optimiser
    from lexisg_jax.cli import main

    state = {"in_opt": False, "run": 0}
    events: dict = collections.defaultdict(lambda: [0, 0.0])  # (run, where, stage, fun) -> [count, s]
    stage_of = {
        "/jax/core/compile/jaxpr_trace_duration": "trace",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
        "/jax/core/compile/backend_compile_duration": "compile",
    }

    def listen(event: str, duration: float, **kw) -> None:
        stage = stage_of.get(event)
        if stage is None:
            return
        where = "optimiser" if state["in_opt"] else "rest"
        key = (state["run"], where, stage, str(kw.get("fun_name", "?")))
        events[key][0] += 1
        events[key][1] += duration

    jax.monitoring.register_event_duration_secs_listener(listen)
    inner = solve.optimize
    opt_wall = collections.defaultdict(float)
    opt_cpu = collections.defaultdict(float)

    def timed_optimize(*a, **k):
        state["in_opt"] = True
        t, c = time.perf_counter(), time.process_time()
        try:
            res = inner(*a, **k)
            jax.block_until_ready(res)
            return res
        finally:
            opt_wall[state["run"]] += time.perf_counter() - t
            opt_cpu[state["run"]] += time.process_time() - c
            state["in_opt"] = False

    solve.optimize = timed_optimize
    runs = []
    for run in (0, 1):
        state["run"] = run
        buf = io.StringIO()
        t0, c0 = time.perf_counter(), time.process_time()
        with redirect_stdout(buf):
            code = main(["demo", "--out", f"{out}/run{run}", "--no-progress", *demo_args])
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        text = buf.getvalue()
        m = re.search(r"mapper time: ([\d.]+) s for (\d+) frames.*optimiser ([\d.]+) s", text)
        runs.append({"code": code, "wall": wall, "cpu": cpu, "mapper": float(m.group(1)) if m else None,
                     "frames": int(m.group(2)) if m else None, "optimizer": float(m.group(3)) if m else None,
                     "optimizer_calls_wall": opt_wall[run], "optimizer_calls_cpu": opt_cpu[run]})
    rows = [[*k, v[0], v[1]] for k, v in events.items()]
    print("CHILD_JSON " + json.dumps({"runs": runs, "events": rows}))


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _demo(cache: str, out: str, demo_args: list[str]) -> tuple[float, float, str]:
    """Wall and CPU (user + sys) seconds of one fresh ``lexisg demo`` process, and its output."""
    env = dict(os.environ, LEXISG_JAX_CACHE=cache)
    cpu0 = _children_cpu()
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "lexisg_jax.cli", "demo", "--out", out, "--no-progress", *demo_args],
                       cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"demo failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return wall, _children_cpu() - cpu0, p.stdout


def _parse_demo(text: str) -> dict:
    m = re.search(r"mapper time: ([\d.]+) s for (\d+) frames.*optimiser ([\d.]+) s", text)
    tot = re.search(r"total time: ([\d.]+) s", text)
    return {"mapper": float(m.group(1)) if m else None, "frames": int(m.group(2)) if m else None,
            "optimizer": float(m.group(3)) if m else None, "total": float(tot.group(1)) if tot else None}






def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo-args", default="", help="extra arguments for lexisg demo (quoted)")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/cold_start.md")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    demo_args = shlex.split(args.demo_args)
    if args.child:
        _child(args.child, demo_args)
        return

    loads = [_machine.load()]
    with tempfile.TemporaryDirectory() as tmp:
        cache = f"{tmp}/cache"
        cold_wall, cold_cpu, cold_out = _demo(cache, f"{tmp}/cold", demo_args)
        loads.append(_machine.load())
        warm_wall, warm_cpu, warm_out = _demo(cache, f"{tmp}/warm", demo_args)
        loads.append(_machine.load())
        env = dict(os.environ, LEXISG_JAX_CACHE="off")
        p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", f"{tmp}/child",
                            "--demo-args", args.demo_args], cwd=ROOT, env=env, capture_output=True, text=True)
        loads.append(_machine.load())
    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("CHILD_JSON ")), None)
    if line is None:
        raise SystemExit(f"instrumented run failed:\n{p.stderr[-3000:]}")
    child = json.loads(line[len("CHILD_JSON "):])
    cold, warm = _parse_demo(cold_out), _parse_demo(warm_out)
    r0, r1 = child["runs"]

    def total(run, where=None, stage=None):
        return sum(e[5] for e in child["events"] if e[0] == run and (where is None or e[1] == where)
                   and (stage is None or e[2] == stage))

    def count(run, where=None):
        return sum(e[4] for e in child["events"] if e[0] == run and e[2] == "compile" and (where is None or e[1] == where))

    by_fun: dict = {}
    for run, where, stage, fun, n, s in child["events"]:
        if run == 0 and where == "optimiser":
            d = by_fun.setdefault(fun, [0, 0.0])
            d[0] += n if stage == "compile" else 0
            d[1] += s
    top = sorted(by_fun.items(), key=lambda kv: -kv[1][1])[:8]
    opt_compile = r0["optimizer"] - r1["optimizer"]
    opt_compile_cpu = r0["optimizer_calls_cpu"] - r1["optimizer_calls_cpu"]
    cmd = "python benchmarks/cold_start.py" + (f' --demo-args "{args.demo_args}"' if args.demo_args else "")
    demo_cmd = "lexisg demo --out OUT" + (f" {args.demo_args}" if args.demo_args else "")
    lines = [
        *_machine.report_head("The demo from a cold start (simulated front end)", f"{cmd} --write"),
        f"Machine: {_machine.describe()}, shared with other jobs (load average {', '.join(loads)} at the start and after each "
        "step); XLA and OpenBLAS single-threaded, as `lexisg` sets them.",
        "",
        f"Each row is a fresh process of `{demo_cmd}` ({cold['frames']} frames, SIMULATED front end). "
        "*Cold*: an empty compilation-cache folder. *Warm*: the same folder again. The instrumented run has no "
        "persistent cache and maps the demo twice in one process, timing every compilation (tracing, lowering, "
        "XLA compile) and whether it happened inside the mapper's optimiser calls.",
        "",
        "| run | wall time (s) | CPU time, user + sys (s) | mapper (s) | optimiser (s) |",
        "|---|---:|---:|---:|---:|",
        f"| cold (empty cache) | {cold_wall:.1f} | {cold_cpu:.1f} | {cold['mapper']:.1f} | {cold['optimizer']:.1f} |",
        f"| warm (cache from the cold run) | {warm_wall:.1f} | {warm_cpu:.1f} | {warm['mapper']:.1f} | {warm['optimizer']:.1f} |",
        f"| instrumented, first demo in the process | {r0['wall']:.1f} | {r0['cpu']:.1f} | {r0['mapper']:.1f} | {r0['optimizer']:.1f} |",
        f"| instrumented, second demo in the same process | {r1['wall']:.1f} | {r1['cpu']:.1f} | {r1['mapper']:.1f} | {r1['optimizer']:.1f} |",
        "",
        f"Compilations in the first demo: {count(0)} XLA programs, {total(0):.1f} s of tracing, lowering and "
        f"compiling in all; inside the optimiser {count(0, 'optimiser')} programs, "
        f"{total(0, 'optimiser'):.1f} s ({total(0, 'optimiser', 'compile'):.1f} s of it XLA compile). In the second "
        f"demo: {count(1)} programs ({count(1, 'optimiser')} in the optimiser), {total(1):.1f} s.",
        "",
        f"Optimiser compile time in the demo: first-demo optimiser time minus the second's = "
        f"{r0['optimizer']:.1f} - {r1['optimizer']:.1f} = **{opt_compile:.1f} s** wall; in CPU time of the "
        f"optimiser calls {r0['optimizer_calls_cpu']:.1f} - {r1['optimizer_calls_cpu']:.1f} = "
        f"**{opt_compile_cpu:.1f} s** (target <= {OPT_COMPILE_TARGET_S:g} s: "
        + ("met" if opt_compile <= OPT_COMPILE_TARGET_S else
           "met in CPU time, not in wall time" if opt_compile_cpu <= OPT_COMPILE_TARGET_S else "not met")
        + f"). Cold demo wall time **{cold_wall:.1f} s**, CPU time {cold_cpu:.1f} s (target <= {COLD_TARGET_S:g} s: "
        + ("met" if cold_wall <= COLD_TARGET_S else
           "met in CPU time, not in wall time" if cold_cpu <= COLD_TARGET_S else "not met") + "). Wall times on a "
        "loaded machine are stretched by waiting for a core; CPU time (user + sys) is what the command itself used.",
        "",
        "Where the optimiser's compile time goes (first demo, per jitted function: programs compiled, seconds of "
        "tracing + lowering + compiling):",
        "",
        "| function | programs | seconds |",
        "|---|---:|---:|",
        *[f"| `{fun}` | {n} | {s:.2f} |" for fun, (n, s) in top],
        "",
        "What it means: "
        + f"the first demo compiled {count(0, 'optimiser')} optimiser program(s) "
        + f"({', '.join(sorted(f for f, (n, _) in by_fun.items() if n))}), "
        + "and the second demo in the same process, the same size, compiled "
        + f"{count(1, 'optimiser')}: the optimiser's cold cost is compiling its solver once for the map's "
        "graph capacity bucket, not compiling again as the graph grows inside that bucket. "
        + f"The warm process (kernels from the persistent cache; tracing and lowering still run) was "
        f"{cold_wall - warm_wall:.1f} s faster in wall time and {cold_cpu - warm_cpu:.1f} s in CPU time than the "
        "cold one.",
    ]
    print("\n".join(lines))
    if args.write:
        _machine.write_report(lines, ROOT / "benchmarks" / "results" / "cold_start.md")


if __name__ == "__main__":
    main()
