"""A mapped scene as pytrees: its :class:`~lexisg_jax.scene_graph.SceneGraph` and keyframes.

:func:`map_scene_graph` builds the scene graph of a :class:`~lexisg_jax.mapper.state.MapResult`:
the room pose graph as is (live rooms are its Sim(3) nodes, transition and
loop-closure edges its edges), each live room's frame range and cloud (room frame)
and its objects (room frame), in capacity buckets; each further area of a room the
open-plan split divided is a node of its own (:mod:`lexisg_jax.scene_graph.areas`).
:func:`map_keyframes` lists the keyframes as ``(node, camera-to-room pose)`` rows, so
:func:`keyframe_positions` gives their world positions from any room poses: a mapped
scene's ATE is then a jittable, differentiable function of the room graph (and, through
:func:`lexisg_jax.optim.optimize`'s implicit gradient, of its edge measurements), and
scenes padded to one bucket stack for ``jax.vmap``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Dict, Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..graph import EdgeKind, RoomPoseGraph, add_edge, capacity_bucket
from ..scene_graph import (
    FailureReason,
    LabelTable,
    SceneGraph,
    add_room,
    add_room_objects,
    reserve_scene_graph,
    scene_graph_from_rooms,
    set_room_failure,
    set_room_points,
)
from ..scene_graph.areas import split_room_areas
from ..sim3 import Sim3

if TYPE_CHECKING:
    from .state import MapResult, RoomRecord

__all__ = ["MapKeyframes", "failed_room_poses", "keyframe_poses", "keyframe_positions", "map_keyframes",
           "map_scene_graph"]


@jdc.pytree_dataclass
class MapKeyframes:
    """Keyframes of a map, ``K`` rows (a capacity bucket; padding masked)."""

    node: jax.Array
    """``(K,)`` int32 room node of each keyframe (0 in padding)."""
    local: Sim3
    """``(K,)`` camera-to-room poses."""
    mask: jax.Array
    """``(K,)`` bool."""


def map_keyframes(result: "MapResult", capacity: int | None = None) -> Tuple[onp.ndarray, MapKeyframes]:
    """``(stream ids (k,), keyframes)`` of the map, the same keyframes as
    :meth:`MapResult.keyframes` (a frame in two rooms from the earlier one), padded to
    ``capacity`` rows (default: the power-of-two bucket)."""
    best: Dict[int, Tuple[int, int, onp.ndarray]] = {}
    for room in result.live_rooms():
        first = int(room.segment[0])
        for fid, pose in zip(room.frame_ids.tolist(), room.local_poses):
            if fid not in best or first < best[fid][0]:
                best[fid] = (first, room.node, pose)
    ids = onp.asarray(sorted(best), onp.int64)
    k = ids.size
    cap = capacity_bucket(k) if capacity is None else int(capacity)
    node = onp.zeros(cap, onp.int32)
    local = onp.tile(onp.array([1.0, 0, 0, 0, 0, 0, 0, 0]), (cap, 1))
    for r, fid in enumerate(ids.tolist()):
        node[r] = best[fid][1]
        local[r] = best[fid][2]
    return ids, MapKeyframes(node=jnp.asarray(node), local=Sim3(jnp.asarray(local)),
                             mask=jnp.asarray(onp.arange(cap) < k))


def keyframe_positions(rooms: RoomPoseGraph, keyframes: MapKeyframes) -> jax.Array:
    """``(K, 3)`` world positions of the keyframes under the graph's room poses; jittable."""
    room = Sim3(rooms.poses.wxyz_xyz_logs[keyframes.node])
    return (room @ keyframes.local).translation()


@jax.jit
def keyframe_poses(rooms: RoomPoseGraph, keyframes: MapKeyframes) -> Sim3:
    """``(K,)`` camera-to-world poses of the keyframes under the graph's room poses; jittable."""
    return Sim3(rooms.poses.wxyz_xyz_logs[keyframes.node]) @ keyframes.local


