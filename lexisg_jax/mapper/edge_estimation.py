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

*Boundary window* (``MapperConfig.boundary_window``): when no pair of two consecutive
rooms is valid (the frames at the boundary did not register in one of them, so they share
no registered frame, and the images across the gap are too far apart for the pair model),
the front end reconstructs one short batch of ``a``'s last boundary frames, the
unregistered frames between the two rooms and ``b``'s first boundary frames. Where that
window registers frames of both rooms, its camera poses give the pairs
``T_pq = T_wp^-1 T_wq`` across the gap, in each room's units by the depth ratio of the
frames each room shares with the window (where their depth maps share no valid pixel, by
the ratio of the distances between those frames' camera centres, :func:`centre_ratio`),
and they are fused as any pairs. Where the
front end also measures the turns across the gap (``weak_edge_prior`` with a
:class:`~lexisg_jax.protocols.TurnEstimator`), a window whose edge turns ``b``'s first
camera more than ``boundary_window_turn_tolerance`` away from the chained turns is refused.
"""

from __future__ import annotations

from typing import Callable, ContextManager, List, Optional, Tuple

import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError
from ..protocols import PairEstimate, Reconstructor, TurnEstimator
from ..rooms.edges import IDENTITY_PARAMS as _IDENTITY
from ..rooms.edges import depth_ratio, fuse_stored_pairs, scale_ratio
from ..rooms.transition_edges import EdgeFusionParams
from ..sim3 import Sim3
from .room_batch import reconstruct_batch
from .bridge import _angle, motion_prior, release_scale, unit_ratio_sigma, weak_motion_prior
from .config import MapperConfig
from .store import EdgePairs, RoomFrames, host

__all__ = ["EdgeEstimator"]


_MIN_BASELINE = 0.05
"""Camera-distance unit ratios use pairs of cameras at least this share of the room's
camera-path extent apart."""


def centre_ratio(c_room: onp.ndarray, c_other: onp.ndarray, min_distance: float) -> Optional[float]:
    """Units of a room per unit of another reconstruction of the same cameras: the median
    ratio of the distances between camera centres (``(N, 3)`` each, the same cameras in
    the same order) over the pairs at least ``min_distance`` apart in the room (and apart
    at all in the other); None without such a pair."""
    i, j = onp.triu_indices(c_room.shape[0], 1)
    d_room = onp.linalg.norm(c_room[i] - c_room[j], axis=1)
    d_other = onp.linalg.norm(c_other[i] - c_other[j], axis=1)
    ok = (d_room >= min_distance) & (d_room > 0) & (d_other > 1e-12)
    return float(onp.median(d_room[ok] / d_other[ok])) if ok.any() else None


def _turn_error(a: RoomFrames, b: RoomFrames, measured: Sim3, turn: onp.ndarray) -> float:
    """Angle (radians) between the rotation of ``b``'s first camera in ``a``'s last camera
    that the edge ``measured`` implies and ``turn`` (3, 3)."""
    last, first = int(onp.argmax(a.frame_ids)), int(onp.argmin(b.frame_ids))
    cam_a = Sim3(jnp.asarray(onp.asarray(a.local_poses[last], onp.float64)))
    cam_b = Sim3(jnp.asarray(onp.asarray(b.local_poses[first], onp.float64)))
    link = onp.eye(4)
    link[:3, :3] = turn
    rel = onp.asarray((cam_a.inverse() @ measured @ cam_b).wxyz_xyz_logs, onp.float64)[:4]
    return _angle(rel / onp.linalg.norm(rel), onp.asarray(Sim3.from_matrix(jnp.asarray(link)).wxyz_xyz_logs)[:4])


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

    def window_pairs(self, a: RoomFrames, b: RoomFrames
                     ) -> Tuple[Optional[Tuple[onp.ndarray, onp.ndarray, onp.ndarray]], str]:
        """Pairs across the boundary from one reconstruction of the boundary window (see
        the module docstring): ``((p_ids, q_ids, T_pq (M, 8)), note)``, ``T_pq`` in ``a``'s
        units on the ``p`` side and ``b``'s on the ``q`` side; ``(None, why)`` when the
        window does not register frames of both rooms whose depth gives their units."""
        if a.images is None or b.images is None or not (a.frame_ids.size and b.frame_ids.size):
            return None, "no boundary frames"
        k = max(self.config.overlap, self.config.pair_frames)
        own: dict = {}
        for room, sl in ((a, slice(-k, None)), (b, slice(None, k))):
            for f, image in zip(room.frame_ids[sl].tolist(), room.images[sl]):
                if int(f) in room.boundary_depth:
                    own[int(f)] = (room.id, image)
        side_a = [f for f, (r, _) in own.items() if r == a.id]
        side_b = [f for f, (r, _) in own.items() if r == b.id]
        if not side_a or not side_b or max(side_a) >= min(side_b):
            return None, "no boundary frames in stream order"
        frames = {f: image for f, (_, image) in own.items()}
        for room in (a, b):
            if room.gap_images is not None:
                for f, image in zip(room.gap_ids.tolist(), room.gap_images):
                    if max(side_a) < int(f) < min(side_b):
                        frames.setdefault(int(f), image)
        ids = onp.asarray(sorted(frames), onp.int64)
        recon, why = reconstruct_batch(self.reconstructor, onp.stack([frames[int(f)] for f in ids]), ids,
                                       self.config.min_registered_frames, self._front_end, partial=True)
        if recon is None:
            return None, f"boundary window of {ids.size} frames: {why}"
        w_row = {int(f): k for k, f in enumerate(onp.asarray(recon.frame_ids).tolist())}
        w_pose = onp.asarray(recon.poses.as_matrix(), onp.float64)
        w_depth = onp.asarray(recon.depth)

        def units(room: RoomFrames, side: List[int]) -> Tuple[List[int], Optional[float], str]:
            got = [f for f in side if f in w_row]
            r = [x for f in got if (x := depth_ratio(room.boundary_depth[f], w_depth[w_row[f]])) is not None]
            if r:
                return got, float(onp.median(r)), "depth"
            row = {int(f): k for k, f in enumerate(room.frame_ids.tolist())}
            c_room = onp.asarray(room.local_poses, onp.float64)[:, 4:7]
            ratio = centre_ratio(c_room[[row[f] for f in got]], w_pose[[w_row[f] for f in got], :3, 3],
                                 _MIN_BASELINE * float(onp.ptp(c_room, axis=0).max(initial=0.0)))
            return got, ratio, "camera distances"

        got_a, s_a, how_a = units(a, side_a)
        got_b, s_b, how_b = units(b, side_b)
        if not got_a or not got_b:
            return None, (f"boundary window of {ids.size} frames registered {len(got_a)} of room {a.id}'s "
                          f"and {len(got_b)} of room {b.id}'s")
        if s_a is None or s_b is None or not (s_a > 0 and s_b > 0):
            return None, (f"boundary window of {ids.size} frames: the units of room "
                          f"{a.id if s_a is None else b.id} are not observed (no depth ratio, no baseline)")
        p_ids, q_ids, t_pq = [], [], []
        for p in got_a:
            for q in got_b:
                rel = onp.linalg.inv(w_pose[w_row[p]]) @ w_pose[w_row[q]]
                m = onp.eye(4)
                m[:3, :3] = (s_a / s_b) * rel[:3, :3]
                m[:3, 3] = s_a * rel[:3, 3]
                p_ids.append(p)
                q_ids.append(q)
                t_pq.append(onp.asarray(Sim3.from_matrix(jnp.asarray(m)).wxyz_xyz_logs, onp.float64))
        note = (f"boundary window of {ids.size} frames ({len(w_row)} registered): "
                f"{len(got_a)} x {len(got_b)} pairs")
        if "camera distances" in (how_a, how_b):
            note += f", units by {how_a} and {how_b}"
        return (onp.asarray(p_ids, onp.int64), onp.asarray(q_ids, onp.int64), onp.stack(t_pq)), note

    def _window_edge(self, a: RoomFrames, b: RoomFrames, ratio: Optional[float],
                     turn: Optional[Tuple[onp.ndarray, float, int]]
                     ) -> Tuple[Optional[Tuple[onp.ndarray, onp.ndarray, EdgePairs]], str]:
        """The edge ``a -> b`` fused from :meth:`window_pairs` (``(measured, sqrt_info,
        pairs)``, ""), or ``(None, why not)``; refused where it turns ``b``'s first camera
        more than ``boundary_window_turn_tolerance`` away from ``turn`` (:meth:`turn_across`)."""
        cfg = self.config
        window, note = self.window_pairs(a, b)
        if window is None:
            return None, note
        p_ids, q_ids, t_pq = window
        valid = onp.ones(p_ids.size, bool)
        fused = fuse_stored_pairs(a.frame_ids, a.local_poses, b.frame_ids, b.local_poses, p_ids, q_ids, t_pq,
                                  valid, ratio, self.max_pairs(), 2 * cfg.max_batch, self.fusion)
        if fused is None:
            return None, f"{note}: its pairs do not fuse with the rooms' own poses"
        off = None if turn is None else _turn_error(a, b, fused.measured, turn[0])
        if off is not None and off > cfg.boundary_window_turn_tolerance:
            return None, f"the boundary window turns {onp.degrees(off):.0f} deg away from the chained turns"
        if off is not None:
            note += f", {onp.degrees(off):.1f} deg from the chained turns"
        pairs = EdgePairs(a.id, b.id, -1, p_ids, q_ids, t_pq, valid, inliers=int(fused.inlier_count), note=note)
        return (host(fused.measured.wxyz_xyz_logs, onp.float64), host(fused.sqrt_info, onp.float64), pairs), ""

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

        turn, extra = None, ""
        if fused is None and not bridge and cfg.weak_edge_prior:
            turn = self.turn_across(a, b)
        if fused is None and not bridge and cfg.boundary_window:
            edge, extra = self._window_edge(a, b, ratio, turn)
            if edge is not None:
                return edge
        if bridge and fused is None:
            measured, info, desc = motion_prior(a.frame_ids, a.local_poses, b.frame_ids, b.local_poses,
                                                unit_ratio_sigma(unit_ratios), cfg.gap_sigma)
            return measured, info, stored(0, desc + (f" ({note})" if note else ""))
        if fused is None:
            note = note or ("bridge over a failed room: no valid pair" if bridge else "no valid pair")
            note += f"; {extra}" if extra else ""
            if bridge or not cfg.weak_edge_prior or not (a.frame_ids.size and b.frame_ids.size):
                measured = _IDENTITY.copy()
                if ratio is not None:
                    measured[7] = onp.log(ratio)
                return measured, onp.eye(7) / cfg.gap_sigma, stored(0, f"weak edge ({note})")
            # Consecutive rooms: b's first camera where a's last one was (the frames are
            # adjacent in the stream), in the rooms' unit ratio where the shared frames
            # measure it, rather than the identity between two unrelated room frames.
            measured, sqrt_info, desc = weak_motion_prior(a, b, ratio, unit_ratio_sigma(unit_ratios),
                                                          cfg.gap_sigma, turn)
            return measured, sqrt_info, stored(0, f"weak edge ({note}); {desc}")
        sqrt_info = host(fused.sqrt_info, onp.float64)
        if bridge and ratio is None:  # no shared frame: the rooms' unit ratio is not observed
            sqrt_info = release_scale(sqrt_info, unit_ratio_sigma(unit_ratios))
        return (host(fused.measured.wxyz_xyz_logs, onp.float64), sqrt_info,
                stored(int(fused.inlier_count), "bridge over a failed room" if bridge else ""))
