"""Linear solvers for the damped normal equations: dense Cholesky, sparse supernodal
Cholesky (:mod:`sparse_cholesky`) and block-Jacobi PCG.

All take a :class:`~lexisg_jax.optim.normal_equations.BlockSystem`, never raise,
and return non-finite values on failure (an indefinite matrix), which the LM
step then rejects.
"""

from __future__ import annotations

from typing import Callable

import jax
from jax import numpy as jnp

from ..errors import LexisgError
from . import sparse_cholesky
from .normal_equations import BlockSystem, dense_matrix, diagonal_blocks, matvec

__all__ = ["solve_dense", "solve_sparse", "solve_cg", "pcg"]


def solve_dense(system: BlockSystem, damp: jax.Array, rhs: jax.Array) -> jax.Array:
    """Solve ``(H + diag(damp)) x = rhs`` by dense Cholesky, ``rhs`` ``(N, b)``."""
    h = dense_matrix(system, damp)
    c = jnp.linalg.cholesky(h)
    x = jax.scipy.linalg.cho_solve((c, True), rhs.reshape(-1))
    return x.reshape(rhs.shape)


def solve_sparse(plan, system: BlockSystem, damp: jax.Array, rhs: jax.Array) -> jax.Array:
    """Solve ``(H + diag(damp)) x = rhs`` by supernodal Cholesky on ``plan``'s structure.

    Fixed nodes (not in the plan) get ``x = 0``, as in the dense solve. With a
    :class:`~lexisg_jax.optim.sparse_cholesky.BatchPlan` this must run under
    ``jax.vmap`` over the plan's graphs (:func:`_solve_in_batch`).
    """
    if isinstance(plan, sparse_cholesky.BatchPlan):
        return _solve_in_batch(plan, system, damp, rhs)
    x, _ = sparse_cholesky.factor_solve(plan, diagonal_blocks(system, damp), system.hij, rhs)
    return x


@jax.custom_batching.custom_vmap
def _solve_in_batch(plan, system: BlockSystem, damp: jax.Array, rhs: jax.Array) -> jax.Array:
    """One graph's solve with a batch plan: only meaningful under ``vmap`` (the rule
    below factorises the whole batch at once). Called for one graph it returns NaN,
    which the LM step rejects, rather than a wrong answer."""
    return jnp.full_like(rhs, jnp.nan)


@_solve_in_batch.def_vmap
def _solve_in_batch_rule(axis_size, in_batched, plan, system, damp, rhs):
    plan_batched = any(jax.tree_util.tree_leaves(in_batched[0]))
    if plan_batched or axis_size != plan.num_graphs:
        raise LexisgError(
            f"plan: a BatchPlan of {plan.num_graphs} graphs is used unbatched inside "
            f"jax.vmap over exactly those graphs (got a batch of {axis_size}"
            f"{', with the plan batched' if plan_batched else ''})"
        )

    def full(x, batched):
        return x if batched else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))

    system, damp, rhs = jax.tree_util.tree_map(
        full, (system, damp, rhs), tuple(in_batched[1:])
    )
    b = rhs.shape[-1]
    diag = jax.vmap(diagonal_blocks)(system, damp)
    x, _ = sparse_cholesky.factor_solve(
        plan.plan, diag.reshape(-1, b, b), system.hij.reshape(-1, b, b), rhs.reshape(-1, b),
        isolate=True,  # one graph's failed front must not reach the others
    )
    return x.reshape(rhs.shape), True


def pcg(
    apply: Callable[[jax.Array], jax.Array],
    precond: Callable[[jax.Array], jax.Array],
    rhs: jax.Array,
    tolerance: float,
    max_iterations: int,
) -> tuple[jax.Array, jax.Array]:
    """Preconditioned conjugate gradients from zero; returns ``(x, iterations)``.

    Stops when ``|r| <= tolerance |rhs|`` (2-norms) or after ``max_iterations``.
    """
    x0 = jnp.zeros_like(rhs)
    r0 = rhs
    z0 = precond(r0)
    rz0 = jnp.vdot(r0, z0)
    bound = (tolerance**2) * jnp.vdot(rhs, rhs)

    def cond(c):
        _, r, _, _, _, k = c
        return (k < max_iterations) & (jnp.vdot(r, r) > bound)

    def body(c):
        x, r, z, p, rz, k = c
        ap = apply(p)
        pap = jnp.vdot(p, ap)
        alpha = rz / jnp.where(pap != 0, pap, 1.0)
        x = x + alpha * p
        r = r - alpha * ap
        z = precond(r)
        rz_new = jnp.vdot(r, z)
        beta = rz_new / jnp.where(rz != 0, rz, 1.0)
        p = z + beta * p
        return x, r, z, p, rz_new, k + 1

    x, _, _, _, _, k = jax.lax.while_loop(
        cond, body, (x0, r0, z0, z0, rz0, jnp.asarray(0))
    )
    return x, k


