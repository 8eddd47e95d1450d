"""Host-side ordering and symbolic factorisation for :mod:`sparse_cholesky`.

The free nodes of a graph structure are ordered by nested dissection (breadth-first
level-set separators, recursively, down to leaves of ``_LEAF_SIZE`` nodes); the
elimination tree and the filled column structure are computed at node-block
granularity and columns are grouped into supernodes (fundamental supernodes, plus
chain amalgamation of small ones, at most ``_MAX_CHAIN_MERGE`` columns). Plain
Python over adjacency sets; :mod:`sparse_planning` turns the result into index maps.
"""

from __future__ import annotations

from collections import deque
from typing import List, NamedTuple, Sequence, Tuple

import numpy as onp

__all__ = ["nested_dissection", "symbolic", "Supernode"]

_LEAF_SIZE = 4
_MAX_CHAIN_MERGE = 12



def _bfs_levels(adj: List[set], start: int, allowed: set) -> List[List[int]]:
    seen = {start}
    levels = [[start]]
    while True:
        nxt = []
        for u in levels[-1]:
            for v in adj[u]:
                if v in allowed and v not in seen:
                    seen.add(v)
                    nxt.append(v)
        if not nxt:
            return levels
        levels.append(sorted(nxt))


def _components(adj: List[set], nodes: Sequence[int]) -> List[List[int]]:
    allowed = set(nodes)
    out, seen = [], set()
    for s in nodes:
        if s in seen:
            continue
        comp, queue = [], deque([s])
        seen.add(s)
        while queue:
            u = queue.popleft()
            comp.append(u)
            for v in adj[u]:
                if v in allowed and v not in seen:
                    seen.add(v)
                    queue.append(v)
        out.append(sorted(comp))
    return out


def nested_dissection(adj: List[set], nodes: List[int]) -> List[int]:
    """Elimination order: George's automatic nested dissection by BFS level sets."""
    order: List[int] = []
    stack = [(nodes, False)]
    # Iterative post-order: a subgraph's two halves are emitted before its separator.
    while stack:
        part, is_sep = stack.pop()
        if is_sep:
            order.extend(part)
            continue
        if len(part) <= _LEAF_SIZE:
            order.extend(part)
            continue
        comps = _components(adj, part)
        if len(comps) > 1:
            for c in reversed(comps):
                stack.append((c, False))
            continue
        allowed = set(part)
        # Pseudo-peripheral start: repeat BFS from the farthest node (twice).
        start = part[0]
        for _ in range(2):
            levels = _bfs_levels(adj, start, allowed)
            start = min(levels[-1], key=lambda u: len(adj[u] & allowed))
        levels = _bfs_levels(adj, start, allowed)
        if len(levels) < 3:
            order.extend(part)  # (nearly) a clique: no useful separator
            continue
        total, acc, mid = len(part), 0, 1
        for k, lev in enumerate(levels):
            acc += len(lev)
            if acc * 2 >= total:
                mid = min(max(k, 1), len(levels) - 2)
                break
        below = set().union(*levels[mid + 1:])
        # Keep in the separator only nodes with a neighbour beyond it.
        sep = [u for u in levels[mid] if adj[u] & below]
        moved = [u for u in levels[mid] if not adj[u] & below]
        first = sorted(set().union(*levels[:mid]) | set(moved))
        second = sorted(below)
        stack.append((sep, True))
        stack.append((second, False))
        stack.append((first, False))
    return order


class Supernode(NamedTuple):
    cols: List[int]  # node ids, in elimination order
    rows: List[int]  # node ids below the columns, in elimination order


def symbolic(adj: List[set], order: List[int]) -> Tuple[List[Supernode], List[int]]:
    """Supernodes (in a topological order of the supernodal tree) and their parents."""
    n = len(order)
    pos = {u: p for p, u in enumerate(order)}
    struct: List[List[int]] = [None] * n  # type: ignore[list-item]
    parent = [-1] * n
    children: List[List[int]] = [[] for _ in range(n)]
    for p, u in enumerate(order):
        s = {pos[v] for v in adj[u] if v in pos and pos[v] > p}
        for c in children[p]:
            s.update(q for q in struct[c] if q != p)
        struct[p] = sorted(s)
        if struct[p]:
            parent[p] = struct[p][0]
            children[parent[p]].append(p)
    # Fundamental supernodes.
    groups: List[List[int]] = []
    for p in range(n):
        if (
            groups
            and parent[p - 1] == p
            and len(children[p]) == 1
            and struct[p - 1][1:] == struct[p]
        ):
            groups[-1].append(p)
        else:
            groups.append([p])
    owner = onp.empty(n, int)
    for g, cols in enumerate(groups):
        owner[cols] = g
    sparent = [int(owner[parent[cols[-1]]]) if parent[cols[-1]] >= 0 else -1 for cols in groups]
    rows = [struct[cols[-1]] for cols in groups]
    # Chain amalgamation: merge a supernode into its parent when it is the parent's
    # only child and both are small (fewer, larger dense blocks; fewer levels).
    kids: List[List[int]] = [[] for _ in groups]
    for g, q in enumerate(sparent):
        if q >= 0:
            kids[q].append(g)
    alive = [True] * len(groups)
    for g in range(len(groups)):
        q = sparent[g]
        if q < 0 or len(kids[q]) != 1 or len(groups[g]) + len(groups[q]) > _MAX_CHAIN_MERGE:
            continue
        # Merge g into q: q's columns become g's then q's; rows stay q's (R_g lies in
        # C_q + R_q). g's children become q's.
        groups[q] = groups[g] + groups[q]
        alive[g] = False
        kids[q] = kids[g]
        for h in kids[g]:
            sparent[h] = q
    keep = [g for g in range(len(groups)) if alive[g]]
    remap = {g: k for k, g in enumerate(keep)}
    supers = [
        Supernode(cols=[order[p] for p in groups[g]], rows=[order[p] for p in rows[g]])
        for g in keep
    ]
    parents = [remap[sparent[g]] if sparent[g] >= 0 else -1 for g in keep]
    return supers, parents
