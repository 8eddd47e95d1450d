"""The mapper's state as one pytree and its pure transitions, ``state = step(state, event)``.

:class:`MapState` is the map: the :class:`~lexisg_jax.scene_graph.SceneGraph` (rooms as
Sim(3) nodes, transition and loop-closure edges, each room's frame range, failure flag,
cloud and objects, all in room frames), the hysteresis state of the room detector, the
loop-closure :class:`~lexisg_jax.rooms.loop_closure.RoomDatabase`, and counters. Each
event of the method is one function that returns a new state and never changes its
input:

=====================  ======================================================
event                  transition
=====================  ======================================================
a frame's cue          :func:`frame_cue` (cue scores, entry and exit hysteresis)
a segment closed       :func:`segment_closed`
a room reconstructed   :func:`room_added` (node, frame range, cloud)
a room failed          :func:`room_failed` (a failed node on a weak leaf edge)
an edge estimated      :func:`edge_added`
a room's objects       :func:`room_objects_set`
features stored        :func:`features_stored` (the loop-closure database)
a loop closure merged  :func:`rooms_merged`
the graph optimised    :func:`poses_optimised`
=====================  ======================================================

The impure calls (the front end's reconstruction, pair poses and masks) stay in the
driver, :class:`~lexisg_jax.mapper.streaming.StreamingMapper`, which feeds their results
to these transitions; the host-side frame store (:mod:`lexisg_jax.mapper.store`) sits
beside the state. Failed rooms are nodes marked failed
(:data:`~lexisg_jax.scene_graph.FailureReason.RECONSTRUCTION`) joined to the live room
whose keyframe is nearest before their first frame by one weak leaf edge
(``MapperConfig.gap_sigma``): the scene graph stays connected and a leaf moves no other
room. The optimiser sees :func:`live_graph`, the rooms without the failed nodes; after
it, each failed node is placed where its leaf edge puts it (:func:`poses_optimised`).
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError
from ..graph import EdgeKind, RoomPoseGraph, add_edge, capacity_bucket
from ..graph import pytree as rg
from ..rooms.cues import CuePrompts, cue_scores
from ..rooms.hysteresis import HysteresisState, hysteresis_step
from ..rooms.loop_closure import RoomDatabase, database_add, empty_room_database
from ..scene_graph import (
    FailureReason,
    LabelTable,
    SceneGraph,
    add_room,
    add_room_objects,
    compact_points,
    empty_scene_graph,
    pad_scene_graph,
    remove_objects,
    remove_rooms,
    reserve_scene_graph,
    set_room_failure,
    set_room_points,
    with_object_feature_dim,
)
from ..sim3 import Sim3
from .records import compose_params

__all__ = [
    "CueParams", "MapState", "edge_added", "features_stored", "frame_cue", "initial_map_state", "live_graph",
    "failed_room_attached", "labels_compacted", "length_cut", "poses_optimised", "room_added", "room_failed", "room_objects_set", "rooms_merged",
    "segment_closed",
]


@jdc.pytree_dataclass
class CueParams:
    """What scoring a frame needs besides the state: prompts and detector parameters."""

    prompts: CuePrompts
    hysteresis: Any
    temperature: jax.Array
    exit_persistence: jax.Array
    """Frames below the threshold that end a cue stretch (``inf``: no exit trigger)."""


@jdc.pytree_dataclass
class MapState:
    """The mapper's state (see the module docstring)."""

    scene: SceneGraph
    """The map."""
    hysteresis: HysteresisState
    """The entry detector (:func:`lexisg_jax.rooms.hysteresis.hysteresis_step`)."""
    exit_confidence: jax.Array
    """``()`` frames below the threshold since the exit detector was armed."""
    exit_armed: jax.Array
    """``()`` bool, an entry trigger armed the exit detector."""
    database: Optional[RoomDatabase] = None
    """Loop-closure features of the live rooms, by node (None before the first room)."""
    segments: jdc.Static[int] = 0
    """Segments closed so far."""
    edges_solved: jdc.Static[int] = 0
    """Edges added before the last optimisation (``EdgePairs`` in the frame store)."""


def initial_map_state(hysteresis: HysteresisState, node_capacity: int, dtype: Any = None) -> MapState:
    """An empty map: ``node_capacity`` room slots and twice as many edge slots up front."""
    scene = empty_scene_graph(0, node_capacity, 2 * node_capacity, object_capacity=64,
                              room_point_capacity=1 << 15, object_point_capacity=1 << 13, dtype=dtype)
    return MapState(scene=scene, hysteresis=hysteresis, exit_confidence=jnp.zeros(()),
                    exit_armed=jnp.zeros((), bool))


