"""Benchmark: each notebook executed at its default size, wall and CPU time.

Every ``notebooks/*.ipynb`` is rebuilt from its script in ``examples/`` and executed in a
fresh kernel (nbclient, as ``scripts/make_notebooks.py`` does), one after the other, cold:
no persistent JAX compilation cache, so the times are what a reader running the notebook
for the first time sees, compiling included. CPU time is the kernel's (user + system, all
threads), read from the finished child process; on a shared machine it is the steadier
number, and the wall time of an idle 2-core machine lies between ``CPU / 2`` and ``CPU``.

Usage::

    python benchmarks/notebooks.py                        # default sizes, every notebook
    python benchmarks/notebooks.py --size small            # the size CI executes
    python benchmarks/notebooks.py sweep_scenes --out sweep_nb.md
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import resource
import shlex
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List

import numpy as onp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import _machine  # noqa: E402

_spec = importlib.util.spec_from_file_location("make_notebooks", ROOT / "scripts" / "make_notebooks.py")
make_notebooks = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_notebooks)

LIMIT_S = 120.0


class ThreadSampler:
    """Samples, every ``period`` seconds, how many threads of this process's descendants
    (the kernel) are running or ready to run (state ``R`` in ``/proc``)."""

    def __init__(self, period: float = 0.25) -> None:
        self.period, self.samples = period, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _descendants(self) -> List[int]:
        parent: Dict[int, int] = {}
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                except (OSError, IndexError, ValueError):
                    continue
        out, todo = [], [os.getpid()]
        while todo:
            pid = todo.pop()
            kids = [c for c, pp in parent.items() if pp == pid]
            out += kids
            todo += kids
        return out

    def _running(self, pids: List[int]) -> int:
        n = 0
        for pid in pids:
            try:
                for t in Path(f"/proc/{pid}/task").iterdir():
                    n += (t / "stat").read_text().rsplit(")", 1)[1].split()[0] == "R"
            except OSError:
                continue
        return n

    def _run(self) -> None:
        pids, k = [], 0
        while not self._stop.wait(self.period):
            if k % 20 == 0:
                pids = self._descendants()
            k += 1
            self.samples.append(self._running(pids))

    def __enter__(self) -> "ThreadSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def parallelism(self, cores: int = 2) -> float:
        """Mean of ``min(running threads, cores)`` over the samples with one or more."""
        busy = [min(n, cores) for n in self.samples if n > 0]
        return float(onp.mean(busy)) if busy else 1.0


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def time_notebook(script: Path, size: str, timeout: int) -> dict:
    """Execute one notebook; ``{wall, cpu, par, idle, load0, load1}`` (seconds; ``par``: the
    kernel's mean runnable threads, at most 2, while it had any; ``idle = cpu / par``; load:
    the 1-minute load average)."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   LEXISG_EXAMPLE_OUT=str(Path(tmp) / "out"))
        env.pop("MPLBACKEND", None)
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        if size == "small":
            env["LEXISG_EXAMPLE_SIZE"] = "small"
        else:
            env.pop("LEXISG_EXAMPLE_SIZE", None)
        nb = make_notebooks.build(script)
        load0, cpu0, t0 = _machine.load(), _children_cpu(), time.perf_counter()
        with ThreadSampler() as sampler:
            make_notebooks.execute(nb, ROOT / "notebooks", env, timeout=timeout)
        wall, cpu = time.perf_counter() - t0, _children_cpu() - cpu0
    par = sampler.parallelism()
    return {"wall": wall, "cpu": cpu, "par": par, "idle": cpu / par, "load0": load0, "load1": _machine.load()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="*", help="example stems (default: every notebook)")
    p.add_argument("--size", choices=("default", "small"), default="default")
    p.add_argument("--timeout", type=int, default=1200, help="per-cell limit (s)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "notebooks.md"))
    args = p.parse_args(argv)
    scripts = [s for s in make_notebooks.notebook_scripts() if not args.names or s.stem in args.names]
    rows = []
    for s in scripts:
        r = time_notebook(s, args.size, args.timeout)
        rows.append((s.stem, r))
        print(f"{s.stem}: wall {r['wall']:.1f} s, CPU {r['cpu']:.1f} s, runnable threads {r['par']:.2f}, "
              f"idle estimate {r['idle']:.1f} s, load {r['load0']} -> {r['load1']}", flush=True)
    command = "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(__file__, ROOT)] + sys.argv[1:])
    md = _machine.report_head(f"Notebooks at their {args.size} size: wall and CPU time", command)
    md += [f"Machine: {_machine.describe()}, shared with other jobs (the 1-minute load average before and "
           "after each notebook is listed), so the wall times are not those of an idle machine. Each notebook "
           "runs cold in a fresh kernel (no persistent compilation cache), one at a time. CPU is the kernel's "
           "user + system time over all its threads; on an idle 2-core machine the wall time lies between "
           "CPU / 2 and CPU. The estimate for an idle 2-core machine divides the CPU time by the kernel's "
           "parallelism: the mean number of its threads running or ready to run (at most 2), sampled every "
           f"0.25 s while it had any. Target: under {LIMIT_S:.0f} s at the {args.size} size.", "",
           "| notebook | wall here (s) | CPU (s) | parallelism | idle 2-core estimate (s) | load before -> after |",
           "|---|---|---|---|---|---|"]
    md += [f"| {name} | {r['wall']:.1f} | {r['cpu']:.1f} | {r['par']:.2f} | {r['idle']:.0f} | "
           f"{r['load0']} -> {r['load1']} |" for name, r in rows]
    out = _machine.write_report(md, args.out)
    print(f"wrote {out}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
