"""Freed host memory goes back to the system (glibc ``malloc_trim``)."""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as onp
import pytest

from lexisg_jax.host_memory import release_free_memory


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _glibc() -> bool:
    try:
        ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError, TypeError):
        return False
    return Path("/proc/self/status").exists()


@pytest.mark.skipif(not _glibc(), reason="malloc_trim is glibc's (Linux); elsewhere release_free_memory does nothing")
def test_free_memory_kept_between_live_chunks_is_returned():
    # 64 KB chunks (below glibc's mmap threshold: from the heap) with a small live chunk after
    # each: freeing the big ones leaves free memory that glibc cannot trim from the heap's top.
    big, keep = [], []
    for k in range(400):
        a = onp.empty(8192, onp.float64)
        a.fill(k)  # touch every page
        big.append(a)
        keep.append(onp.full(96, k, onp.float64))
    del big
    before = _rss_mb()
    assert release_free_memory() is True
    after = _rss_mb()
    assert before - after > 10.0, (before, after)  # about 25 MB were freed
    assert all(float(k[0]) == i for i, k in enumerate(keep))  # live memory untouched
