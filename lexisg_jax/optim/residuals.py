"""Whitened between-factor residuals, their per-edge Jacobians, and the cost.

For an edge ``(i, j)`` with measurement ``Z`` and square-root information ``S``
the residual is ``r = Log(Z^-1 T_i^-1 T_j)`` and the whitened residual ``e = S r``,
as GTSAM's ``BetweenFactorSimilarity3`` (tangent order aside). Poses are
perturbed on the right, ``T <- T exp(delta)``, so with ``T_ij = T_i^-1 T_j`` and
``E = Z^-1 T_ij``

    de/d delta_j = S Jr^-1(r),    de/d delta_i = -S Jr^-1(r) Ad(T_ij^-1),

with the inverse right Jacobian evaluated in closed form as the Bernoulli series
``Jr^-1(r) = I + ad_r / 2 + sum_k B_2k / (2k)! ad_r^2k`` up to ``ad_r^8`` (three
batched 7x7 products). It is exact to rounding for residuals below ~0.3 (truncation
``~2e-8 |ad_r|^10``; whitened-noise-sized residuals are far smaller) and a close
approximation beyond,
where it only shapes the LM step, not the optimum of inlier-dominated problems.
The group arithmetic is component-wise (:mod:`lean_sim3`), batched over edge
columns with each stage written to a buffer of its own; the 7x7 blocks are built
per edge under ``vmap``. No autodiff in the solver's inner loop, so compiles are short.

In SE(3) mode only the rotation-translation part is used: the whitened residual is
``S[:6, :6] r[:6]`` and the Jacobian columns of the scale are dropped.

Padded edges (``valid == False``) are evaluated on identity stand-ins and then
zeroed with ``where``, so they contribute nothing and cannot leak NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
from jax import numpy as jnp

from ..graph import RoomPoseGraph
from . import lean_sim3 as L
from .config import OptimizerConfig, block_size
from .robust import robust_rho, robust_weight

__all__ = [
    "Linearization",
    "edge_residuals",
    "linearize",
    "graph_cost",
    "retract",
    "inverse_right_jacobian",
    "edge_linearization",
]

# B_2k / (2k)! for k = 1..4 (B2 = 1/6, B4 = -1/30, B6 = 1/42, B8 = -1/30).
_JINV_COEFFS = (1.0 / 12.0, -1.0 / 720.0, 1.0 / 30240.0, -1.0 / 1209600.0)


class Linearization(NamedTuple):
    """Whitened residuals and Jacobian blocks of every edge at one set of poses."""

    e: jax.Array
    """``(E, m)`` whitened residuals (``m`` = 7, or 6 in SE(3) mode; zero if invalid)."""
    a: jax.Array
    """``(E, m, b)`` ``d e / d delta_i``."""
    b: jax.Array
    """``(E, m, b)`` ``d e / d delta_j``."""
    w: jax.Array
    """``(E,)`` robust weights ``rho'(|e|^2)`` (zero for invalid edges)."""
    cost: jax.Array
    """``()`` total cost ``sum 0.5 rho(|e|^2)``."""


def safe_edge_inputs(params: jax.Array, graph: RoomPoseGraph):
    """Per-edge ``(T_i, T_j, Z, S, valid)`` with identity / eye stand-ins on padded edges."""
    e = graph.edges
    valid = e.valid
    dt = params.dtype
    ident = jnp.zeros((8,), dt).at[0].set(1.0)
    ti = jnp.where(valid[:, None], params[e.i], ident)
    tj = jnp.where(valid[:, None], params[e.j], ident)
    z = jnp.where(valid[:, None], e.measured.wxyz_xyz_logs.astype(dt), ident)
    s = jnp.where(valid[:, None, None], e.sqrt_info.astype(dt), jnp.eye(7, dtype=dt))
    return ti, tj, z, s, valid


def _relative(ti, tj, z):
    """``(..., 8)`` parameters of ``T_i^-1 T_j`` and ``(..., 7)`` ``Log(Z^-1 T_i^-1 T_j)``
    (one edge, or batched over edge columns).

    Each stage is written to a buffer of its own
    (:func:`lean_sim3.materialise`; fused, the log's series would be re-evaluated
    per output component).
    """
    xi, xj, xz = L.from_params(ti), L.from_params(tj), L.from_params(z)
    q, t, s = L.compose(L.inverse(xi), xj)
    tij = L.stack_rows([*q, *t, s]).T
    rho, om, sig = L.log(L.compose(L.inverse(xz), L.from_params(tij)))
    return tij, L.stack_rows([*rho, *om, sig]).T


def _ad(r: jax.Array) -> jax.Array:
    """``(*, 7, 7)`` the algebra adjoint ``ad_r`` (``ad_r x = [r, x]``)."""
    rho, om, sig = r[..., :3], r[..., 3:6], r[..., 6]
    eye = jnp.eye(3, dtype=r.dtype)
    k_om = _skew(om)
    k_rho = _skew(rho)
    zero33 = jnp.zeros_like(k_om)
    zero31 = jnp.zeros(r.shape[:-1] + (3, 1), r.dtype)
    top = jnp.concatenate([k_om + sig[..., None, None] * eye, k_rho, -rho[..., None]], -1)
    mid = jnp.concatenate([zero33, k_om, zero31], -1)
    bot = jnp.zeros(r.shape[:-1] + (1, 7), r.dtype)
    return jnp.concatenate([top, mid, bot], -2)


