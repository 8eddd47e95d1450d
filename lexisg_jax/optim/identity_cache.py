"""A small cache keyed by the identity of jax arrays (host side).

jax arrays are immutable, so the very same array objects always hold the same
values: a graph solved again, or the graph :func:`~lexisg_jax.optim.optimize`
returned (which shares the input's edges), can skip work that depends only on
them (copying and hashing the index arrays for a plan lookup, the connectivity
check). Entries hold weak references, so a hit is only taken while every array of
the key is still the same live object; numpy arrays, which can change in place, are
never cached.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict

import jax

__all__ = ["IdentityCache"]


class IdentityCache:
    """Least-recently-used map ``(tag, arrays by identity) -> value``."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._store: "OrderedDict[tuple, tuple]" = OrderedDict()

    @staticmethod
    def _key(tag, arrays: tuple) -> tuple:
        return (tag,) + tuple(id(a) for a in arrays)

    def get(self, tag, arrays: tuple):
        """The value stored for ``arrays`` (the same objects) under ``tag``, or ``None``."""
        key = self._key(tag, arrays)
        hit = self._store.get(key)
        if hit is not None and all(r() is a for r, a in zip(hit[0], arrays)):
            self._store.move_to_end(key)
            return hit[1]
        return None

    def put(self, tag, arrays: tuple, value) -> None:
        """Remember ``value`` for ``arrays`` under ``tag`` (only if all are jax arrays)."""
        if not all(isinstance(a, jax.Array) for a in arrays):
            return
        self._store[self._key(tag, arrays)] = (tuple(weakref.ref(a) for a in arrays), value)
        while len(self._store) > self._size:
            self._store.popitem(last=False)