@jax.jit
def _cue_step(hstate: HysteresisState, e_conf: jax.Array, e_armed: jax.Array, features: jax.Array, cue: CueParams
              ) -> Tuple[HysteresisState, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    s = cue_scores(features, cue.prompts, cue.temperature)
    score = s.score[0]
    params = cue.hysteresis
    new, trig = hysteresis_step(hstate, score, params)
    below = score <= params.threshold
    e_conf = jnp.where(e_armed, jnp.where(below, e_conf + 1.0, 0.0), 0.0)
    e_ready = e_armed & (e_conf >= cue.exit_persistence)
    stretch = new.room_length - cue.exit_persistence  # frames of the cue stretch itself
    e_trig = e_ready & (stretch >= params.min_room_length) & ~trig
    e_armed = (e_armed & ~e_ready) | trig
    e_conf = jnp.where(e_ready | trig, 0.0, e_conf)
    new = jdc.replace(
        new,
        room_length=jnp.where(e_trig, 0, new.room_length).astype(new.room_length.dtype),
        confidence=jnp.where(e_trig, jnp.zeros_like(new.confidence), new.confidence),
    )
    conf = jnp.where(trig, params.persistence, new.confidence)
    return new, e_conf, e_armed, trig | e_trig, score, conf


def frame_cue(state: MapState, features: Any, cue: CueParams) -> Tuple[MapState, bool, float, float]:
    """Score one frame and advance the entry hysteresis and the exit detector.

    Returns ``(state, trigger, score, confidence)``. *Entry* (the paper's rule): a
    sustained transition cue ends the room. *Exit*: armed only by an entry trigger, it
    counts frames below the threshold and fires after ``exit_persistence`` of them, so
    the stretch of sustained cue itself (a corridor, a long doorway passage) becomes its
    own segment; if that stretch is shorter than ``min_room_length`` the exit is
    cancelled (the frames join the next room). Either trigger starts a new room.
    """
    h, e_conf, e_armed, trig, score, conf = _cue_step(
        state.hysteresis, state.exit_confidence, state.exit_armed, jnp.asarray(features).reshape(1, -1), cue)
    new = jdc.replace(state, hysteresis=h, exit_confidence=e_conf, exit_armed=e_armed)
    return new, bool(trig), float(score), float(conf)


def length_cut(state: MapState) -> MapState:
    """A segment closed for its length (``MapperConfig.max_room_frames``), not by a cue:
    the entry hysteresis' room length restarts (so ``min_room_length`` holds for the next
    segment); its confidence and arming, and the exit detector, carry on."""
    h = state.hysteresis
    return jdc.replace(state, hysteresis=jdc.replace(h, room_length=jnp.zeros_like(h.room_length)))


def segment_closed(state: MapState) -> MapState:
    return jdc.replace(state, segments=state.segments + 1)


def _padded_rows(points: onp.ndarray, dtype: Any) -> Tuple[onp.ndarray, onp.int32]:
    rows = onp.zeros((capacity_bucket(points.shape[0], 16), 3), dtype)
    rows[: points.shape[0]] = points
    return rows, onp.int32(points.shape[0])


def _pose_dtype(sg: SceneGraph) -> Any:
    return onp.asarray(sg.rooms.poses.wxyz_xyz_logs).dtype


def _fit_rows(sg: SceneGraph, room_rows: int = 0, object_rows: int = 0) -> SceneGraph:
    """Room for that many more point rows: repack the buffers first when stale rows
    (replaced clouds, merged rooms, re-fused objects) would otherwise make them grow, so
    the buffers stay bounded by the live map and their capacities settle."""
    over = (int(sg.room_points_used) + room_rows > sg.room_points.shape[0]
            or int(sg.object_points_used) + object_rows > sg.object_points.shape[0])
    if over:
        sg = compact_points(sg)
    return reserve_scene_graph(sg, room_points=room_rows, object_points=object_rows)


def _room_points(sg: SceneGraph, node: int, points: onp.ndarray) -> SceneGraph:
    if not points.shape[0]:
        return sg
    sg = _fit_rows(sg, room_rows=points.shape[0])
    rows, count = _padded_rows(points, _pose_dtype(sg))
    return set_room_points(sg, node, rows, count)


def room_added(state: MapState, pose: onp.ndarray, frame_range: Tuple[int, int], points: onp.ndarray
               ) -> Tuple[MapState, int]:
    """A reconstructed room: a node at world pose ``pose`` (8,) with its frame range
    ``[start, end)`` and its cloud (room frame). Returns ``(state, node)``."""
    sg = reserve_scene_graph(state.scene, rooms=2, edges=4)
    sg, node = add_room(sg, Sim3(jnp.asarray(pose, _pose_dtype(sg))), onp.int32(frame_range[0]),
                        onp.int32(frame_range[1]))
    node = int(node)
    return jdc.replace(state, scene=_room_points(sg, node, onp.asarray(points))), node


def room_failed(state: MapState, frame_range: Tuple[int, int], host: int, local: onp.ndarray, sigma: float
                ) -> Tuple[MapState, int]:
    """A room whose reconstruction failed: a failed node with its frame range and no cloud,
    joined to live room ``host`` by a leaf edge ``local`` (the host's camera-to-room pose
    of the keyframe nearest the failure) with ``sqrt_info = I / sigma``."""
    sg = reserve_scene_graph(state.scene, rooms=1, edges=1)
    dtype = _pose_dtype(sg)
    place = compose_params(onp.asarray(sg.rooms.poses.wxyz_xyz_logs)[host], local)
    sg, node = add_room(sg, Sim3(jnp.asarray(place, dtype)), onp.int32(frame_range[0]), onp.int32(frame_range[1]))
    node = int(node)
    sg = set_room_failure(sg, node, FailureReason.RECONSTRUCTION)
    return failed_room_attached(jdc.replace(state, scene=sg), node, host, local, sigma), node


def failed_room_attached(state: MapState, node: int, host: int, local: onp.ndarray, sigma: float) -> MapState:
    """(Re)join failed node ``node`` to live room ``host`` by its leaf edge and place it there
    (after a merge removed the room it hung on)."""
    sg = reserve_scene_graph(state.scene, edges=1)
    dtype = _pose_dtype(sg)
    info = jnp.asarray(onp.eye(7, dtype=dtype) / float(sigma))
    rooms = add_edge(sg.rooms, host, node, Sim3(jnp.asarray(local, dtype)), info, EdgeKind.TRANSITION)
    params = onp.array(rooms.poses.wxyz_xyz_logs)
    params[node] = compose_params(params[host], local)
    rooms = jdc.replace(rooms, poses=Sim3(jnp.asarray(params, dtype)))
    return jdc.replace(state, scene=jdc.replace(sg, rooms=rooms))


def edge_added(state: MapState, a: int, b: int, measured: onp.ndarray, sqrt_info: onp.ndarray, kind: int
               ) -> Tuple[MapState, int]:
    """Edge ``a -> b`` (``Z ~= T_a^-1 T_b``); returns ``(state, edge slot)``."""
    sg = reserve_scene_graph(state.scene, edges=1)
    slot = int(onp.argmin(onp.asarray(sg.rooms.edges.valid)))  # add_edge fills the first free slot
    rooms = add_edge(sg.rooms, a, b, Sim3(jnp.asarray(measured)), jnp.asarray(sqrt_info), kind)
    return jdc.replace(state, scene=jdc.replace(sg, rooms=rooms)), slot


def room_objects_set(state: MapState, node: int, objects: Any, labels: LabelTable) -> Tuple[MapState, onp.ndarray]:
    """Replace room ``node``'s objects (a :class:`~lexisg_jax.mapper.objects.RoomObjects`,
    room frame); returns ``(state, object slots)`` in the objects' order."""
    sg = state.scene
    mine = onp.flatnonzero(onp.asarray(sg.objects.mask) & (onp.asarray(sg.objects.room) == node))
    if mine.size:
        sg = remove_objects(sg, mine)
    if not objects.count:
        return jdc.replace(state, scene=sg), onp.zeros(0, onp.int64)
    d = int(objects.features.shape[1])
    if sg.objects.feature.shape[1] != d:
        if onp.asarray(sg.objects.mask).any():
            raise LexisgError(f"objects.features: dimension {d}, the map's objects have {sg.objects.feature.shape[1]}")
        sg = with_object_feature_dim(sg, d)
    sg = reserve_scene_graph(_fit_rows(sg, object_rows=objects.points.shape[0]), objects=objects.count)
    sg, slots = add_room_objects(sg, node, objects, labels)
    return jdc.replace(state, scene=sg), slots


def labels_compacted(state: MapState, labels: LabelTable) -> Tuple[MapState, LabelTable]:
    """Repack the point buffers and keep only the labels of live objects (ids renumbered
    in slot order): the map as it is saved."""
    sg = compact_points(state.scene)
    mask, old = onp.asarray(sg.objects.mask), onp.asarray(sg.objects.label)
    table, new = LabelTable(), onp.full(old.shape, -1, onp.int32)
    for k in onp.flatnonzero(mask & (old >= 0)).tolist():
        new[k] = table.id_of(labels.name_of(int(old[k])))
    objects = jdc.replace(sg.objects, label=rg.to_device(new))
    return jdc.replace(state, scene=jdc.replace(sg, objects=objects)), table


def features_stored(state: MapState, node: int, features: onp.ndarray, frame_ids: onp.ndarray,
                    images: int) -> MapState:
    """Room ``node``'s image features in the loop-closure database (``images``: the
    database's per-room image capacity). Raises LexisgError for unusable features."""
    db = state.database
    if db is None:
        db = empty_room_database(8, capacity_bucket(images), features.shape[1], onp.float64)
    return jdc.replace(state, database=database_add(db, node, features, frame_ids))


def _set_frames(sg: SceneGraph, nodes: Sequence[int], start: Sequence[int], end: Sequence[int]) -> SceneGraph:
    ra = sg.room_attrs
    fs, fe = onp.array(ra.frame_start), onp.array(ra.frame_end)
    fs[list(nodes)], fe[list(nodes)] = start, end
    return jdc.replace(sg, room_attrs=jdc.replace(ra, frame_start=rg.to_device(fs), frame_end=rg.to_device(fe)))


def rooms_merged(state: MapState, graph: RoomPoseGraph, database: RoomDatabase, old: int, new: int, merged: int,
                 frame_range: Tuple[int, int], points: onp.ndarray) -> MapState:
    """A verified loop closure: ``graph`` is the room graph after the merge
    (:func:`~lexisg_jax.rooms.loop_merge.apply_merge`: nodes ``old`` and ``new`` replaced by
    ``merged``, their edges by the re-estimated ones); the two rooms' clouds and objects
    go, the merged room gets its frame range and cloud (room frame)."""
    sg = pad_scene_graph(state.scene, rg.node_capacity(graph), rg.edge_capacity(graph))
    sg = remove_rooms(sg, [old, new])
    sg = _set_frames(sg, [old, new], [-1, -1], [-1, -1])
    sg = _set_frames(jdc.replace(sg, rooms=graph), [merged], [frame_range[0]], [frame_range[1]])
    return jdc.replace(state, scene=_room_points(sg, merged, onp.asarray(points)), database=database)


def live_graph(scene: SceneGraph) -> RoomPoseGraph:
    """The room graph without failed nodes, open-plan area nodes and their leaf edges (what
    the optimiser solves)."""
    rooms = scene.rooms
    # failed nodes and open-plan area nodes (the output's view of a split room) leave
    failed = (onp.asarray(scene.room_attrs.failed) | (onp.asarray(scene.room_attrs.area_of) >= 0)) \
        & onp.asarray(rooms.node_mask)
    if not failed.any():
        return rooms
    e = rooms.edges
    touch = failed[onp.asarray(e.i)] | failed[onp.asarray(e.j)]
    return jdc.replace(rooms, node_mask=rg.to_device(onp.asarray(rooms.node_mask) & ~failed),
                       edges=jdc.replace(e, valid=rg.to_device(onp.asarray(e.valid) & ~touch)))


def failed_leaf_edges(scene: SceneGraph) -> dict:
    """Failed node -> ``(host node, edge slot)`` of its leaf edge."""
    rooms = scene.rooms
    failed = onp.asarray(scene.room_attrs.failed) & onp.asarray(rooms.node_mask)
    e = rooms.edges
    i, j, valid = onp.asarray(e.i), onp.asarray(e.j), onp.asarray(e.valid)
    return {int(j[k]): (int(i[k]), int(k)) for k in onp.flatnonzero(valid & failed[j])}


def poses_optimised(state: MapState, poses: onp.ndarray) -> MapState:
    """New world poses ``(N, 8)`` of the live rooms; each failed node follows its leaf edge."""
    sg = state.scene
    rooms = sg.rooms
    dtype = _pose_dtype(sg)
    params = onp.array(poses, dtype)
    measured = onp.asarray(rooms.edges.measured.wxyz_xyz_logs)
    for node, (host, slot) in failed_leaf_edges(sg).items():
        params[node] = compose_params(params[host], measured[slot])
    rooms = jdc.replace(rooms, poses=Sim3(jnp.asarray(params, dtype)))
    return jdc.replace(state, scene=jdc.replace(sg, rooms=rooms))
