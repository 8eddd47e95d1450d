"""The map's records as users read them: rooms, edges, the per-frame log, timings.

:class:`RoomRecord` and :class:`EdgeRecord` are host-side views of one room and one edge.
The mapper's state is the :class:`~lexisg_jax.scene_graph.SceneGraph` pytree
(:mod:`lexisg_jax.mapper.transitions`) with the frame store beside it
(:mod:`lexisg_jax.mapper.store`); :class:`~lexisg_jax.mapper.state.MapResult` builds
these records from both (:mod:`lexisg_jax.mapper.record_views`). Room clouds and
objects are in **room frames**; world coordinates always come from the current room
poses.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Optional, Tuple

import numpy as onp

from ..graph import EdgeKind
from ..rooms.gravity import quat_wxyz_to_matrix
from .objects import RoomObjects, empty_room_objects

__all__ = ["EdgeRecord", "FrameLog", "RoomRecord", "RoomStatus", "Timing", "compose_params"]


class RoomStatus:
    """``RoomRecord.status`` values."""

    OK = "ok"
    """Reconstructed and live in the graph."""
    FAILED = "failed"
    """The reconstructor raised or returned non-finite output (``reason`` says which)."""
    MERGED = "merged"
    """Replaced by a loop-closure merge (``merged_into`` names the new room)."""


@dataclasses.dataclass
class RoomRecord:
    """One finalised room batch (or a merge of two)."""

    id: int
    """Index in :attr:`MapResult.rooms` (creation order)."""
    frame_ids: onp.ndarray
    """``(F,)`` stream ids of the batch, in batch order (frame 0 anchors the room)."""
    segment: Tuple[int, int]
    """First and last stream id of the segment the batch was drawn from."""
    status: str = RoomStatus.OK
    reason: str = ""
    node: int = -1
    """Node index in the room graph (-1 unless live)."""
    local_poses: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros((0, 8)))
    """``(F, 8)`` camera-to-room Sim3 parameters of the batch frames."""
    points: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros((0, 3)))
    """``(P, 3)`` voxel-downsampled room cloud, room frame."""
    colors: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros((0, 3)))
    """``(P, 3)`` RGB in ``[0, 1]``."""
    objects: RoomObjects = dataclasses.field(default_factory=empty_room_objects)
    features: Optional[onp.ndarray] = None
    """``(F, D)`` image features of the batch frames (loop-closure database)."""
    images: Optional[onp.ndarray] = None
    """``(F, H, W, 3)`` uint8 batch images (kept for merges and boundary pairs)."""
    boundary_depth: Dict[int, onp.ndarray] = dataclasses.field(default_factory=dict)
    """Depth maps of the boundary frames (stream id -> ``(H, W)``), for scale ratios."""
    unregistered: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros(0, onp.int64))
    """Stream ids of batch frames the reconstruction left unregistered (non-finite pose):
    dropped from the room (no keyframe pose, points or pairs)."""
    merged_from: Tuple[int, ...] = ()
    merged_into: int = -1
    areas: Optional[onp.ndarray] = None
    """``(P,)`` area of each point when the open-plan split divided the room, else None."""
    closed: bool = True
    """Ended by a trigger (False for the room still open at the end of the stream)."""
    length_cut: bool = False
    """Closed by a length cut (``MapperConfig.max_room_frames``), not by a cue: the next
    room continues the same space (:meth:`~lexisg_jax.mapper.state.MapResult.room_groups`)."""

    @property
    def live(self) -> bool:
        return self.status == RoomStatus.OK

    def __repr__(self) -> str:
        why = f", reason={self.reason!r}" if self.reason else ""
        return (f"RoomRecord(id={self.id}, status={self.status!r}, frames={self.frame_ids.size}, "
                f"segment={tuple(self.segment)}, points={self.points.shape[0]}, "
                f"objects={self.objects.count}{why})")


@dataclasses.dataclass
class EdgeRecord:
    """A room-room edge with the pair data it was fused from (for re-estimation)."""

    a: int
    """Room record of the edge's source (``Z ~= T_a^-1 T_b``)."""
    b: int
    kind: int
    measured: onp.ndarray
    """``(8,)`` fused ``Z_ab``."""
    sqrt_info: onp.ndarray
    """``(7, 7)``."""
    p_ids: onp.ndarray
    """``(M,)`` stream ids of the pair frames in room ``a``."""
    q_ids: onp.ndarray
    """``(M,)`` stream ids in room ``b``."""
    T_pq: onp.ndarray
    """``(M, 8)`` the model's pair poses (before the scale ratio is applied)."""
    pair_valid: onp.ndarray
    """``(M,)`` bool."""
    inliers: int = 0
    note: str = ""
    """Why a weak edge was used, if it was."""
    live: bool = True

    def __repr__(self) -> str:
        return (f"EdgeRecord({self.a}->{self.b}, {self.kind_name}, live={self.live}, "
                f"pairs={self.pair_valid.size}, inliers={self.inliers})")

    @property
    def kind_name(self) -> str:
        return {EdgeKind.TRANSITION: "transition", EdgeKind.LOOP_CLOSURE: "loop_closure"}.get(
            self.kind, "odometry"
        )


