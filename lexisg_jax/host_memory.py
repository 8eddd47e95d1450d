"""Handing freed host memory back to the operating system on long streams.

glibc's ``malloc`` keeps freed chunks inside its heaps for reuse and returns memory to
the system only from the top of a heap. On a long stream the mapper frees temporaries
whose size grows with the map (the per-frame log's doubling arrays, lists and arrays
over every room and edge so far) between records it keeps, so the memory glibc keeps
free grows with the stream although nothing leaks: ``mallinfo2``'s free-but-kept bytes
grew about 0.3 KB per frame on the memory benchmark's stream (``benchmarks/mapper.py``)
while the bytes in use beyond the map did not grow. :func:`release_free_memory` calls
glibc's ``malloc_trim(0)``, which returns every whole free page of every heap to the
system (``madvise``); the chunks stay free for reuse. Where the C library is not glibc
(musl, macOS, Windows) it does nothing.
"""

from __future__ import annotations

import ctypes
from typing import Callable, Optional

__all__ = ["release_free_memory"]


def _find_malloc_trim() -> Optional[Callable[[int], int]]:
    try:
        fn = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError, TypeError):  # not glibc, or no C library by that name
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_MALLOC_TRIM = _find_malloc_trim()


def release_free_memory() -> bool:
    """Return the free pages glibc's heaps keep to the system; False where there is no
    ``malloc_trim`` (another C library). Costs about a millisecond per call on the
    mapper's heaps, so the mapper calls it once per closed room."""
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(0)
    return True
