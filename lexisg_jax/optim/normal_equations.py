"""Block-sparse Gauss-Newton normal equations of the room graph.

Each edge touches two ``b x b`` blocks (``b`` = 7 in Sim(3), 6 in SE(3)); with
weighted whitened Jacobian blocks ``A = de/d delta_i``, ``B = de/d delta_j`` the edge
adds ``w A^T A``, ``w B^T B`` on the diagonal, ``w A^T B`` off it, and ``w A^T e``,
``w B^T e`` to the gradient. Nodes that are not free (the anchor, which fixes the
gauge, and padded nodes) get an identity block and a zero right-hand side, so
their increment is exactly zero.

Two forms: a dense ``(N b, N b)`` matrix (scatter-add of blocks) for Cholesky, and
a matrix-free product plus block-Jacobi preconditioner for conjugate gradients.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
from jax import numpy as jnp

__all__ = [
    "BlockSystem",
    "build_system",
    "system_from_blocks",
    "damping_diagonal",
    "dense_matrix", "matvec", "diagonal_blocks"]


class BlockSystem(NamedTuple):
    """Edge blocks of ``H = J^T W J`` and the gradient ``g = J^T W e``."""

    i: jax.Array
    j: jax.Array
    hii: jax.Array
    """``(E, b, b)``"""
    hjj: jax.Array
    hij: jax.Array
    """``(E, b, b)``: block ``(i, j)``; block ``(j, i)`` is its transpose."""
    diag: jax.Array
    """``(N, b, b)``: summed diagonal blocks (fixed nodes: zero)."""
    grad: jax.Array
    """``(N, b)`` gradient (fixed nodes: zero)."""
    free: jax.Array
    """``(N,)`` bool."""


def _node_sum(i, j, bi, bj, free: jax.Array) -> jax.Array:
    """Per-node sums of edge blocks ``bi`` (at nodes ``i``) and ``bj`` (at ``j``); zero on fixed nodes.

    Two in-place scatters into one buffer, the fixed-node mask applied to the
    ``(N, ...)`` sums: concatenating the ``(E, ...)`` blocks first would copy them.
    """
    n = free.shape[0]
    out = jax.ops.segment_sum(bi, i, n)
    out = out.at[j].add(bj)
    return out * free.astype(out.dtype).reshape((n,) + (1,) * (out.ndim - 1))


def system_from_blocks(i, j, hii, hjj, hij, gi, gj, free) -> BlockSystem:
    """Assemble per-edge Hessian blocks ``(E, b, b)`` and gradient blocks ``(E, b)``."""
    diag = _node_sum(i, j, hii, hjj, free)
    grad = _node_sum(i, j, gi, gj, free)
    return BlockSystem(i=i, j=j, hii=hii, hjj=hjj, hij=hij, diag=diag, grad=grad, free=free)


def _gram(x: jax.Array, y: jax.Array) -> jax.Array:
    """``x^T y`` per edge for ``(E, m, p)``, ``(E, m, q)``, as ``m`` unrolled outer products.

    A single elementwise loop kernel: for these tiny blocks it is faster than
    XLA's batched dot (which loops over the edges calling a matrix product).
    """
    return sum(x[:, k, :, None] * y[:, k, None, :] for k in range(x.shape[1]))


def build_system(i, j, a, b, e, w, free) -> BlockSystem:
    """Gauss-Newton blocks from whitened Jacobian blocks ``a``, ``b``, residuals, weights.

    Robust losses by iterative reweighting: edge weight ``w = rho'(|e|^2)`` on both
    the Hessian blocks ``w J^T J`` and the gradient ``w J^T e``.
    """
    wa = a * w[:, None, None]
    wb = b * w[:, None, None]
    hii = _gram(wa, a)
    hjj = _gram(wb, b)
    hij = _gram(wa, b)
    gi = _gram(wa, e[:, :, None])[..., 0]
    gj = _gram(wb, e[:, :, None])[..., 0]
    return system_from_blocks(i, j, hii, hjj, hij, gi, gj, free)


def damping_diagonal(system: BlockSystem, diagonal_damping: bool) -> jax.Array:
    """``(N, b)`` the damping matrix ``D``'s diagonal (zero on fixed nodes)."""
    f = system.free.astype(system.diag.dtype)[:, None]
    if diagonal_damping:
        d = jnp.diagonal(system.diag, axis1=-2, axis2=-1)
        return jnp.maximum(d, 1e-12) * f
    return jnp.ones(system.grad.shape, system.diag.dtype) * f


def dense_matrix(system: BlockSystem, damp: jax.Array) -> jax.Array:
    """``(N b, N b)`` matrix ``H + diag(damp)`` with identity on fixed nodes.

    One scatter-add of all ``b x b`` blocks (damped diagonal blocks, ``H_ij`` and
    ``H_ji``) straight into the ``(N, b, N, b)`` layout, so no transpose follows.
    """
    n, nb = system.grad.shape
    dt = system.hij.dtype
    fe = (system.free[system.i] & system.free[system.j]).astype(dt)[:, None, None]
    hij = system.hij * fe
    blocks = jnp.concatenate([diagonal_blocks(system, damp), hij, jnp.swapaxes(hij, -1, -2)])
    idx = jnp.arange(n, dtype=system.i.dtype)
    rows = jnp.concatenate([idx, system.i, system.j])
    cols = jnp.concatenate([idx, system.j, system.i])
    dnums = jax.lax.ScatterDimensionNumbers(
        update_window_dims=(1, 2),
        inserted_window_dims=(0, 2),
        scatter_dims_to_operand_dims=(0, 2),
    )
    h = jax.lax.scatter_add(
        jnp.zeros((n, nb, n, nb), dt),
        jnp.stack([rows, cols], axis=-1),
        blocks,
        dnums,
        indices_are_sorted=False,
        unique_indices=False,
        mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )
    return h.reshape(n * nb, n * nb)


def matvec(system: BlockSystem, damp: jax.Array, x: jax.Array) -> jax.Array:
    """``(H + diag(damp)) x`` matrix-free, ``x`` ``(N, b)``; identity on fixed nodes."""
    n = x.shape[0]
    f = system.free.astype(x.dtype)[:, None]
    xf = x * f
    xi, xj = xf[system.i], xf[system.j]
    yi = jnp.einsum("eab,eb->ea", system.hij, xj)
    yj = jnp.einsum("eba,eb->ea", system.hij, xi)
    y = jnp.einsum("nab,nb->na", system.diag, xf)
    y = y + jax.ops.segment_sum(yi, system.i, n) + jax.ops.segment_sum(yj, system.j, n)
    return y * f + damp * xf + (1.0 - f) * x


def diagonal_blocks(system: BlockSystem, damp: jax.Array) -> jax.Array:
    """``(N, b, b)`` diagonal blocks of ``H + diag(damp)`` (identity on fixed nodes)."""
    nb = system.grad.shape[-1]
    eye = jnp.eye(nb, dtype=system.diag.dtype)
    fixed = (~system.free).astype(system.diag.dtype)[:, None, None]
    return system.diag + damp[:, :, None] * eye + fixed * eye
