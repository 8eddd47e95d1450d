"""Transition edges between consecutive rooms (paper III.D, eq. 2), at the driver's boundary.

Pairs ``(p, q)`` of the last ``pair_frames`` batch frames of the previous room and the
first ``pair_frames`` of the new one; ``T_pq`` from the front end's ``relative_pose``
(the one impure call here; a pair of one and the same stream frame, an overlap frame,
is the identity without a model call), fused robustly
(:func:`lexisg_jax.rooms.edges.fuse_stored_pairs`). *Scale*: a pair model carries no room
scale, so the log-scale of every ``T_pq`` is set to the ratio of the two rooms' units,
measured on the frames both batches share (the overlap frames); without shared frames
(a bridge over a failed room) the model's own scale is kept, and the bridge's
uncertainty says what the failure leaves known (:mod:`lexisg_jax.mapper.bridge`).
"""

from __future__ import annotations

from typing import Callable, ContextManager, List, Optional, Tuple

import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError
from ..protocols import PairEstimate, Reconstructor, TurnEstimator
from ..rooms.edges import IDENTITY_PARAMS as _IDENTITY
from ..rooms.edges import fuse_stored_pairs, scale_ratio
from ..rooms.transition_edges import EdgeFusionParams
from ..sim3 import Sim3
from .bridge import motion_prior, release_scale, unit_ratio_sigma, weak_motion_prior
from .config import MapperConfig
from .store import EdgePairs, RoomFrames, host

__all__ = ["EdgeEstimator"]


