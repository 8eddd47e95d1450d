"""The host-side frame store that sits beside the mapper's state.

The map itself (rooms, their Sim(3) poses, edges, frame ranges, failures, room clouds
and objects) is the :class:`~lexisg_jax.scene_graph.SceneGraph` in
:class:`~lexisg_jax.mapper.transitions.MapState`. What the scene graph does not hold
and the mapper needs later lives here, indexed by the scene graph's slots:

* :class:`RoomFrames`, one per finalised room batch: its stream ids, camera-to-room
  poses, images and image features (for merges and boundary pairs), boundary depth
  (scale ratios), point colours and open-plan area labels (aligned with the room's rows
  in ``SceneGraph.room_points``), the per-object extras the scene graph has no field for
  (extents, frame counts, segmenter tracks, aligned with the room's object slots) and
  its provenance (merges, the failure text);
* :class:`EdgePairs`, one per edge ever added: the frame pairs it was fused from (for
  re-estimation after a merge) and its scene-graph edge slot while it is live;
* :class:`Segment`, the open segment's buffered frames.

Everything is numpy that owns its memory (:func:`host`), never a view of a
``jax.Array`` buffer.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Tuple

import numpy as onp

from ..errors import field_error

__all__ = ["EdgePairs", "RoomFrames", "Segment", "as_uint8", "host"]


def host(x: Any, dtype: Any = None) -> onp.ndarray:
    """A numpy copy that owns its memory.

    ``onp.asarray`` of a CPU ``jax.Array`` is a zero-copy view that keeps the whole
    device buffer (and its runtime bookkeeping) alive for as long as the view lives;
    what the map keeps must not pin buffers, or memory grows with every room.
    """
    return onp.array(x, dtype=dtype, copy=True)


def as_uint8(image: Any, field: str) -> onp.ndarray:
    """An ``(H, W, 3)`` uint8 image from uint8 or float in ``[0, 1]``; raises naming ``field``."""
    img = onp.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise field_error(field, None, f"shape {img.shape}, expected (H, W, 3)")
    if img.dtype == onp.uint8:
        return img
    if not onp.issubdtype(img.dtype, onp.floating):
        raise field_error(field, None, f"dtype {img.dtype}, expected uint8 or float in [0, 1]")
    if not onp.isfinite(img).all() or img.min() < 0 or img.max() > 1:
        raise field_error(field, None, "float image must be finite and in [0, 1]")
    return onp.rint(img * 255.0).astype(onp.uint8)


@dataclasses.dataclass
class RoomFrames:
    """What the frame store keeps of one room batch (or a merge of two)."""

    id: int
    """Room id (creation order); :attr:`~lexisg_jax.mapper.state.MapResult.rooms` index."""
    frame_ids: onp.ndarray
    """``(F,)`` stream ids of the batch, in batch order (frame 0 anchors the room)."""
    segment: Tuple[int, int]
    """First and last stream id of the segment the batch was drawn from (the scene graph's
    frame range while the room has a node; kept here for rooms a merge replaced)."""
    node: int = -1
    """The room's slot in the scene graph (-1 once a merge replaced it, or before it has one)."""
    local_poses: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros((0, 8)))
    """``(F, 8)`` camera-to-room Sim3 parameters of the batch frames."""
    colors: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros((0, 3)))
    """``(P, 3)`` RGB of the room's cloud rows in the scene graph."""
    areas: Optional[onp.ndarray] = None
    """``(P,)`` open-plan area of each cloud row (``rooms.open_plan.split_open_plan``) when
    the split divided the room, else None."""
    features: Optional[onp.ndarray] = None
    """``(F, D)`` image features of the batch frames (loop-closure database)."""
    images: Optional[onp.ndarray] = None
    """``(F, H, W, 3)`` uint8 batch images (kept for merges and boundary pairs)."""
    boundary_depth: Dict[int, onp.ndarray] = dataclasses.field(default_factory=dict)
    """Depth maps of the boundary frames (stream id -> ``(H, W)``), for scale ratios."""
    unregistered: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros(0, onp.int64))
    """Stream ids the reconstruction left unregistered (dropped from the room)."""
    gap_ids: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros(0, onp.int64))
    """Unregistered stream ids before the first and after the last registered frame
    (the boundary runs a transition edge may have to cross), ascending."""
    gap_images: Optional[onp.ndarray] = None
    """``(K, H, W, 3)`` uint8 images of :attr:`gap_ids` (for the turns across the runs)."""
    object_slots: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros(0, onp.int64))
    """``(K,)`` the room's object slots in the scene graph, in the room's object order."""
    object_extents: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros((0, 3)))
    """``(K, 3)`` side lengths along each object's principal axes."""
    object_num_frames: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros(0, onp.int64))
    """``(K,)`` frames each object was lifted from."""
    object_track_ids: Tuple[Tuple[int, ...], ...] = ()
    """``K`` tuples of segmenter track ids merged into each object."""
    merged_from: Tuple[int, ...] = ()
    merged_into: int = -1
    reason: str = ""
    """Why the room failed (or what was skipped)."""
    closed: bool = True
    """Ended by a trigger (False for the room still open at the end of the stream)."""
    length_cut: bool = False
    """Closed by a length cut (``MapperConfig.max_room_frames``), not by a cue: the next
    room continues the same space (:meth:`~lexisg_jax.mapper.state.MapResult.room_groups`)."""

    def drop_bulk(self) -> None:
        """Forget what only a live room needs (a merge superseded it)."""
        self.images = None
        self.features = None
        self.gap_images = None
        self.gap_ids = onp.zeros(0, onp.int64)
        self.boundary_depth = {}
        self.colors = onp.zeros((0, 3))
        self.areas = None
        self.object_slots = onp.zeros(0, onp.int64)
        self.object_extents = onp.zeros((0, 3))
        self.object_num_frames = onp.zeros(0, onp.int64)
        self.object_track_ids = ()


