"""Host-side plans of the supernodal Cholesky of :mod:`sparse_cholesky`.

:func:`plan_sparse` (one graph, or a stack for ``vmap``) and :func:`plan_batch` (a
stack as one block-diagonal system) turn the ordering and supernodes of
:mod:`sparse_ordering` into a :class:`SparsePlan`: integer index maps of every
supernode's dense panel in a flat store of ``b x b`` blocks, grouped into batched
steps per tree level (at most three per level, by front size) and into segments of
one padded shape run by one ``lax.scan``. Array shapes are padded to buckets, so
graphs of similar size share one compiled program.
"""

from __future__ import annotations

import functools
from typing import List, Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp

from ..errors import field_error
from .sparse_ordering import nested_dissection, symbolic

__all__ = ["SparsePlan", "BatchPlan", "plan_sparse", "plan_batch", "plan_stats"]


def _bucket(x: int) -> int:
    """Round up to 1, 2, 3, 4, 6, 8, 12, 16, 24, ... (padding <= 50 %)."""
    if x <= 4:
        return max(x, 1)
    p = 1 << (int(x - 1).bit_length() - 1)
    return p + p // 2 if x <= p + p // 2 else 2 * p


# A batched step costs about this many flops of fixed overhead (XLA dispatch of its
# ~8 kernels on the development CPU, ~0.05 ms); a level is split into several steps
# only where that saves more padded flops than it adds overhead.
_STEP_OVERHEAD_FLOPS = 2.5e5
_MAX_STEPS_PER_LEVEL = 3


def _front_flops(c, r, b: int):
    c, r = c * b, r * b
    return c**3 / 3.0 + r * c * c + r * r * c


def _split_level(cols, rows, members, b: int):
    """Group one level's supernodes into at most 3 padded batches of least cost.

    Cost of a batch: ``bucket(count) * flops(bucket(max c), bucket(max r))`` plus a
    fixed per-step overhead. Members are sorted by their own cost and split into 1, 2
    or 3 contiguous runs, the cut points searched over at most 16 evenly spaced
    positions.
    """
    cols = onp.asarray(cols)
    rows = onp.asarray(rows)
    m = cols.size
    srt = onp.argsort(-_front_flops(cols, rows, b), kind="stable")
    cs, rs = cols[srt], rows[srt]

    @functools.lru_cache(maxsize=None)
    def run_cost(a, z):
        cm = _bucket(int(cs[a:z].max()))
        rm = _bucket(int(rs[a:z].max())) if rs[a:z].max() > 0 else 0
        return _bucket(z - a) * _front_flops(cm, rm, b) + _STEP_OVERHEAD_FLOPS, (cm, rm)

    best = (run_cost(0, m)[0], [0, m])
    if m > 1 and _MAX_STEPS_PER_LEVEL >= 2:
        cuts = sorted(set(onp.unique(onp.linspace(1, m - 1, min(m - 1, 16)).astype(int))))
        for x in cuts:
            c2 = run_cost(0, x)[0] + run_cost(x, m)[0]
            if c2 < best[0]:
                best = (c2, [0, x, m])
            if _MAX_STEPS_PER_LEVEL >= 3:
                for y in cuts:
                    if y <= x:
                        continue
                    c3 = run_cost(0, x)[0] + run_cost(x, y)[0] + run_cost(y, m)[0]
                    if c3 < best[0]:
                        best = (c3, [0, x, y, m])
    bounds = best[1]
    # Runs whose fronts pad to the same shape form one step: the caller keys a level's
    # steps by shape, so two runs of one shape would otherwise overwrite each other.
    out: dict = {}
    for a, z in zip(bounds[:-1], bounds[1:]):
        out.setdefault(run_cost(a, z)[1], []).extend(members[k] for k in srt[a:z])
    return list(out.items())