def _skew(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def inverse_right_jacobian(r: jax.Array) -> jax.Array:
    """``(*, 7, 7)`` ``Jr^-1(r) = d Log(Exp(r) Exp(d)) / d d`` at ``d = 0`` (series)."""
    ad = _ad(r)
    ad2 = ad @ ad
    ad4 = ad2 @ ad2
    c2, c4, c6, c8 = _JINV_COEFFS
    eye = jnp.eye(7, dtype=r.dtype)
    return eye + 0.5 * ad + c2 * ad2 + c4 * ad4 + ad4 @ (c6 * ad2 + c8 * ad4)


def _adjoint_of_inverse(tij) -> jax.Array:
    """``(7, 7)`` ``Ad(T^-1)`` for one element ``T`` in component form."""
    q, t, s = L.inverse(tij)
    rot = L.rotation_matrix(q)
    tv = jnp.stack(t)
    es = jnp.exp(s)
    top = jnp.concatenate([es * rot, _skew(tv) @ rot, -tv[:, None]], -1)
    mid = jnp.concatenate([jnp.zeros((3, 3), rot.dtype), rot, jnp.zeros((3, 1), rot.dtype)], -1)
    bot = jnp.zeros((1, 7), rot.dtype).at[0, 6].set(1.0)
    return jnp.concatenate([top, mid, bot], -2)


def _whiten(s: jax.Array, r: jax.Array, nb: int) -> jax.Array:
    if nb == 6:
        return jnp.einsum("eab,eb->ea", s[:, :6, :6], r[:, :6])
    return jnp.einsum("eab,eb->ea", s, r)


def edge_residuals(params: jax.Array, graph: RoomPoseGraph, nb: int = 7) -> jax.Array:
    """``(E, m)`` whitened residuals ``S Log(Z^-1 T_i^-1 T_j)``; zero on invalid edges."""
    ti, tj, z, s, valid = safe_edge_inputs(params, graph)
    r = _relative(ti, tj, z)[1]
    return jnp.where(valid[:, None], _whiten(s, r, nb), 0.0)


def edge_linearization(ti, tj, z, s, config: OptimizerConfig):
    """One edge: whitened residual ``(m,)``, blocks ``A``, ``B`` ``(m, b)``, ``rho``, ``w``.

    The edge's gradient in right increments is ``(w A^T e, w B^T e)`` and its cost
    ``0.5 rho``. Not masked: callers pass identity stand-ins for invalid edges.
    """
    tij, r = _relative(ti, tj, z)
    return _edge_terms(L.from_params(tij), r, s, config)


def _edge_terms(tij, r, s, config: OptimizerConfig):
    """:func:`edge_linearization` from ``T_ij`` (component form) and ``r``."""
    nb = block_size(config)
    adinv = _adjoint_of_inverse(tij)
    jinv = inverse_right_jacobian(r)
    if nb == 6:
        sm = s[:6, :6]
        jb = sm @ jinv[:6, :6]
        ja = -(jb @ adinv[:6, :6])
        e = sm @ r[:6]
    else:
        jb = s @ jinv
        ja = -(jb @ adinv)
        e = s @ r
    sq = jnp.sum(e * e)
    w = robust_weight(sq, config.robust_loss, config.robust_scale)
    rho = robust_rho(sq, config.robust_loss, config.robust_scale)
    return e, ja, jb, rho, w


def linearize(
    params: jax.Array, graph: RoomPoseGraph, config: OptimizerConfig
) -> Linearization:
    """Residuals, Jacobian blocks, robust weights and cost at ``params`` ``(N, 8)``."""
    ti, tj, z, s, valid = safe_edge_inputs(params, graph)
    tij, r = _relative(ti, tj, z)
    e, ja, jb, rho, w = jax.vmap(lambda t, rr, ss: _edge_terms(L.from_params(t), rr, ss, config))(
        tij, r, s
    )
    e = jnp.where(valid[:, None], e, 0.0)
    ja = jnp.where(valid[:, None, None], ja, 0.0)
    jb = jnp.where(valid[:, None, None], jb, 0.0)
    w = jnp.where(valid, w, 0.0)
    rho = jnp.where(valid, rho, 0.0)
    return Linearization(e=e, a=ja, b=jb, w=w, cost=0.5 * jnp.sum(rho))


def graph_cost(params: jax.Array, graph: RoomPoseGraph, config: OptimizerConfig) -> jax.Array:
    """Total cost ``sum_e 0.5 rho(|e|^2)`` over valid edges."""
    e = edge_residuals(params, graph, block_size(config))
    sq = jnp.sum(e * e, axis=-1)
    rho = robust_rho(sq, config.robust_loss, config.robust_scale)
    return 0.5 * jnp.sum(jnp.where(graph.edges.valid, rho, 0.0))


def retract(params: jax.Array, delta: jax.Array) -> jax.Array:
    """``T exp(delta)`` per node, ``delta`` ``(N, b)`` (padded to 7 with zeros), normalised.

    Batched over the node columns, each stage (exp, compose, normalise) written to
    its own buffer (:func:`lean_sim3.materialise`).
    """
    nb = delta.shape[-1]
    if nb < 7:
        delta = jnp.concatenate(
            [delta, jnp.zeros(delta.shape[:-1] + (7 - nb,), delta.dtype)], axis=-1
        )
    step = L.materialise(L.exp_params(delta))
    moved = L.materialise(L.compose(L.from_params(params), step))
    q, t, s = L.normalize(moved)
    return L.stack_rows([*q, *t, s]).T
