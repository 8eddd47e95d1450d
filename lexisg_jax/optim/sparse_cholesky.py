"""Sparse direct solver for the block-sparse normal equations: supernodal Cholesky.

The sparsity of ``H = J^T W J`` is the room graph itself (one ``b x b`` block per
node and per edge), so it is known on the host before anything is traced. The
solver is split accordingly:

* :func:`plan_sparse` (host, numpy; once per graph *structure*;
  :mod:`sparse_planning`, with the ordering in :mod:`sparse_ordering`) orders the free
  nodes by nested dissection, computes the elimination tree and the filled column
  structure at node-block granularity, groups columns into supernodes (fundamental
  supernodes, plus chain amalgamation of small ones) and schedules them by height
  in the supernodal tree. Every supernode ``s`` owns a dense panel ``[C_s; R_s] x C_s``
  (its columns and the rows below them). The plan is a pytree of integer index maps
  whose array shapes are padded to buckets, so graphs of similar size share one
  compiled program, and plans of several graphs stack for ``jax.vmap``.
* :func:`factor` / :func:`solve` (traced, jittable, vmappable) assemble the panels
  by scatter-add, then factor level by level: the supernodes of a level are
  processed in at most three batched steps (grouped by front size, to bound the
  padding), each one batched dense Cholesky, triangular solve and update
  ``U = L21 L21^T``, whose entries are scatter-added into the ancestors' panels
  (right-looking). The triangular solves run over the same levels. Runs of
  consecutive steps are padded to one shape and run by one ``lax.scan`` (at most
  ``_MAX_SEGMENTS`` segments per plan), because compile time grows with the number
  of distinct kernels in the program.

Cost per factorisation is that of the fill of the nested-dissection order (for a
walk with loop closures a few dense ``7 k x 7 k`` blocks per level), and the
number of sequential steps is the height of the supernodal tree (``O(log N)``
levels for chain-like graphs), not ``N``. Nothing raises inside jit: an indefinite
matrix gives NaN, which the LM step rejects like the dense solver's.
"""

from __future__ import annotations

from typing import NamedTuple, Tuple

import jax
from jax import numpy as jnp

from .sparse_planning import BatchPlan, SparsePlan, plan_batch, plan_sparse, plan_stats

__all__ = [
    "SparsePlan", "BatchPlan", "Factor", "plan_sparse", "plan_batch", "factor", "solve",
    "factor_solve", "plan_stats",
]


class Factor(NamedTuple):
    """Per segment ``(L11, L21)``: ``(S, B, Cb, Cb)`` lower Cholesky blocks and
    ``(S, B, Rb, Cb)``, one entry per step of the segment."""

    blocks: Tuple[Tuple[jax.Array, jax.Array], ...]


def _to_dense(blocks: jax.Array) -> jax.Array:
    """``(B, P, Q, b, b)`` -> ``(B, P b, Q b)``."""
    bs, p, q, b, _ = blocks.shape
    return jnp.transpose(blocks, (0, 1, 3, 2, 4)).reshape(bs, p * b, q * b)