# Compile time grows with the number of distinct kernels (XLA compiles each fusion
# on its own, ~15-30 ms each; a batched step of factorisation and solves is ~13
# kernels). Runs of consecutive steps are therefore padded to one shape and scanned:
# at most this many segments per plan. 24 keeps the largest benchmark programs
# (44-52 steps) near 12 s of compile for 1.1-1.5x the unsegmented warm time
# (parking-garage 0.46 vs 0.41 s, sphere2500 0.98 vs 0.64 s); 10 ran 2.7x slower.
_MAX_SEGMENTS = 24


def _segment_steps(shapes, b: int, max_segments: int | None = None):
    """Cut the ordered steps ``shapes`` ``[(B, C, R), ...]`` into at most
    ``max_segments`` runs of consecutive steps, each padded to its run's largest
    ``(B, C, R)``, with the least padded cost (flops plus the per-step overhead).

    Returns ``[(start, stop, (B, C, R)), ...]``. Plans with no more steps than
    ``max_segments`` keep one step per segment (nothing is padded).
    """
    max_segments = _MAX_SEGMENTS if max_segments is None else max_segments
    k = len(shapes)
    if k <= max_segments:
        return [(a, a + 1, shapes[a]) for a in range(k)]
    cost = {}
    for a in range(k):
        bm = cm = rm = 0
        for z in range(a + 1, k + 1):
            bz, cz, rz = shapes[z - 1]
            bm, cm, rm = max(bm, bz), max(cm, cz), max(rm, rz)
            cost[a, z] = ((z - a) * (bm * _front_flops(cm, rm, b) + _STEP_OVERHEAD_FLOPS),
                          (bm, cm, rm))
    inf = float("inf")
    # best[m][z]: least cost of the first z steps in m segments; arg for the cut.
    best = [[inf] * (k + 1) for _ in range(max_segments + 1)]
    arg = [[0] * (k + 1) for _ in range(max_segments + 1)]
    best[0][0] = 0.0
    for m in range(1, max_segments + 1):
        for z in range(1, k + 1):
            for a in range(m - 1, z):
                c = best[m - 1][a] + cost[a, z][0]
                if c < best[m][z]:
                    best[m][z], arg[m][z] = c, a
    m = min(range(1, max_segments + 1), key=lambda q: best[q][k])
    cuts, z = [], k
    while m > 0:
        a = arg[m][z]
        cuts.append((a, z, cost[a, z][1]))
        z, m = a, m - 1
    return cuts[::-1]


def _pad_step(step, shape, zero: int, trash: int, n: int):
    """Pad one step's index maps ``(g11, g21, upd, cix, rix, pad)`` to ``shape``
    ``(B, C, R)``: padded fronts and columns read the zero block and get an identity
    diagonal, padded rows read zeros and write to the trash block."""
    bsz, cmax, rmax = shape
    out = _padded_step(bsz, cmax, rmax, zero, trash, n)
    for dst, src in zip(out, step):
        dst[tuple(slice(0, d) for d in src.shape)] = src
    return out


@jdc.pytree_dataclass
class SparsePlan:
    """Index maps of a supernodal Cholesky of one graph structure (a pytree).

    The numeric factorisation works on a store of ``store_blocks`` dense ``b x b``
    blocks; supernode ``s`` owns ``(c_s + r_s) * c_s`` of them (its panel, row-major
    in node blocks). Block ``store_blocks - 2`` stays zero (padded reads) and block
    ``store_blocks - 1`` takes dropped writes; node index ``num_nodes`` is the
    padding of vectors. Each batched step has index maps
    ``(gather11, gather21, update, cols, rows, pad)`` of shapes ``(B, C, C)``,
    ``(B, R, C)``, ``(B, R, R)``, ``(B, C)``, ``(B, R)``, ``(B, C)`` in node blocks:
    ``B`` supernodes of at most ``C`` column and ``R`` row nodes, padded. Steps of
    one tree level are independent; a level's steps precede the next level's.
    Consecutive steps are grouped into *segments* of one padded shape, stacked on a
    leading step axis ``S`` (``(S, B, C, C)``, ...) and run by one ``lax.scan``, so
    the compiled program holds one set of kernels per segment, not per step
    (see :func:`_segment_steps`).
    """

    diag_index: jax.Array
    """``(N,)`` store block of each node's diagonal block."""
    edge_index: jax.Array
    """``(E,)`` store block of block ``(i, j)`` of each edge (or "nothing")."""
    edge_index_t: jax.Array
    """``(E,)`` store block of block ``(j, i)`` (the transpose), or "nothing"."""
    segments: Tuple[Tuple[jax.Array, ...], ...]
    """Per segment the six index maps of its steps, stacked ``(S, B, ...)``."""
    store_blocks: jdc.Static[int]
    num_nodes: jdc.Static[int]
    block: jdc.Static[int]

    @property
    def num_steps(self) -> int:
        """Batched steps over all segments (from the static shapes; no device work)."""
        return sum(seg[0].shape[-4] for seg in self.segments)