@dataclasses.dataclass
class Timing:
    """Seconds spent, split into front-end model calls and everything else."""

    total: float = 0.0
    front_end: float = 0.0
    optimizer: float = 0.0
    frames: int = 0

    @property
    def mapper(self) -> float:
        """Mapper time excluding front-end model calls."""
        return self.total - self.front_end

    def frames_per_second(self) -> float:
        return self.frames / self.mapper if self.mapper > 0 else float("inf")


class FrameLog:
    """Per-frame record (grows by doubling): id, time, score, confidence, trigger, room."""

    _FIELDS = (
        ("frame_id", onp.int64),
        ("timestamp", onp.float64),
        ("score", onp.float64),
        ("confidence", onp.float64),
        ("trigger", bool),
        ("segment", onp.int64),
    )

    def __init__(self) -> None:
        self._n = 0
        self._data = {name: onp.zeros(256, dt) for name, dt in self._FIELDS}

    def __len__(self) -> int:
        return self._n

    def append(self, **values: object) -> None:
        if self._n == next(iter(self._data.values())).shape[0]:
            for name in self._data:
                old = self._data[name]
                new = onp.zeros(old.shape[0] * 2, old.dtype)
                new[: self._n] = old[: self._n]
                self._data[name] = new
        for name, value in values.items():
            self._data[name][self._n] = value
        self._n += 1

    def __getitem__(self, name: str) -> onp.ndarray:
        return self._data[name][: self._n]

    def as_dict(self) -> Dict[str, onp.ndarray]:
        return {name: self[name].copy() for name, _ in self._FIELDS}


def compose_params(a: onp.ndarray, b: onp.ndarray) -> onp.ndarray:
    """Sim3 parameters of ``a @ b`` (either may carry a leading batch axis), on the host:
    the Hamilton product of the wxyz quaternions (as jaxlie's, no sign change),
    ``t = s_a R_a t_b + t_a`` and the log-scales added; numpy, so no per-shape compile."""
    a = onp.asarray(a, onp.float64)
    b = onp.asarray(b, onp.float64)
    a, b = onp.broadcast_arrays(a, b)
    w1, x1, y1, z1 = onp.moveaxis(a[..., :4], -1, 0)
    w2, x2, y2, z2 = onp.moveaxis(b[..., :4], -1, 0)
    q = onp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                   w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)
    rot = quat_wxyz_to_matrix(a[..., :4])
    t = onp.exp(a[..., 7:8]) * onp.einsum("...ij,...j->...i", rot, b[..., 4:7]) + a[..., 4:7]
    return onp.concatenate([q, t, a[..., 7:8] + b[..., 7:8]], axis=-1)