def _to_blocks(dense: jax.Array, b: int) -> jax.Array:
    """``(B, P b, Q b)`` -> ``(B, P, Q, b, b)``."""
    bs, pb, qb = dense.shape
    return jnp.transpose(dense.reshape(bs, pb // b, b, qb // b, b), (0, 1, 3, 2, 4))


def _scan(step, carry, xs, reverse: bool = False):
    """``lax.scan`` of ``step`` over the leading axis of ``xs``; a single step runs
    unrolled (no loop)."""
    if jax.tree_util.tree_leaves(xs)[0].shape[0] == 1:
        carry, y = step(carry, jax.tree_util.tree_map(lambda a: a[0], xs))
        return carry, jax.tree_util.tree_map(lambda a: a[None], y)
    return jax.lax.scan(step, carry, xs, reverse=reverse)


def _assemble(plan: SparsePlan, diag: jax.Array, hij: jax.Array) -> jax.Array:
    b = diag.shape[-1]
    index = jnp.concatenate([plan.diag_index, plan.edge_index, plan.edge_index_t])
    blocks = jnp.concatenate([diag, hij, jnp.swapaxes(hij, -1, -2)])
    # Blocks flattened to rows of b*b scalars: with a (blocks, b, b) store XLA chose a
    # transposed layout for it and every scatter-add of updates became strided.
    store = jnp.zeros((plan.store_blocks, b * b), diag.dtype)
    return store.at[index].add(blocks.reshape(-1, b * b))


def _factor_step(store, maps, b: int):
    """One batched step: ``L11``, ``L21`` of its fronts and the updated store."""
    g11, g21, upd, pad = maps
    a11 = _to_dense(store[g11].reshape(g11.shape + (b, b)))
    padc = jnp.repeat(pad, b, axis=-1)
    a11 = a11 + padc[..., None] * jnp.eye(a11.shape[-1], dtype=a11.dtype)
    l11 = jax.lax.linalg.cholesky(a11, symmetrize_input=False)
    if g21.shape[-2] == 0:
        return store, l11, jnp.zeros(l11.shape[:1] + (0, l11.shape[-1]), l11.dtype)
    a21 = _to_dense(store[g21].reshape(g21.shape + (b, b)))
    # L21 = A21 L11^-T
    l21 = jax.lax.linalg.triangular_solve(l11, a21, left_side=False, lower=True, transpose_a=True)
    u = -_to_blocks(jnp.einsum("brc,bsc->brs", l21, l21), b)
    return store.at[upd].add(u.reshape(u.shape[:-2] + (b * b,))), l11, l21


# The working vector of the triangular solves has one row past the nodes, the padding
# slot: padded columns read it and padded rows add to it, but only zeros while every
# front is finite (padded rows of L21 and padded columns of L11^-1 are zero), so it is
# reset only where a failed front must not reach other graphs (``isolate``).


def _forward_step(w, l11, l21, cix, rix, isolate: bool = False):
    """Forward substitution over one step's fronts: ``y = L11^-1 w[cols]``, then
    ``w[rows] -= L21 y``. ``isolate``: zero the shared padding slot afterwards (it only
    receives zeros from finite fronts, but ``0 * NaN`` from a failed one, which would
    reach every front that reads padding: other graphs, under a batch plan)."""
    b = w.shape[-1]
    rc = w[cix].reshape(cix.shape[0], -1)
    y = jax.lax.linalg.triangular_solve(l11, rc[..., None], left_side=True, lower=True)[..., 0]
    if rix.shape[-1]:
        w = w.at[rix].add(-jnp.einsum("brc,bc->br", l21, y).reshape(rix.shape + (b,)))
    if isolate:
        w = w.at[-1].set(0.0)
    return w, y


def _backward(plan: SparsePlan, fac: Factor, ys, x, isolate: bool = False):
    b = x.shape[-1]

    def step(x, xs):
        l11, l21, cix, rix, y = xs
        if rix.shape[-1]:
            y = y - jnp.einsum("brc,br->bc", l21, x[rix].reshape(rix.shape[0], -1))
        xc = jax.lax.linalg.triangular_solve(
            l11, y[..., None], left_side=True, lower=True, transpose_a=True
        )[..., 0]
        x = x.at[cix].set(xc.reshape(cix.shape + (b,)))
        return (x.at[-1].set(0.0) if isolate else x), None

    for (l11, l21), (_, _, _, cix, rix, _), y in zip(
        reversed(fac.blocks), reversed(plan.segments), reversed(ys)
    ):
        x, _ = _scan(step, x, (l11, l21, cix, rix, y), reverse=True)
    return x


def factor(plan: SparsePlan, diag: jax.Array, hij: jax.Array) -> Factor:
    """Cholesky factor of the matrix with diagonal blocks ``diag`` ``(N, b, b)`` and
    edge blocks ``hij`` ``(E, b, b)`` (block ``(i, j)``; ``(j, i)`` is its transpose).

    Blocks the plan drops (fixed nodes, invalid edges) are ignored.
    """
    b = diag.shape[-1]

    def step(store, maps):
        store, l11, l21 = _factor_step(store, maps, b)
        return store, (l11, l21)

    store = _assemble(plan, diag, hij)
    out = []
    for g11, g21, upd, _, _, pad in plan.segments:
        store, blocks = _scan(step, store, (g11, g21, upd, pad))
        out.append(blocks)
    return Factor(tuple(out))


def solve(plan: SparsePlan, fac: Factor, rhs: jax.Array) -> jax.Array:
    """Solve ``L L^T x = rhs`` for ``rhs`` ``(N, b)``; rows outside the plan get 0."""
    n, b = rhs.shape
    w = jnp.concatenate([rhs, jnp.zeros((1, b), rhs.dtype)])

    def step(w, xs):
        return _forward_step(w, *xs)

    ys = []
    for (l11, l21), (_, _, _, cix, rix, _) in zip(fac.blocks, plan.segments):
        w, y = _scan(step, w, (l11, l21, cix, rix))
        ys.append(y)
    return _backward(plan, fac, ys, jnp.zeros_like(w))[:n]


def factor_solve(
    plan: SparsePlan, diag: jax.Array, hij: jax.Array, rhs: jax.Array, isolate: bool = False
):
    """:func:`factor` and :func:`solve` in one pass: the forward substitution runs
    inside the factorisation's scans (one scan per segment fewer, so fewer kernels
    to compile and run). Returns ``(x, factor)``. ``isolate``: a failed (indefinite or
    non-finite) front spoils only its own tree of the elimination forest, not the
    others through the shared padding slot (needed when the trees are different
    graphs, :class:`BatchPlan`)."""
    n, b = rhs.shape

    def step(carry, maps):
        store, w = carry
        g11, g21, upd, cix, rix, pad = maps
        store, l11, l21 = _factor_step(store, (g11, g21, upd, pad), b)
        w, y = _forward_step(w, l11, l21, cix, rix, isolate)
        return (store, w), (l11, l21, y)

    carry = (_assemble(plan, diag, hij), jnp.concatenate([rhs, jnp.zeros((1, b), rhs.dtype)]))
    blocks, ys = [], []
    for maps in plan.segments:
        carry, (l11, l21, y) = _scan(step, carry, maps)
        blocks.append((l11, l21))
        ys.append(y)
    fac = Factor(tuple(blocks))
    return _backward(plan, fac, ys, jnp.zeros_like(carry[1]), isolate)[:n], fac