def _padded_step(bsz: int, cmax: int, rmax: int, read: int, write: int, n: int):
    """Index maps of an all-padding batched step (filled in by the caller)."""
    return (
        onp.full((bsz, cmax, cmax), read),
        onp.full((bsz, rmax, cmax), read),
        onp.full((bsz, rmax, rmax), write),
        onp.full((bsz, cmax), n),
        onp.full((bsz, rmax), n),
        onp.ones((bsz, cmax), bool),
    )


def _plan_arrays(i, j, valid, free, block: int):
    n = free.shape[0]
    e = i.shape[0]
    fr = onp.flatnonzero(free)
    adj: List[set] = [set() for _ in range(n)]
    use = valid & free[i] & free[j] & (i != j)
    for a, c in zip(i[use].tolist(), j[use].tolist()):
        adj[a].add(c)
        adj[c].add(a)
    order = nested_dissection(adj, [int(u) for u in fr])
    supers, parents = symbolic(adj, order)

    offsets, size = [], 0
    owner = onp.full(n, -1)
    colpos = onp.zeros(n, int)
    for s, sn in enumerate(supers):
        offsets.append(size)
        size += (len(sn.cols) + len(sn.rows)) * len(sn.cols)
        owner[sn.cols] = s
        colpos[sn.cols] = onp.arange(len(sn.cols))
    offsets = onp.asarray(offsets, int)
    ncols = onp.asarray([len(sn.cols) for sn in supers], int)
    # Position of node u in the rows (C_s then R_s) of panel s, as sorted keys
    # s * n + u: memory linear in the panels (a dense (supernodes, n) table is quadratic
    # in n, 4.7 GB for a batch plan of 1024 x 32 rooms).
    row_keys = onp.asarray(
        [s * n + u for s, sn in enumerate(supers) for u in sn.cols + sn.rows], onp.int64
    )
    row_vals = onp.asarray([p for sn in supers for p in range(len(sn.cols) + len(sn.rows))], int)
    srt = onp.argsort(row_keys)
    row_keys, row_vals = row_keys[srt], row_vals[srt]
    none = size

    def rowpos(t, row_nodes):
        q = onp.asarray(t, onp.int64) * n + row_nodes
        if row_keys.size == 0:
            return onp.full(q.shape, -1)
        at = onp.minimum(onp.searchsorted(row_keys, q), row_keys.size - 1)
        return onp.where(row_keys[at] == q, row_vals[at], -1)

    def where(row_nodes, col_nodes):
        """Store block of ``(row, col)`` in the panel owning ``col`` (or ``none``)."""
        t = owner[col_nodes]
        rp = rowpos(t, row_nodes)
        idx = offsets[t] + rp * ncols[t] + colpos[col_nodes]
        return onp.where(rp >= 0, idx, none)

    diag_index = onp.full(n, none)
    diag_index[fr] = where(fr, fr)
    edge_index = onp.full(e, none)
    edge_index_t = onp.full(e, none)
    k = onp.flatnonzero(use)
    edge_index[k] = where(i[k], j[k])
    edge_index_t[k] = where(j[k], i[k])

    height = [0] * len(supers)
    for s, q in enumerate(parents):  # children come before parents
        if q >= 0:
            height[q] = max(height[q], height[s] + 1)
    nlev = max(height) + 1 if supers else 0
    by_level: List[List[int]] = [[] for _ in range(nlev)]
    for s, h in enumerate(height):
        by_level[h].append(s)

    # Within a level, supernodes of similar size share one batched step (padding
    # every front of a level to the level's largest would cost up to 100x the flops).
    levels = {}
    for h, members in enumerate(by_level):
        for (cmax, rmax), group in _split_level(
            [len(supers[s].cols) for s in members], [len(supers[s].rows) for s in members],
            members, block,
        ):
            g11, g21, upd, cix, rix, pad = _padded_step(
                _bucket(len(group)), cmax, rmax, none, none, n)
            for t, s in enumerate(group):
                sn = supers[s]
                c, r = len(sn.cols), len(sn.rows)
                full = offsets[s] + onp.arange((c + r) * c).reshape(c + r, c)
                g11[t, :c, :c] = full[:c]
                g21[t, :r, :c] = full[c:]
                pad[t, :c] = False
                cix[t, :c] = sn.cols
                if r:
                    rn = onp.asarray(sn.rows)
                    rix[t, :r] = rn
                    # Block (x, y) of U = L21 L21^T updates block (rows[x], rows[y]).
                    upd[t, :r, :r] = where(rn[:, None], rn[None, :])
            levels[(h, cmax, rmax)] = (g11, g21, upd, cix, rix, pad)
    return diag_index, edge_index, edge_index_t, levels, size