def block_jacobi(blocks: jax.Array) -> Callable[[jax.Array], jax.Array]:
    """Preconditioner applying the inverses of ``(N, b, b)`` SPD diagonal blocks."""
    c = jnp.linalg.cholesky(blocks)
    eye = jnp.eye(blocks.shape[-1], dtype=blocks.dtype)
    inv_c = jax.scipy.linalg.solve_triangular(
        c, jnp.broadcast_to(eye, blocks.shape), lower=True
    )
    inv = jnp.einsum("nka,nkb->nab", inv_c, inv_c)
    return lambda r: jnp.einsum("nab,nb->na", inv, r)


def solve_cg(
    system: BlockSystem,
    damp: jax.Array,
    rhs: jax.Array,
    tolerance: float,
    max_iterations: int,
    preconditioner: str = "block_jacobi",
) -> tuple[jax.Array, jax.Array]:
    """Solve ``(H + diag(damp)) x = rhs`` matrix-free by preconditioned CG.

    ``preconditioner``: ``"block_jacobi"`` (inverse diagonal blocks) or ``"chain"``
    (:func:`chain_preconditioner`).
    """
    if preconditioner == "chain":
        precond = chain_preconditioner(system, damp)
    else:
        precond = block_jacobi(diagonal_blocks(system, damp))
    return pcg(lambda v: matvec(system, damp, v), precond, rhs, tolerance, max_iterations)


def chain_preconditioner(system, damp: jax.Array) -> Callable[[jax.Array], jax.Array]:
    """Exact inverse of the block-tridiagonal part of ``H + diag(damp)``.

    Keeps the diagonal blocks and the off-diagonal blocks of edges between
    consecutive node slots ``(k, k + 1)`` (the walk / odometry chain of room graphs
    and g2o files); the other edges keep only their diagonal contributions. That
    matrix is a sum of positive semi-definite edge terms plus the damping (and the
    identity on fixed nodes), hence SPD. It is factorised by a block LDL^T scan
    (``S_k = D_k - B_{k-1}^T S_{k-1}^-1 B_{k-1}``) and applied by a forward and a
    backward scan, ``O(N b^3)`` per application.
    """
    n, nb = damp.shape
    blocks = diagonal_blocks(system, damp)
    f = system.free
    i, j = system.i, system.j
    fe = (f[i] & f[j]).astype(blocks.dtype)[:, None, None]
    up = (j == i + 1)[:, None, None]
    dn = (i == j + 1)[:, None, None]
    hij = system.hij * fe
    b = jax.ops.segment_sum(jnp.where(up, hij, 0.0), i, n) + jax.ops.segment_sum(
        jnp.where(dn, jnp.swapaxes(hij, -1, -2), 0.0), j, n
    )  # b[k] = block (k, k + 1); b[n - 1] unused
    b = b.at[n - 1].set(0.0)
    eye = jnp.eye(nb, dtype=blocks.dtype)

    def factor(s_inv_prev, xs):
        d, b_prev = xs
        s = d - b_prev.T @ s_inv_prev @ b_prev
        s_inv = jnp.linalg.inv(0.5 * (s + s.T))
        return s_inv, s_inv

    b_prev = jnp.concatenate([jnp.zeros((1, nb, nb), blocks.dtype), b[:-1]], axis=0)
    _, s_inv = jax.lax.scan(factor, jnp.zeros((nb, nb), blocks.dtype), (blocks, b_prev))
    del eye

    def apply(r):
        def fwd(z_prev, xs):
            rk, bp, sp = xs
            z = rk - bp.T @ (sp @ z_prev)
            return z, z

        s_prev = jnp.concatenate([jnp.zeros((1, nb, nb), r.dtype), s_inv[:-1]], axis=0)
        _, z = jax.lax.scan(fwd, jnp.zeros((nb,), r.dtype), (r, b_prev, s_prev))

        def bwd(x_next, xs):
            zk, bk, sk = xs
            x = sk @ (zk - bk @ x_next)
            return x, x

        _, x = jax.lax.scan(bwd, jnp.zeros((nb,), r.dtype), (z, b, s_inv), reverse=True)
        return x

    return apply