@dataclasses.dataclass
class EdgePairs:
    """The frame pairs an edge was fused from, and where the edge is in the scene graph."""

    a: int
    """Room id of the edge's source (``Z ~= T_a^-1 T_b``)."""
    b: int
    slot: int
    """Edge slot in the scene graph (-1 once a merge superseded the edge)."""
    p_ids: onp.ndarray
    q_ids: onp.ndarray
    T_pq: onp.ndarray
    pair_valid: onp.ndarray
    """The pairs as in :class:`~lexisg_jax.mapper.records.EdgeRecord`."""
    inliers: int = 0
    note: str = ""
    superseded: Optional[Tuple[int, onp.ndarray, onp.ndarray]] = None
    """``(kind, measured (8,), sqrt_info (7, 7))`` the edge had when a merge removed it from
    the scene graph (provenance)."""

    def retire(self, kind: int, measured: onp.ndarray, sqrt_info: onp.ndarray) -> None:
        """The edge left the scene graph: keep its last measurement, drop the pair data."""
        self.slot = -1
        self.superseded = (int(kind), host(measured, onp.float64), host(sqrt_info, onp.float64))
        self.p_ids, self.q_ids = self.p_ids[:0].copy(), self.q_ids[:0].copy()
        self.T_pq, self.pair_valid = self.T_pq[:0].copy(), self.pair_valid[:0].copy()


class Segment:
    """The open segment: buffered frames with their images and features."""

    def __init__(self) -> None:
        self.ids: List[int] = []
        self.images: List[onp.ndarray] = []
        self.features: List[Optional[onp.ndarray]] = []
        self.head = 0  # leading overlap frames inherited from the previous segment
        self.new = 0  # stream frames added since (not inherited)
        self.thinned = False

    def __len__(self) -> int:
        return len(self.ids)

    def append(self, fid: int, image: onp.ndarray, feature: Optional[onp.ndarray]) -> None:
        self.ids.append(fid)
        self.images.append(image)
        self.features.append(feature)
        self.new += 1

    def thin(self, keep_tail: int) -> None:
        """Drop every other middle frame (keep the head and the last ``keep_tail``)."""
        h = max(self.head, 1)
        n = len(self.ids)
        middle = list(range(h, n - keep_tail))
        keep = list(range(h)) + middle[::2] + list(range(n - keep_tail, n))
        for name in ("ids", "images", "features"):
            seq = getattr(self, name)
            setattr(self, name, [seq[k] for k in keep])
        self.thinned = True

    def carry(self, out: int) -> "Segment":
        """The next segment, inheriting this one's last ``out`` frames."""
        nxt = Segment()
        if out:
            nxt.ids = self.ids[-out:]
            nxt.images = self.images[-out:]
            nxt.features = self.features[-out:]
            nxt.head = out
        return nxt