class EdgeEstimator:
    """Estimates transition edges with the front end's pair model."""

    def __init__(self, reconstructor: Reconstructor, config: MapperConfig, fusion: EdgeFusionParams,
                 front_end: Callable[[], ContextManager[None]]) -> None:
        self.reconstructor = reconstructor
        self.config = config
        self.fusion = fusion
        self._front_end = front_end

    def max_pairs(self) -> int:
        """Most boundary pairs fused into one edge (four revisits' worth)."""
        return 4 * self.config.pair_frames ** 2

    def pairs(self, a: RoomFrames, b: RoomFrames) -> Tuple[onp.ndarray, onp.ndarray]:
        """Stream ids of the boundary pairs: last frames of ``a`` x first frames of ``b``."""
        k = self.config.pair_frames
        pa = a.frame_ids[-min(k, a.frame_ids.size):]
        qb = b.frame_ids[: min(k, b.frame_ids.size)]
        pp, qq = onp.meshgrid(pa, qb, indexing="ij")
        return pp.ravel(), qq.ravel()

    def model_pairs(self, a: RoomFrames, b: RoomFrames, p_ids: onp.ndarray, q_ids: onp.ndarray
                    ) -> Tuple[onp.ndarray, onp.ndarray, str]:
        """``T_pq`` parameters (M, 8) and validity for pairs of stream ids."""
        m = p_ids.size
        t_pq = onp.tile(_IDENTITY, (m, 1))
        valid = onp.ones(m, bool)
        ask = onp.flatnonzero(p_ids != q_ids)  # same image: identity, no model call
        note = ""
        if ask.size:
            ia = {int(f): k for k, f in enumerate(a.frame_ids)}
            ib = {int(f): k for k, f in enumerate(b.frame_ids)}
            imgs_p = onp.stack([a.images[ia[int(p_ids[k])]] for k in ask])
            imgs_q = onp.stack([b.images[ib[int(q_ids[k])]] for k in ask])
            try:
                with self._front_end():
                    est = self.reconstructor.relative_pose(jnp.asarray(imgs_p), jnp.asarray(imgs_q))
                if not isinstance(est, PairEstimate) or est.valid.shape[0] != ask.size:
                    raise LexisgError("relative_pose returned a wrong result")
                par = onp.asarray(est.T_pq.wxyz_xyz_logs, onp.float64)
                ok = onp.asarray(est.valid, bool) & onp.isfinite(par).all(axis=1)
                t_pq[ask] = onp.where(ok[:, None], par, _IDENTITY)
                valid[ask] = ok
            except Exception as err:
                valid[ask] = False
                note = f"relative_pose raised {type(err).__name__}: {err}"
        return t_pq, valid, note

    def turn_across(self, a: RoomFrames, b: RoomFrames) -> Optional[Tuple[onp.ndarray, float, int]]:
        """The rotation of ``b``'s first registered camera in ``a``'s last one, chained from
        the front end's turns (:class:`~lexisg_jax.protocols.TurnEstimator`) of each pair
        of consecutive frames between them (the rooms' unregistered boundary runs), its
        sigma (``turn_sigma / weight`` per turn, in quadrature) and the number of turns;
        None when the front end has none or a turn is missing."""
        if not isinstance(self.reconstructor, TurnEstimator) or a.images is None or b.images is None:
            return None
        if not (a.frame_ids.size and b.frame_ids.size):
            return None
        la, fb = int(onp.argmax(a.frame_ids)), int(onp.argmin(b.frame_ids))
        last, first = int(a.frame_ids[la]), int(b.frame_ids[fb])
        if first <= last:
            return None
        frames = {last: a.images[la], first: b.images[fb]}
        for room in (a, b):
            if room.gap_images is not None:
                for f, image in zip(room.gap_ids.tolist(), room.gap_images):
                    if last < int(f) < first:
                        frames.setdefault(int(f), image)
        ids = sorted(frames)
        images = onp.stack([frames[f] for f in ids])
        try:
            with self._front_end():
                est = self.reconstructor.relative_rotation(jnp.asarray(images[:-1]), jnp.asarray(images[1:]))
            par = onp.asarray(est.T_pq.wxyz_xyz_logs, onp.float64)
            valid = onp.asarray(est.valid, bool)
            weight = onp.asarray(est.confidence, onp.float64)
        except Exception:
            return None
        if (valid.shape != (len(ids) - 1,) or not valid.all() or not onp.isfinite(par).all()
                or not (weight > 0).all()):
            return None
        rot = onp.asarray(Sim3(jnp.asarray(par)).as_matrix(), onp.float64)[:, :3, :3]
        chained = onp.eye(3)
        for r in rot:
            chained = chained @ r
        u, _, vt = onp.linalg.svd(chained)
        sigma = self.config.turn_sigma * float(onp.sqrt((1.0 / onp.minimum(weight, 1.0) ** 2).sum()))
        return u @ vt, sigma, len(ids) - 1

    def estimate(self, a: RoomFrames, b: RoomFrames, bridge: bool, unit_ratios: List[float]
                 ) -> Tuple[onp.ndarray, onp.ndarray, EdgePairs]:
        """Transition edge ``a -> b`` (eq. 2): ``(measured (8,), sqrt_info (7, 7), pairs)``
        (``pairs`` without a scene-graph slot yet); a motion prior across a failed room
        (``bridge``) without a usable pair, a weak edge otherwise. ``unit_ratios``: the
        log unit ratios of the map's live transition edges (a bridge's scale sigma)."""
        cfg = self.config
        p_ids, q_ids = self.pairs(a, b)
        t_pq, valid, note = self.model_pairs(a, b, p_ids, q_ids)
        ratio = scale_ratio(a.boundary_depth, b.boundary_depth)
        fused = fuse_stored_pairs(a.frame_ids, a.local_poses, b.frame_ids, b.local_poses, p_ids, q_ids, t_pq,
                                  valid, ratio, self.max_pairs(), 2 * cfg.max_batch, self.fusion)

        def stored(inliers: int, why: str) -> EdgePairs:
            return EdgePairs(a.id, b.id, -1, p_ids, q_ids, t_pq, valid, inliers=inliers, note=why)

        if bridge and fused is None:
            measured, info, desc = motion_prior(a.frame_ids, a.local_poses, b.frame_ids, b.local_poses,
                                                unit_ratio_sigma(unit_ratios), cfg.gap_sigma)
            return measured, info, stored(0, desc + (f" ({note})" if note else ""))
        if fused is None:
            note = note or ("bridge over a failed room: no valid pair" if bridge else "no valid pair")
            if bridge or not cfg.weak_edge_prior or not (a.frame_ids.size and b.frame_ids.size):
                measured = _IDENTITY.copy()
                if ratio is not None:
                    measured[7] = onp.log(ratio)
                return measured, onp.eye(7) / cfg.gap_sigma, stored(0, f"weak edge ({note})")
            # Consecutive rooms: b's first camera where a's last one was (the frames are
            # adjacent in the stream), in the rooms' unit ratio where the shared frames
            # measure it, rather than the identity between two unrelated room frames.
            turn = self.turn_across(a, b)
            measured, sqrt_info, desc = weak_motion_prior(a, b, ratio, unit_ratio_sigma(unit_ratios),
                                                          cfg.gap_sigma, turn)
            return measured, sqrt_info, stored(0, f"weak edge ({note}); {desc}")
        sqrt_info = host(fused.sqrt_info, onp.float64)
        if bridge and ratio is None:  # no shared frame: the rooms' unit ratio is not observed
            sqrt_info = release_scale(sqrt_info, unit_ratio_sigma(unit_ratios))
        return (host(fused.measured.wxyz_xyz_logs, onp.float64), sqrt_info,
                stored(int(fused.inlier_count), "bridge over a failed room" if bridge else ""))