def _graph_structure(graph):
    i = onp.asarray(graph.edges.i)
    j = onp.asarray(graph.edges.j)
    valid = onp.asarray(graph.edges.valid)
    mask = onp.asarray(graph.node_mask)
    anchor = onp.asarray(graph.anchor)
    return i, j, valid, mask, anchor


def plan_sparse(graph, block: int) -> SparsePlan:
    """Plan the supernodal Cholesky of a concrete graph's normal equations.

    ``block`` is the dof per node (7 Sim(3), 6 SE(3)). Only free nodes (live and not
    the anchor) and valid edges between two distinct free nodes enter the structure;
    every other block is dropped (fixed nodes' increments are zero). A stacked graph
    (leading batch axis) gives a stacked plan: each graph keeps its own ordering and
    panels, and the level shapes are the largest over the batch, so the plan runs
    under ``jax.vmap``.
    """
    i, j, valid, mask, anchor = _graph_structure(graph)
    batched = mask.ndim == 2
    if not batched:
        i, j, valid, mask, anchor = i[None], j[None], valid[None], mask[None], anchor[None]
    raws = []
    for k in range(mask.shape[0]):
        free = mask[k] & (onp.arange(mask.shape[1]) != int(anchor[k]))
        raws.append(_plan_arrays(i[k], j[k], valid[k], free, block))
    return _finish(raws, mask.shape[1], block, batched)


@jdc.pytree_dataclass
class BatchPlan:
    """One plan for a stack of ``num_graphs`` graphs factorised as one block-diagonal
    system (a pytree; used unbatched inside ``jax.vmap`` over the graphs).

    Under ``vmap`` every graph's blocks are laid side by side (graph ``g``'s node
    ``k`` is node ``g N + k``) and factorised in one pass: each graph is a separate
    tree of the elimination forest, so a level's fronts of *all* graphs form one
    batched step. A stacked :class:`SparsePlan` instead pads every graph's steps to
    the largest and gathers per graph, which XLA's CPU backend runs slowly.
    """

    plan: SparsePlan
    """The plan of the ``num_graphs * N``-node block-diagonal structure."""
    num_graphs: jdc.Static[int]

    @property
    def num_steps(self) -> int:
        return self.plan.num_steps

    @property
    def num_nodes(self) -> int:
        """Node slots per graph."""
        return self.plan.num_nodes // self.num_graphs

    @property
    def block(self) -> int:
        return self.plan.block


