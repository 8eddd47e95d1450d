"""A mapped scene as pytrees: its :class:`~lexisg_jax.scene_graph.SceneGraph` and keyframes.

:func:`map_scene_graph` gives the scene graph of a :class:`~lexisg_jax.mapper.state.MapResult`:
the mapper's state (live rooms are its Sim(3) nodes, transition and loop-closure edges
its edges, each room's frame range and cloud and its objects in room frames, in
capacity buckets). :func:`map_keyframes` lists the
keyframes as ``(node, camera-to-room pose)`` rows, so :func:`keyframe_positions` gives
their world positions from any room poses: a mapped scene's ATE is then a jittable,
differentiable function of the room graph (and, through
:func:`lexisg_jax.optim.optimize`'s implicit gradient, of its edge measurements), and
scenes padded to one bucket stack for ``jax.vmap``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Dict, Sequence, Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..graph import RoomPoseGraph, capacity_bucket
from ..scene_graph import LabelTable, SceneGraph
from ..scene_graph.areas import split_room_areas
from ..sim3 import Sim3

if TYPE_CHECKING:
    from .state import MapResult
    from .store import RoomFrames

__all__ = ["MapKeyframes", "failed_room_poses", "keyframe_poses", "keyframe_positions", "map_keyframes",
           "map_scene_graph", "output_scene"]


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
    """The scene graph of a map and the table of its object labels: the mapper's state
    (:mod:`lexisg_jax.mapper.transitions`) as it stood when the result was taken. Rooms are
    the live rooms (graph nodes, the mapper's slots) and each failed room as a node marked
    failed (``room_attrs.failed``, ``failure_reason``
    :data:`~lexisg_jax.scene_graph.FailureReason.RECONSTRUCTION`; its text in
    ``RoomRecord.reason``) with its frame range and no cloud, on one weak leaf edge
    (``MapperConfig.gap_sigma``) from the live room whose keyframe is nearest before its
    first frame; room clouds and objects stay in their room frames."""
    return result.scene_graph, result.labels


def failed_room_poses(result: "MapResult") -> Dict[int, onp.ndarray]:
    """Room id -> ``(8,)`` world pose of each failed room's node in the map's scene graph
    (a failed room with no live room to place it by is absent)."""
    sg = result.scene_graph
    slots = onp.flatnonzero(onp.asarray(sg.rooms.node_mask) & onp.asarray(sg.room_attrs.failed))
    start = onp.asarray(sg.room_attrs.frame_start)
    poses = onp.asarray(sg.rooms.poses.wxyz_xyz_logs, onp.float64)
    by_start = {int(start[k]): poses[k] for k in slots}
    return {r.id: by_start[int(r.segment[0])] for r in result.failed_rooms() if int(r.segment[0]) in by_start}


def output_scene(scene: SceneGraph, store: Sequence["RoomFrames"], gap_sigma: float) -> SceneGraph:
    """The mapper's scene graph as the map gives it out: each further open-plan area of a
    split room (``RoomFrames.areas``, the room's cloud ordered by area) a node of its own
    (:func:`lexisg_jax.scene_graph.areas.split_room_areas`); the optimiser's graph
    (:func:`lexisg_jax.mapper.transitions.live_graph`) leaves those nodes out. Eager."""
    live = onp.asarray(scene.rooms.node_mask)
    splits = [(f.node, f.areas) for f in store
              if f.areas is not None and f.merged_into < 0 and f.node >= 0 and live[f.node]]
    if not splits:
        return scene
    return split_room_areas(scene, splits, onp.eye(7) / float(gap_sigma))[0]
