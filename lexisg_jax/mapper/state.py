"""The mapper's output: :class:`MapResult`, the scene graph with the frame store and diagnostics.

The map is the :class:`~lexisg_jax.scene_graph.SceneGraph` pytree the mapper's
transitions built (:mod:`lexisg_jax.mapper.transitions`); :attr:`MapResult.rooms` and
:attr:`MapResult.edges` are records read off it and the frame store beside it
(:mod:`lexisg_jax.mapper.record_views`). Room clouds and objects are in **room frames**;
world coordinates always come from the current room poses.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Dict, List, Optional, Sequence, Tuple

import numpy as onp

from ..graph import RoomPoseGraph
from ..rooms.gravity import MapUp, estimate_map_up, estimate_room_up, quat_wxyz_to_matrix
from ..scene_graph import LabelTable, SceneGraph, object_points_world, room_points_world
from .config import MapperConfig
from .records import EdgeRecord, FrameLog, RoomRecord, RoomStatus, Timing, compose_params
from .store import EdgePairs, RoomFrames

if TYPE_CHECKING:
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


@dataclasses.dataclass
class MapResult:
    """The map (its scene graph and frame store), the per-frame log and the diagnostics."""

    config: MapperConfig
    scene_graph: SceneGraph
    """The map: live rooms as Sim(3) nodes with their transition and loop-closure edges,
    failed rooms as failed nodes on weak leaf edges, each room's frame range, cloud and
    objects (room frames), in capacity buckets."""
    labels: LabelTable
    """Label strings of :attr:`scene_graph`'s object label ids."""
    frames: List[RoomFrames]
    """The frame store: per room, what the scene graph does not hold (stream ids,
    camera-to-room poses, colours, area labels, features, provenance)."""
    pairs: List[EdgePairs]
    """Per edge ever added: its frame pairs and scene-graph slot."""
    log: Dict[str, onp.ndarray]
    timing: Timing
    optimizer_log: List[Dict[str, float]]
    merge_rejections: List[Tuple[int, int, str]] = dataclasses.field(default_factory=list)
    """``(old room, new room, reason)`` of every loop-closure candidate that verification rejected."""
    saved_up: Optional[onp.ndarray] = dataclasses.field(default=None, repr=False)
    """``(3,)`` up read back by ``load_map`` (None: estimated from the rooms on demand)."""

    def __repr__(self) -> str:
        return (f"MapResult({len(self.live_rooms())} live rooms of {len(self.rooms)}, "
                f"{sum(r.objects.count for r in self.live_rooms())} objects, "
                f"{len(self.live_edges())} live edges, {len(self.log.get('frame_id', ()))} frames, "
                f"mode={self.config.mode!r})")

    @classmethod
    def from_records(cls, config: MapperConfig, graph: RoomPoseGraph, rooms: Sequence[RoomRecord],
                     log: Optional[Dict[str, onp.ndarray]] = None, timing: Optional[Timing] = None
                     ) -> "MapResult":
        """A map of live rooms given as records on ``graph``'s nodes (no edges; for tests
        and hand-made maps): the scene graph is built through the mapper's transitions."""
        from ..scene_graph import scene_graph_from_rooms
        from .transitions import MapState, room_objects_set, _room_points, _set_frames

        state = MapState(scene=scene_graph_from_rooms(graph, 0), hysteresis=None, exit_confidence=None,
                         exit_armed=None)
        labels, frames = LabelTable(), []
        for r in rooms:
            sg = _set_frames(state.scene, [r.node], [int(r.segment[0])], [int(r.segment[1]) + 1])
            state = dataclasses.replace(state, scene=_room_points(sg, r.node, onp.asarray(r.points)))
            state, slots = room_objects_set(state, r.node, r.objects, labels)
            frames.append(RoomFrames(
                id=r.id, frame_ids=r.frame_ids, segment=tuple(r.segment), node=r.node, local_poses=r.local_poses,
                colors=r.colors, areas=r.areas, features=r.features, images=r.images,
                boundary_depth=dict(r.boundary_depth), object_slots=slots, object_extents=r.objects.extents,
                object_num_frames=r.objects.num_frames, object_track_ids=r.objects.track_ids, closed=r.closed,
                length_cut=r.length_cut))
        return cls(config=config, scene_graph=state.scene, labels=labels, frames=frames, pairs=[],
                   log=log or {}, timing=timing or Timing(), optimizer_log=[])

    # --- records read off the scene graph ------------------------------------------------
    @property
    def graph(self) -> RoomPoseGraph:
        """The room pose graph of the live rooms (the scene graph's rooms without the failed
        nodes and their leaf edges): what the optimiser solves."""
        if "_graph" not in self.__dict__:
            from .transitions import live_graph

            self.__dict__["_graph"] = live_graph(self.scene_graph)
        return self.__dict__["_graph"]

    @property
    def rooms(self) -> List[RoomRecord]:
        """Every room in creation order (live, failed, merged), read off the scene graph."""
        if "_rooms" not in self.__dict__:
            from .record_views import room_records

            self.__dict__["_rooms"] = room_records(self.scene_graph, self.labels, self.frames)
        return self.__dict__["_rooms"]

    @property
    def edges(self) -> List[EdgeRecord]:
        """Every edge ever added (live and superseded), read off the scene graph."""
        if "_edges" not in self.__dict__:
            from .record_views import edge_records

            self.__dict__["_edges"] = edge_records(self.scene_graph, self.pairs)
        return self.__dict__["_edges"]

    @property
    def object_feature_dim(self) -> int:
        return int(self.scene_graph.objects.feature.shape[1])

    def keyframe_rows(self, capacity: Optional[int] = None) -> Tuple[onp.ndarray, "MapKeyframes"]:
        """``(stream ids, keyframes)`` as a pytree of ``(node, camera-to-room pose)`` rows
        (:func:`~lexisg_jax.mapper.map_state.map_keyframes`): with
        :func:`~lexisg_jax.mapper.map_state.keyframe_positions` the keyframe positions are a
        jittable function of :attr:`scene_graph`'s room poses."""
        from .map_state import map_keyframes

        return map_keyframes(self, capacity)

    def _world(self):
        """``(room points, room owner, object points, object owner)`` in the world frame."""
        if "_world_views" not in self.__dict__:
            from ..scene_graph.areas import area_roots

            pts, owner = room_points_world(self.scene_graph)
            owner = area_roots(self.scene_graph, owner)  # an open-plan area's rows: its room's
            opts, oowner = object_points_world(self.scene_graph)
            self.__dict__["_world_views"] = (onp.asarray(pts, onp.float64), onp.asarray(owner),
                                             onp.asarray(opts, onp.float64), onp.asarray(oowner))
        return self.__dict__["_world_views"]

    # --- gravity ---------------------------------------------------------------------
    def gravity(self) -> Optional[MapUp]:
        """The up estimate of every live room and of the map (:mod:`lexisg_jax.rooms.gravity`),
        computed from the current room poses on first use and cached."""
        if "_gravity" not in self.__dict__:
            ups, rots = {}, {}
            for room in self.live_rooms():
                est = estimate_room_up(room.points, room.local_poses)
                if est is not None:
                    ups[room.id] = est
                    rots[room.id] = quat_wxyz_to_matrix(self.room_pose(room)[:4])
            self.__dict__["_gravity"] = estimate_map_up(ups, rots)
        return self.__dict__["_gravity"]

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
        return onp.asarray(self.scene_graph.rooms.poses.wxyz_xyz_logs)[room.node]

    def room_groups(self) -> List[List[int]]:
        """Live room ids grouped by space: a room closed by a length cut
        (``MapperConfig.max_room_frames``) and the live rooms after it up to the next cue
        cut are one space; without length cuts every live room is its own group. A room
        that a loop-closure merge replaced passes its cut on to the merged room."""
        final = {r.id: self._final_room(r) for r in self.rooms}
        groups: List[List[int]] = []
        where: dict = {}
        prev_cut, prev_group = False, None
        for r in sorted(self.rooms, key=lambda q: q.segment[0]):
            if r.merged_from:
                continue  # reached through its constituents
            target = final[r.id]
            if target >= 0:
                if target in where:
                    g = where[target]
                elif prev_cut and prev_group is not None:
                    g = prev_group
                    groups[g].append(target)
                else:
                    g = len(groups)
                    groups.append([target])
                where[target] = g
                prev_group = g
            prev_cut = r.length_cut
        return groups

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
        pts, owner = self._world()[:2]
        return pts[owner == room.node]

    def object_points_world(self, room: RoomRecord, k: int) -> onp.ndarray:
        """``(P, 3)`` object ``k`` of a live room in the world frame (from :attr:`scene_graph`)."""
        _, _, pts, owner = self._world()
        return pts[owner == int(self.frames[room.id].object_slots[k])]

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
