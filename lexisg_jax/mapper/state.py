"""What the mapper knows: room records, edge records, the per-frame log, the result.

These are host-side records (numpy arrays of data-dependent sizes) around the one
pytree that is optimised, the :class:`~lexisg_jax.graph.RoomPoseGraph`. Room clouds
and objects are stored in **room frames**; world coordinates are always derived
from the current room poses (:meth:`MapResult.room_pose`), so optimisation never
rewrites them.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Dict, List, Optional, Tuple

import numpy as onp

from ..graph import EdgeKind, RoomPoseGraph
from ..rooms.gravity import MapUp, estimate_map_up, estimate_room_up, quat_wxyz_to_matrix
from .config import MapperConfig
from .objects import RoomObjects, empty_room_objects

if TYPE_CHECKING:
    from ..scene_graph import LabelTable, SceneGraph
    from .map_state import MapKeyframes

__all__ = [
    "EdgeRecord",
    "FrameLog",
    "MapResult",
    "RoomRecord",
    "RoomStatus",
    "Timing",
    "compose_params",
]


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
    """``(P,)`` area of each point when the open-plan split divided the room, else None;
    ``points`` and ``colors`` are then ordered by area (``0, 1, ...``)."""
    closed: bool = True
    """Ended by a trigger (False for the room still open at the end of the stream)."""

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


@dataclasses.dataclass
class MapResult:
    """The mapper's output: graph, rooms, edges, per-frame log and timings."""

    config: MapperConfig
    graph: RoomPoseGraph
    rooms: List[RoomRecord]
    edges: List[EdgeRecord]
    log: Dict[str, onp.ndarray]
    timing: Timing
    optimizer_log: List[Dict[str, float]]
    object_feature_dim: int = 0
    merge_rejections: List[Tuple[int, int, str]] = dataclasses.field(default_factory=list)
    """``(old room, new room, reason)`` of every loop-closure candidate that verification rejected."""
    saved_up: Optional[onp.ndarray] = dataclasses.field(default=None, repr=False)
    """``(3,)`` up read back by ``load_map`` (None: estimated from the rooms on demand)."""

    def __repr__(self) -> str:
        return (f"MapResult({len(self.live_rooms())} live rooms of {len(self.rooms)}, "
                f"{sum(r.objects.count for r in self.live_rooms())} objects, "
                f"{len(self.live_edges())} live edges, {len(self.log.get('frame_id', ()))} frames, "
                f"mode={self.config.mode!r})")

    # --- the scene graph pytree --------------------------------------------------------
    @property
    def scene_graph(self) -> "SceneGraph":
        """The map as a :class:`~lexisg_jax.scene_graph.SceneGraph`: the room pose graph
        (live rooms as Sim(3) nodes, their edges), each room's frame range and cloud and
        its objects, room frames, capacity buckets (:func:`~lexisg_jax.mapper.map_state.map_scene_graph`).
        Built from the records on first use and cached until the rooms or poses change;
        object label strings are in :attr:`labels`."""
        return self._scene()[0]

    @property
    def labels(self) -> "LabelTable":
        """Label strings of :attr:`scene_graph`'s object label ids."""
        return self._scene()[1]

    def _scene(self) -> Tuple["SceneGraph", "LabelTable"]:
        return self._cached_scene()[0]

    def _cached_scene(self):
        """``((scene graph, labels), world views)``, rebuilt when a live room, its cloud or
        objects (compared by identity) or the graph change."""
        from ..scene_graph import object_points_world, room_points_world
        from ..scene_graph.areas import area_roots
        from .map_state import map_scene_graph

        live = self.live_rooms()
        key = (tuple(r.id for r in live), tuple(r.id for r in self.failed_rooms()),
               onp.asarray(self.graph.poses.wxyz_xyz_logs).tobytes(),
               onp.asarray(self.graph.edges.valid).tobytes(), self.object_feature_dim)
        parts = tuple((r.points, r.objects) for r in live)
        cached = self.__dict__.get("_scene_graph")
        if (cached is None or cached[0] != key or len(cached[1]) != len(parts)
                or any(x is not y for p, q in zip(cached[1], parts) for x, y in zip(p, q))):
            sg, labels = map_scene_graph(self)
            pts, owner = room_points_world(sg)
            opts, oowner = object_points_world(sg)
            owner, parent = area_roots(sg, owner), area_roots(sg, sg.objects.room)  # areas: their room's
            mask = onp.asarray(sg.objects.mask)
            index = {}
            for r in live:
                for k, i in enumerate(onp.flatnonzero(mask & (parent == r.node)).tolist()):
                    index[(r.node, k)] = i
            world = (onp.asarray(pts, onp.float64), onp.asarray(owner), onp.asarray(opts, onp.float64),
                     onp.asarray(oowner), index)
            cached = (key, parts, (sg, labels), world)
            self.__dict__["_scene_graph"] = cached
        return cached[2], cached[3]

    def keyframe_rows(self, capacity: Optional[int] = None) -> Tuple[onp.ndarray, "MapKeyframes"]:
        """``(stream ids, keyframes)`` as a pytree of ``(node, camera-to-room pose)`` rows
        (:func:`~lexisg_jax.mapper.map_state.map_keyframes`): with
        :func:`~lexisg_jax.mapper.map_state.keyframe_positions` the keyframe positions are a
        jittable function of :attr:`scene_graph`'s room poses."""
        from .map_state import map_keyframes

        return map_keyframes(self, capacity)

    # --- gravity ---------------------------------------------------------------------
    def gravity(self) -> Optional[MapUp]:
        """The up estimate of every live room and of the map (:mod:`lexisg_jax.rooms.gravity`),
        computed from the current room poses on first use and cached."""
        key = (tuple(r.id for r in self.live_rooms()), onp.asarray(self.graph.poses.wxyz_xyz_logs).tobytes())
        cached = self.__dict__.get("_gravity")
        if cached is not None and cached[0] == key:
            return cached[1]
        ups, rots = {}, {}
        for room in self.live_rooms():
            est = estimate_room_up(room.points, room.local_poses)
            if est is not None:
                ups[room.id] = est
                rots[room.id] = quat_wxyz_to_matrix(self.room_pose(room)[:4])
        value = estimate_map_up(ups, rots)
        self.__dict__["_gravity"] = (key, value)
        return value

    @property
    def up(self) -> Optional[onp.ndarray]:
        """``(3,)`` the map's up direction in the world frame (None without a live room)."""
        if self.saved_up is not None:
            return onp.asarray(self.saved_up, onp.float64)
        g = self.gravity()
        return None if g is None else g.up

    # --- rooms -------------------------------------------------------------------
    def live_rooms(self) -> List[RoomRecord]:
        return [r for r in self.rooms if r.live]

    def failed_rooms(self) -> List[RoomRecord]:
        return [r for r in self.rooms if r.status == RoomStatus.FAILED]

    def room_pose(self, room: RoomRecord) -> onp.ndarray:
        """``(8,)`` world-from-room Sim3 parameters of a live room."""
        return onp.asarray(self.graph.poses.wxyz_xyz_logs)[room.node]

    def live_edges(self) -> List[EdgeRecord]:
        return [e for e in self.edges if e.live]

    def components(self) -> List[List[int]]:
        """Live room ids grouped by what measurements link: a motion-prior bridge over a
        failed room (:mod:`lexisg_jax.mapper.bridge`) splits the map into two components
        until a loop closure joins them. One group when nothing has split the map."""
        from .bridge import map_components

        return map_components([r.id for r in self.live_rooms()], self.live_edges())

    # --- derived world-frame data --------------------------------------------------
    def keyframes(self) -> Tuple[onp.ndarray, onp.ndarray, onp.ndarray]:
        """``(ids (K,), timestamps (K,), poses (K, 8))``: camera-to-world poses of every
        batch frame of a live room, in stream order; a frame in two rooms (the overlap)
        takes its pose from the earlier room. Computed from :attr:`scene_graph`'s room
        poses (:func:`~lexisg_jax.mapper.map_state.keyframe_poses`)."""
        from .map_state import keyframe_poses

        stamps = dict(zip(self.log["frame_id"].tolist(), self.log["timestamp"].tolist()))
        ids, rows = self.keyframe_rows()
        poses = onp.asarray(keyframe_poses(self.scene_graph.rooms, rows).wxyz_xyz_logs, onp.float64)[: ids.size]
        ts = onp.asarray([stamps.get(i, float(i)) for i in ids.tolist()], onp.float64)
        return ids, ts, poses.reshape(-1, 8)

    def room_points_world(self, room: RoomRecord) -> onp.ndarray:
        """``(P, 3)`` a live room's cloud in the world frame (from :attr:`scene_graph`)."""
        pts, owner = self._cached_scene()[1][:2]
        return pts[owner == room.node]

    def object_points_world(self, room: RoomRecord, k: int) -> onp.ndarray:
        """``(P, 3)`` object ``k`` of a live room in the world frame (from :attr:`scene_graph`)."""
        _, _, pts, owner, index = self._cached_scene()[1]
        return pts[owner == index[(room.node, k)]]

    def object_pose_world(self, room: RoomRecord, k: int) -> onp.ndarray:
        return compose_params(self.room_pose(room), room.objects.poses[k])

    def merged_points_world(self) -> Tuple[onp.ndarray, onp.ndarray, onp.ndarray]:
        """All live room clouds in the world frame: ``(points, colors, room_id)``."""
        pts, cols, ids = [], [], []
        for room in self.live_rooms():
            pts.append(self.room_points_world(room))
            cols.append(room.colors)
            ids.append(onp.full(room.points.shape[0], room.id, onp.int64))
        if not pts:
            return onp.zeros((0, 3)), onp.zeros((0, 3)), onp.zeros((0,), onp.int64)
        return onp.concatenate(pts), onp.concatenate(cols), onp.concatenate(ids)

    def frame_rooms(self) -> onp.ndarray:
        """``(T,)`` live room id of each logged frame (-1 where none: failed rooms).

        A frame covered by two rooms goes to the earlier one; frames dropped by
        subsampling take the room whose segment covers them."""
        ids = self.log["frame_id"]
        out = onp.full(ids.shape[0], -1, onp.int64)
        final = {r.id: self._final_room(r) for r in self.rooms}
        for room in sorted(self.rooms, key=lambda r: -r.segment[0]):
            if room.merged_from:
                continue  # merged rooms are reached through their constituents
            target = final[room.id]
            if target < 0:
                continue
            inside = (ids >= room.segment[0]) & (ids <= room.segment[1])
            out[inside] = target
        return out

    def _final_room(self, room: RoomRecord) -> int:
        seen = set()
        while room.status == RoomStatus.MERGED and room.id not in seen:
            seen.add(room.id)
            room = self.rooms[room.merged_into]
        return room.id if room.live else -1

