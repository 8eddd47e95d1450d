"""Benchmark: how long the ``lexisg`` command line takes to answer.

Target: ``lexisg --help`` and argument errors in under 0.5 s; a bad input (missing
path, a truncated frame among a thousand) reported before any heavy import.

Usage::

    python benchmarks/cli_latency.py                       # this checkout
    python benchmarks/cli_latency.py --baseline REV        # also REV's package, side by side
    python benchmarks/cli_latency.py --repeats 9 --out benchmarks/results/cli_latency.md

Each case runs ``python -m lexisg_jax.cli ...`` in a fresh process (as the console
script does: the package is imported first) ``--repeats`` times; the table gives the
median and the range of the wall time and the exit code. ``--baseline REV`` extracts
``lexisg_jax/`` and ``models/`` of git revision REV into a temporary folder and times
the same cases with that package first on ``PYTHONPATH``, in the same run, alternating
with this checkout (a shared machine's load hits both alike).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _cases(work: Path) -> List[Tuple[str, List[str]]]:
    images = work / "images"
    if not images.exists():
        images.mkdir()
        frame = np.random.default_rng(0).integers(0, 255, (120, 160, 3), np.uint8)
        for i in range(1000):
            cv2.imwrite(str(images / f"{i:06d}.png"), frame)
        bad = images / "000900.png"
        bad.write_bytes(bad.read_bytes()[:-200])
    return [
        ("lexisg --help", ["--help"]),
        ("lexisg run --help", ["run", "--help"]),
        ("bad option value (--batch-size zero)", ["run", "x", "--out", "o", "--batch-size", "zero"]),
        ("missing input path", ["run", str(work / "missing"), "--out", str(work / "o"),
                                "--reconstructor", "simulated", "--cues", "simulated"]),
        ("truncated frame 900 of 1000", ["run", str(images), "--out", str(work / "o"), "--reconstructor",
                                         "simulated", "--cues", "simulated", "--simulated-source", str(images)]),
        ("eval of a folder without scene_graph/", ["eval", str(work), "--gt", str(work)]),
    ]


def _time(argv: Sequence[str], pythonpath: str) -> Tuple[float, int]:
    env = dict(os.environ, PYTHONPATH=pythonpath, LEXISG_JAX_CACHE="off")
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "lexisg_jax.cli", *argv], env=env, cwd=pythonpath,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t, proc.returncode


def _extract(rev: str, into: Path) -> Path:
    data = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "lexisg_jax", "models"],
                          capture_output=True, check=True).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--baseline", default=None, help="git revision to time side by side")
    ap.add_argument("--out", default=None, help="write the markdown table here too")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cases = _cases(work)
        trees: Dict[str, str] = {"this checkout": str(ROOT)}
        if args.baseline:
            base = work / "baseline"
            base.mkdir()
            trees[f"baseline {args.baseline}"] = str(_extract(args.baseline, base))
        times: Dict[Tuple[str, str], List[float]] = {}
        codes: Dict[Tuple[str, str], int] = {}
        for _ in range(args.repeats):
            for name, argv in cases:
                for label, path in trees.items():
                    dt, rc = _time(argv, path)
                    times.setdefault((label, name), []).append(dt)
                    codes[(label, name)] = rc
        load = open("/proc/loadavg").read().split()[:3] if Path("/proc/loadavg").exists() else ["?"] * 3
    header = ["case", *[f"{label}: median s (min..max), exit" if args.baseline else "median s (min..max), exit"
                        for label in trees]]
    if args.baseline:
        header.append("ratio baseline / this")
    lines = [
        "# Command-line latency",
        "",
        "Target: `lexisg --help` and argument errors in under 0.5 s, bad inputs reported before any "
        "heavy import. `lexisg_jax` and `lexisg_jax.cli` import no JAX, numpy or scipy; `demo`, `run` and "
        "`eval` check their arguments, the output folder and the input files (`lexisg_jax.io.frame_scan`: "
        "each frame file's header and end) before loading JAX. Each case is a fresh `python -m "
        "lexisg_jax.cli ...` process (what the console script runs)."
        + (" The baseline has no frame scan: its truncated-frame case may end with another error, after JAX "
           "has loaded." if args.baseline else ""),
        "",
        f"`python benchmarks/cli_latency.py --repeats {args.repeats}"
        + (f" --baseline {args.baseline}`" if args.baseline else "`"),
        "",
        f"Machine: {platform.machine()} {os.cpu_count()}-core CPU VM, Python {platform.python_version()}, "
        f"shared with other jobs (load average {' '.join(load)} at the end). Wall time of a fresh "
        f"process, {args.repeats} runs each, cases interleaved.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * len(header)) + "|",
    ]
    for name, _ in cases:
        row = [name]
        med = {}
        for label in trees:
            ts = times[(label, name)]
            med[label] = statistics.median(ts)
            row.append(f"{med[label]:.3f} ({min(ts):.3f}..{max(ts):.3f}), {codes[(label, name)]}")
        if args.baseline:
            b = med[f"baseline {args.baseline}"]
            row.append(f"{b / med['this checkout']:.1f}x")
        lines.append("| " + " | ".join(row) + " |")
    this = {name: statistics.median(times[("this checkout", name)]) for name, _ in cases}
    over = [name for name, t in this.items() if t > 0.5]
    lines += ["", "What it means: " + (
        "every case answers within the 0.5 s target (median)." if not over else
        f"{len(this) - len(over)} of {len(this)} cases answer within the 0.5 s target (median); over it: "
        + ", ".join(f"{name} ({this[name]:.2f} s)" for name in over) + ". On a shared machine the load adds "
        "to every fresh process's start-up (the Python interpreter and its imports).")]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