def map_scene_graph(result: "MapResult") -> Tuple[SceneGraph, LabelTable]:
    """The scene graph of a map and the table of its object labels (eager).

    Rooms are the live rooms (graph nodes, the mapper's slots); room clouds and objects
    stay in their room frames, so the scene graph's world views follow any new room
    poses. Each failed room follows as a node marked failed
    (``room_attrs.failed``, ``failure_reason`` :data:`FailureReason.RECONSTRUCTION`; its
    text in ``RoomRecord.reason``) with its frame range and no cloud, placed where the
    live room before it (else after it) saw its first frame and linked to that room by
    one weak leaf edge (``MapperConfig.gap_sigma``): the graph stays connected and a
    leaf moves no other room, so the live rooms' optimum is unchanged.
    """
    rooms = result.live_rooms()
    n_pts = sum(r.points.shape[0] for r in rooms)
    n_obj = sum(r.objects.count for r in rooms)
    n_obj_pts = sum(r.objects.points.shape[0] for r in rooms)
    sg = scene_graph_from_rooms(
        result.graph, result.object_feature_dim, capacity_bucket(n_obj),
        capacity_bucket(n_pts + 16 * len(rooms)), capacity_bucket(n_obj_pts + 16 * max(n_obj, 1)))
    attrs = sg.room_attrs
    start = onp.asarray(attrs.frame_start).copy()
    end = onp.asarray(attrs.frame_end).copy()
    for r in rooms:
        start[r.node], end[r.node] = int(r.segment[0]), int(r.segment[1]) + 1
    sg = jdc.replace(sg, room_attrs=jdc.replace(attrs, frame_start=jnp.asarray(start), frame_end=jnp.asarray(end)))
    labels = LabelTable()
    dtype = onp.asarray(sg.room_points).dtype
    for r in rooms:
        if r.points.shape[0]:
            rows = onp.zeros((capacity_bucket(r.points.shape[0], 16), 3), dtype)
            rows[: r.points.shape[0]] = r.points
            sg = set_room_points(sg, r.node, rows, onp.int32(r.points.shape[0]))
        if r.objects.count:
            sg, _ = add_room_objects(sg, r.node, r.objects, labels)
    sg, _ = split_room_areas(sg, [(r.node, r.areas) for r in rooms if r.areas is not None],
                             onp.eye(7) / float(result.config.gap_sigma))
    return _add_failed_rooms(sg, result), labels


def _failure_host(result: "MapResult", failed: "RoomRecord") -> Tuple["RoomRecord", onp.ndarray] | None:
    """The live room holding the keyframe nearest before the failed room's first frame
    (else nearest after it), and that keyframe's camera-to-room pose."""
    start = int(failed.segment[0])
    best = None
    for r in result.live_rooms():
        ids = onp.asarray(r.frame_ids)
        if not ids.size:
            continue
        before = ids <= start
        k = int(onp.argmax(onp.where(before, ids, -1))) if before.any() else int(onp.argmin(ids))
        key = (0, start - int(ids[k])) if before.any() else (1, int(ids[k]) - start)
        if best is None or key < best[0]:
            best = (key, r, onp.asarray(r.local_poses[k], onp.float64))
    return None if best is None else (best[1], best[2])


def _add_failed_rooms(sg: SceneGraph, result: "MapResult") -> SceneGraph:
    failed = [(r, h) for r in result.failed_rooms() if (h := _failure_host(result, r)) is not None]
    if not failed:
        return sg
    sg = reserve_scene_graph(sg, rooms=len(failed), edges=len(failed))
    dtype = onp.asarray(sg.rooms.poses.wxyz_xyz_logs).dtype
    info = jnp.asarray(onp.eye(7, dtype=dtype) / float(result.config.gap_sigma))
    for room, (host, local) in failed:
        place = Sim3(jnp.asarray(result.room_pose(host), dtype)) @ Sim3(jnp.asarray(local, dtype))
        sg, node = add_room(sg, place, onp.int32(room.segment[0]), onp.int32(room.segment[1] + 1))
        rooms = add_edge(sg.rooms, host.node, node, Sim3(jnp.asarray(local, dtype)), info, EdgeKind.TRANSITION)
        sg = set_room_failure(jdc.replace(sg, rooms=rooms), node, FailureReason.RECONSTRUCTION)
    return sg


def failed_room_poses(result: "MapResult") -> Dict[int, onp.ndarray]:
    """Room id -> ``(8,)`` world pose of each failed room's node in the map's scene graph
    (see :func:`map_scene_graph`; a failed room with no live room to place it by is absent)."""
    sg = result.scene_graph
    slots = onp.flatnonzero(onp.asarray(sg.rooms.node_mask) & onp.asarray(sg.room_attrs.failed))
    start = onp.asarray(sg.room_attrs.frame_start)
    poses = onp.asarray(sg.rooms.poses.wxyz_xyz_logs, onp.float64)
    by_start = {int(start[k]): poses[k] for k in slots}
    return {r.id: by_start[int(r.segment[0])] for r in result.failed_rooms() if int(r.segment[0]) in by_start}
