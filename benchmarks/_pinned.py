"""Pin this benchmark process to one core with single-threaded XLA; import it first.

On a shared 2-core VM, XLA's thread pool competing with other processes made warm
timings of one and the same call swing 10-100x; pinned, repeated runs agree to
~10 %. GTSAM runs in the same process, so it is pinned to the same core.
``LEXISG_BENCH_CPU`` picks the core (default: the last one this process may use).
Must run before ``jax`` is imported (XLA reads ``XLA_FLAGS`` once).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
if hasattr(os, "sched_setaffinity"):
    _cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {int(os.environ.get("LEXISG_BENCH_CPU", _cpus[-1]))})

# The GTSAM reference solver lives with the tests (tests/gtsam_reference.py).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def description() -> str:
    """Where this process runs, for the report."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "all"
    return f"pinned to CPU {cpus}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