def plan_batch(graph, block: int) -> BatchPlan:
    """:class:`BatchPlan` of a concrete stacked graph (leading batch axis)."""
    i, j, valid, mask, anchor = _graph_structure(graph)
    if mask.ndim != 2:
        raise field_error("graph", None, "plan_batch needs a stacked graph (leading batch axis)")
    g, n = mask.shape
    off = (onp.arange(g) * n)[:, None]
    free = mask & (onp.arange(n)[None, :] != anchor.reshape(g, 1))
    raw = _plan_arrays(
        (i + off).reshape(-1), (j + off).reshape(-1), valid.reshape(-1), free.reshape(-1), block
    )
    return BatchPlan(plan=_finish([raw], g * n, block, batched=False), num_graphs=g)


def _finish(raws, n: int, block: int, batched: bool) -> SparsePlan:
    # Two spare blocks past the panels: ``zero`` (read by padded gathers, never
    # written) and ``trash`` (target of dropped scatters, never read).
    size = _bucket(max(r[4] for r in raws) + 2)
    zero, trash = size - 2, size - 1
    keys = sorted(set().union(*(r[3].keys() for r in raws)))
    shapes = [
        (max(r[3][k][0].shape[0] for r in raws if k in r[3]), k[1], k[2]) for k in keys
    ]

    def stack(xs, dtype=onp.int32):
        # Cast on the host and device_put: ``jnp.asarray`` stages a small jitted copy
        # that compiles once per array shape (~1 s for a plan's ~100 shapes).
        return jax.device_put(onp.ascontiguousarray(onp.stack(xs) if batched else xs[0], dtype))

    def graph_step(raw, k, shape):
        """Graph ``raw``'s step ``keys[k]`` padded to ``shape``, its "nothing" index
        (``raw[4]``, the graph's own panel size) renamed to the zero / trash blocks."""
        if keys[k] not in raw[3]:
            return _padded_step(*shape, zero, trash, n)
        old = raw[4]
        g11, g21, upd, cix, rix, pad = raw[3][keys[k]]
        step = (onp.where(g11 >= old, zero, g11), onp.where(g21 >= old, zero, g21),
                onp.where(upd >= old, trash, upd), cix, rix, pad)
        return _pad_step(step, shape, zero, trash, n)

    segments = []
    for a, z, shape in _segment_steps(shapes, block):
        per = [[graph_step(raw, k, shape) for k in range(a, z)] for raw in raws]
        segments.append(
            tuple(
                stack(
                    [onp.stack([st[q] for st in steps]) for steps in per],
                    onp.int32 if q < 5 else bool,
                )
                for q in range(6)
            )
        )

    def renamed(q):
        return [onp.where(r[q] >= r[4], trash, r[q]) for r in raws]

    return SparsePlan(
        diag_index=stack(renamed(0)),
        edge_index=stack(renamed(1)),
        edge_index_t=stack(renamed(2)),
        segments=tuple(segments),
        store_blocks=size,
        num_nodes=n,
        block=block,
    )


def plan_stats(plan: SparsePlan) -> dict:
    """Number of batched steps and of segments (runs of steps of one padded shape,
    one scan each), each segment's padded step shape ``(B, C, R)`` in scalars and the
    dense flops of one (padded) factorisation. Steps >= tree levels (a level is split
    into at most three steps)."""
    b = plan.block
    shapes, counts = [], []
    for lv in plan.segments:
        counts.append(lv[0].shape[-4])
        shapes.append((lv[0].shape[-3], lv[0].shape[-1] * b, lv[1].shape[-2] * b))
    flops = sum(
        s * bs * (c**3 / 3 + r * c * c + r * r * c) for s, (bs, c, r) in zip(counts, shapes)
    )
    return dict(
        steps=sum(counts), segments=len(shapes), steps_per_segment=counts, shapes=shapes,
        flops=flops, store_blocks=plan.store_blocks,
    )
