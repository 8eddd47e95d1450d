"""Room-room edges from stored boundary pairs (host side, one compiled fusion).

A room-room edge is fused from frame pairs ``(p, q)``: ``p`` a frame of room ``a``,
``q`` of room ``b`` (both given by stream id), with the pair model's ``T_pq``
(:func:`lexisg_jax.rooms.transition_edges.estimate_transition_edge`, paper eq. 2).
The mapper stores those pairs with each edge, so a loop-closure merge re-estimates
the edges of both merged rooms against the merged room without calling a model again
(:mod:`lexisg_jax.rooms.loop_merge`).

*Scale*: a pair model carries no room scale (two images cannot say in which units
each room was reconstructed), so the log-scale of every ``T_pq`` is set to the ratio
of the two rooms' units, measured on frames both rooms share (the overlap frames):
the median over pixels of ``depth_a / depth_b`` (:func:`scale_ratio`).

Every call of the fusion has one shape (pairs padded to ``max_pairs``, room poses to
``pose_capacity``), so a stream of rooms compiles it once.
"""

from __future__ import annotations

from typing import Mapping, Optional

import jax
import numpy as onp
from jax import numpy as jnp

from ..protocols import PairEstimate
from ..sim3 import Sim3
from .transition_edges import EdgeFusionParams, FusedEdge, estimate_transition_edge

__all__ = ["IDENTITY_PARAMS", "depth_ratio", "fuse_stored_pairs", "scale_ratio"]

IDENTITY_PARAMS = onp.array([1.0, 0, 0, 0, 0, 0, 0, 0])
"""Sim(3) parameters (wxyz, xyz, log-scale) of the identity."""


@jax.jit
def _edge_core(poses_i, poses_j, p_idx, q_idx, pairs, params):
    return estimate_transition_edge(poses_i, poses_j, p_idx, q_idx, pairs, params)


def depth_ratio(d_a: onp.ndarray, d_b: onp.ndarray) -> Optional[float]:
    """Median of ``d_a / d_b`` over pixels valid (finite, positive) in both, or None
    (different shapes, or fewer than 10 such pixels)."""
    if d_a.shape != d_b.shape:
        return None
    ok = onp.isfinite(d_a) & onp.isfinite(d_b) & (d_a > 0) & (d_b > 0)
    if ok.sum() < 10:
        return None
    return float(onp.median(d_a[ok] / d_b[ok]))


def scale_ratio(depth_a: Mapping[int, onp.ndarray], depth_b: Mapping[int, onp.ndarray]) -> Optional[float]:
    """Units of room ``a`` per unit of room ``b``: the median :func:`depth_ratio` over
    the frames (stream id -> depth map) both rooms hold, or None without one."""
    ratios = [r for f in sorted(set(depth_a) & set(depth_b)) if (r := depth_ratio(depth_a[f], depth_b[f])) is not None]
    return float(onp.median(ratios)) if ratios else None


def fuse_stored_pairs(
    ids_a: onp.ndarray, poses_a: onp.ndarray, ids_b: onp.ndarray, poses_b: onp.ndarray,
    p_ids: onp.ndarray, q_ids: onp.ndarray, t_pq: onp.ndarray, valid: onp.ndarray,
    ratio: Optional[float], max_pairs: int, pose_capacity: int, fusion: EdgeFusionParams,
) -> Optional[FusedEdge]:
    """Fuse stored pairs into the edge ``a -> b``, or None when no pair is usable.

    ``ids_*`` ``(F,)`` stream ids and ``poses_*`` ``(F, 8)`` camera-to-room parameters of
    each room's frames; ``p_ids``/``q_ids`` ``(M,)`` the pairs' stream ids (pairs whose
    frame is in neither room are dropped), ``t_pq`` ``(M, 8)`` the model's pair poses,
    ``valid`` ``(M,)``; ``ratio`` the scale ratio (:func:`scale_ratio`; None keeps the
    model's scale). At most ``max_pairs`` pairs and ``pose_capacity`` frames per room.
    """
    m = int(max_pairs)
    p_ids, q_ids = onp.asarray(p_ids)[-m:], onp.asarray(q_ids)[-m:]
    t_pq, valid = onp.asarray(t_pq, onp.float64)[-m:], onp.asarray(valid, bool)[-m:]
    if p_ids.size < m:  # pad to one fixed pair count (one compiled fusion)
        extra = m - p_ids.size
        p_ids = onp.concatenate([p_ids, onp.full(extra, -1, p_ids.dtype)])
        q_ids = onp.concatenate([q_ids, onp.full(extra, -1, q_ids.dtype)])
        t_pq = onp.concatenate([t_pq.reshape(-1, 8), onp.tile(IDENTITY_PARAMS, (extra, 1))])
        valid = onp.concatenate([valid, onp.zeros(extra, bool)])
    ia = {int(f): k for k, f in enumerate(onp.asarray(ids_a).tolist())}
    ib = {int(f): k for k, f in enumerate(onp.asarray(ids_b).tolist())}
    present = onp.asarray([int(p) in ia and int(q) in ib for p, q in zip(p_ids, q_ids)], bool)
    valid = valid & present
    if not valid.any():
        return None
    p_idx = onp.asarray([ia.get(int(p), 0) for p in p_ids], onp.int32)
    q_idx = onp.asarray([ib.get(int(q), 0) for q in q_ids], onp.int32)
    t = t_pq.copy()
    if ratio is not None:
        t[:, 7] = onp.log(ratio)
    cap = int(pose_capacity)
    pad = lambda x: onp.concatenate([x, onp.tile(IDENTITY_PARAMS, (cap - x.shape[0], 1))])  # noqa: E731
    pairs = PairEstimate(T_pq=Sim3(jnp.asarray(t)), confidence=jnp.ones(t.shape[0]), valid=jnp.asarray(valid))
    fused = _edge_core(
        Sim3(jnp.asarray(pad(onp.asarray(poses_a, onp.float64)))),
        Sim3(jnp.asarray(pad(onp.asarray(poses_b, onp.float64)))),
        jnp.asarray(p_idx), jnp.asarray(q_idx), pairs, fusion,
    )
    if not bool(fused.valid):
        return None
    return fused
