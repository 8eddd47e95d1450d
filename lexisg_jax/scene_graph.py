"""The hierarchical 3D scene graph as pure pytrees (paper section III.B).

Layers and frames
-----------------
* **Rooms** ``v_ri``: the :class:`~lexisg_jax.graph.RoomPoseGraph` (poses ``T_ri``,
  world-from-room, and the room-room edges ``E_RR``) plus :class:`RoomAttributes`: the
  frame range ``[frame_start, frame_end)`` of the batch the room was reconstructed from
  (``-1, -1`` when unknown), a failure flag with a :class:`FailureReason` code, and the
  room's point cloud ``P_ri``, **in the room frame**, as ``(offset, count)`` into the
  flat buffer ``SceneGraph.room_points``.
* **Objects** ``v_oi`` (:class:`ObjectNodes`): parent room index, pose ``T_ri_oi``
  (object-to-room, Sim3) **relative to the parent room**, feature vector ``f_oi``
  ``(D,)``, integer label id, axis-aligned bounding box ``aabb = [min, max]`` in the
  room frame, the object's points **in its room's frame** as ``(offset, count)`` into
  ``SceneGraph.object_points``, and a mask.
* **Room-object edges** ``E_RO`` are implied by ``ObjectNodes.room``;
  :func:`room_object_edges` lists them explicitly for export. They are not optimised.

Because objects and points are stored room-relative, optimising the room poses moves
them implicitly: :func:`object_points_world`, :func:`room_points_world` and
:func:`object_poses_world` apply the current room poses.

Buffers
-------
Every array has a capacity along its leading axis (powers of two by default, see
:func:`~lexisg_jax.graph.capacity_bucket`), so a growing scene compiles a bounded
number of times and scenes stack for ``vmap``. Point buffers are append-only: writing
a cloud takes the next ``count`` rows after ``*_points_used`` and marks each row with
its owner in ``*_point_owner``; replaced or removed clouds leave rows with owner -1
until :func:`compact_points` repacks the buffers (eagerly).

Labels
------
Label *strings* are not pytree data (a growing vocabulary would change the tree
structure and force recompiles); ``ObjectNodes.label`` holds ids into a
:class:`LabelTable` kept beside the scene graph.

Updates
-------
``try_*`` functions are pure and jittable and report failure with an ``ok`` flag (and
an index of -1) instead of raising, leaving the scene unchanged. The plain functions
run the same code; called eagerly they first validate their inputs and raise
:class:`~lexisg_jax.errors.LexisgError` (naming field and index) when an input is bad
or a capacity is exhausted (grow with :func:`reserve_scene_graph`); under ``jit`` they
behave like the ``try_*`` version.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from . import graph as rg
from .errors import field_error
from .graph import RoomPoseGraph
from .sim3 import Sim3
from .field_checks import (
    check_finite,
    check_index_array,
    check_shape,
    check_sim3_params,
    first_index,
    is_traced,
)
from .graph import validate_room_graph

__all__ = [
    "FailureReason",
    "LabelTable",
    "ObjectNodes",
    "RoomAttributes",
    "SceneGraph",
    "add_object",
    "add_room",
    "add_room_objects",
    "compact_points",
    "empty_scene_graph",
    "merge_rooms",
    "num_objects",
    "object_points_world",
    "object_poses_world",
    "pad_scene_graph",
    "remove_objects",
    "remove_rooms",
    "reserve_scene_graph",
    "room_object_edges",
    "room_points_world",
    "scene_graph_from_rooms",
    "set_room_failure",
    "set_room_points",
    "stack_scene_graphs",
    "try_add_object",
    "try_add_room",
    "try_set_room_points",
    "unstack_scene_graphs",
    "validate_scene_graph",
]


class FailureReason:
    """Integer codes stored in ``RoomAttributes.failure_reason``."""

    NONE = 0
    """The room is fine."""
    RECONSTRUCTION = 1
    """The feed-forward reconstruction gave no usable geometry (paper III.C)."""
    NO_TRANSITION_EDGE = 2
    """No transition edge to the previous room could be estimated (paper III.D)."""
    TOO_FEW_FRAMES = 3
    """The batch had too few frames to reconstruct."""
    OTHER = 4
    """Anything else."""

    ALL = (NONE, RECONSTRUCTION, NO_TRANSITION_EDGE, TOO_FEW_FRAMES, OTHER)


class LabelTable:
    """Label strings <-> integer ids (host-side, outside the pytree).

    Ids are assigned in first-seen order and never change.
    """

    def __init__(self, names: Sequence[str] = ()) -> None:
        self._names: list[str] = []
        self._ids: dict[str, int] = {}
        for name in names:
            self.id_of(name)

    def id_of(self, name: str, add: bool = True) -> int:
        """Id of ``name``; a new name gets the next id (or raises if ``add`` is False)."""
        if not isinstance(name, str):
            raise field_error("label", None, f"expected a string, got {name!r}")
        if name not in self._ids:
            if not add:
                raise field_error("label", None, f"unknown label {name!r}")
            self._ids[name] = len(self._names)
            self._names.append(name)
        return self._ids[name]

    def name_of(self, label_id: int) -> str:
        if not 0 <= int(label_id) < len(self._names):
            raise field_error("label", None, f"unknown label id {int(label_id)}")
        return self._names[int(label_id)]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._names)

    def __len__(self) -> int:
        return len(self._names)


@jdc.pytree_dataclass
class RoomAttributes:
    """Per-room data beside the room pose graph, capacity ``N`` (same slots)."""

    frame_start: jax.Array
    """``(N,)`` int32, first frame of the room's batch (-1: unknown)."""
    frame_end: jax.Array
    """``(N,)`` int32, one past the last frame (-1: unknown)."""
    failed: jax.Array
    """``(N,)`` bool, the room could not be mapped properly."""
    failure_reason: jax.Array
    """``(N,)`` int32, a :class:`FailureReason` code (``NONE`` iff not failed)."""
    point_offset: jax.Array
    """``(N,)`` int32, first row of the room's cloud in ``SceneGraph.room_points``."""
    point_count: jax.Array
    """``(N,)`` int32, rows of the room's cloud (0: none)."""


@jdc.pytree_dataclass
class ObjectNodes:
    """Object nodes, capacity ``M``."""

    room: jax.Array
    """``(M,)`` int32, parent room slot."""
    pose: Sim3
    """``(M,)`` ``T_ri_oi``: object-to-room, relative to the parent room."""
    feature: jax.Array
    """``(M, D)`` semantic feature ``f_oi``."""
    label: jax.Array
    """``(M,)`` int32, id into a :class:`LabelTable` (-1: none)."""
    point_offset: jax.Array
    """``(M,)`` int32, first row in ``SceneGraph.object_points``."""
    point_count: jax.Array
    """``(M,)`` int32, rows of the object's cloud."""
    aabb: jax.Array
    """``(M, 2, 3)`` axis-aligned box ``[min, max]`` in the parent room's frame."""
    mask: jax.Array
    """``(M,)`` bool; padded or removed objects are False."""


@jdc.pytree_dataclass
class SceneGraph:
    """Rooms, objects and their point buffers (see the module docstring)."""

    rooms: RoomPoseGraph
    """Room poses and room-room edges."""
    room_attrs: RoomAttributes
    """Per-room attributes, aligned with ``rooms`` slots."""
    objects: ObjectNodes
    """Object nodes."""
    room_points: jax.Array
    """``(P, 3)`` room clouds, each in its room's frame."""
    room_point_owner: jax.Array
    """``(P,)`` int32, room slot owning each row (-1: free or stale)."""
    room_points_used: jax.Array
    """``()`` int32, rows ``[0, used)`` have been written."""
    object_points: jax.Array
    """``(Q, 3)`` object clouds, each in its parent room's frame."""
    object_point_owner: jax.Array
    """``(Q,)`` int32, object slot owning each row (-1: free or stale)."""
    object_points_used: jax.Array
    """``()`` int32, rows ``[0, used)`` have been written."""


# --- construction and capacities --------------------------------------------------


def _dtype(sg_or_graph: SceneGraph | RoomPoseGraph) -> Any:
    g = sg_or_graph.rooms if isinstance(sg_or_graph, SceneGraph) else sg_or_graph
    return g.poses.wxyz_xyz_logs.dtype


def _host(x: Any) -> jax.Array:
    return rg.to_device(x)


def _empty_room_attrs(n: int) -> RoomAttributes:
    return RoomAttributes(
        frame_start=_host(onp.full((n,), -1, onp.int32)),
        frame_end=_host(onp.full((n,), -1, onp.int32)),
        failed=_host(onp.zeros((n,), bool)),
        failure_reason=_host(onp.zeros((n,), onp.int32)),
        point_offset=_host(onp.zeros((n,), onp.int32)),
        point_count=_host(onp.zeros((n,), onp.int32)),
    )


def _empty_objects(m: int, feature_dim: int, dtype: Any) -> ObjectNodes:
    pose = onp.zeros((m, 8), dtype)
    pose[:, 0] = 1.0
    return ObjectNodes(
        room=_host(onp.zeros((m,), onp.int32)),
        pose=Sim3(_host(pose)),
        feature=_host(onp.zeros((m, feature_dim), dtype)),
        label=_host(onp.full((m,), -1, onp.int32)),
        point_offset=_host(onp.zeros((m,), onp.int32)),
        point_count=_host(onp.zeros((m,), onp.int32)),
        aabb=_host(onp.zeros((m, 2, 3), dtype)),
        mask=_host(onp.zeros((m,), bool)),
    )


def scene_graph_from_rooms(
    rooms: RoomPoseGraph,
    feature_dim: int,
    object_capacity: int = 8,
    room_point_capacity: int = 1024,
    object_point_capacity: int = 1024,
) -> SceneGraph:
    """Wrap a (validated) room pose graph; no objects, no points, unknown frame ranges."""
    validate_room_graph(rooms)
    if int(feature_dim) < 0:
        raise field_error("feature_dim", None, f"{feature_dim} is negative")
    n = rooms.node_mask.shape[0]
    dtype = _dtype(rooms)
    return SceneGraph(
        rooms=rooms,
        room_attrs=_empty_room_attrs(n),
        objects=_empty_objects(int(object_capacity), int(feature_dim), dtype),
        room_points=_host(onp.zeros((int(room_point_capacity), 3), dtype)),
        room_point_owner=_host(onp.full((int(room_point_capacity),), -1, onp.int32)),
        room_points_used=_host(onp.int32(0)),
        object_points=_host(onp.zeros((int(object_point_capacity), 3), dtype)),
        object_point_owner=_host(onp.full((int(object_point_capacity),), -1, onp.int32)),
        object_points_used=_host(onp.int32(0)),
    )


def empty_scene_graph(
    feature_dim: int,
    room_capacity: int = 8,
    edge_capacity: int = 8,
    object_capacity: int = 8,
    room_point_capacity: int = 1024,
    object_point_capacity: int = 1024,
    dtype: Any = None,
) -> SceneGraph:
    """A scene with no room and no object (default float dtype unless given)."""
    rooms = rg.empty_room_graph(room_capacity, edge_capacity, dtype)
    return scene_graph_from_rooms(
        rooms, feature_dim, object_capacity, room_point_capacity, object_point_capacity
    )


def _cat(a: jax.Array, pad: int, value: Any) -> jax.Array:
    if pad == 0:
        return a
    fill = onp.full((pad, *a.shape[1:]), value, dtype=a.dtype)
    if is_traced(a):
        return jnp.concatenate([a, fill])
    return _host(onp.concatenate([onp.asarray(a), fill]))


def pad_scene_graph(
    sg: SceneGraph,
    room_capacity: int | None = None,
    edge_capacity: int | None = None,
    object_capacity: int | None = None,
    room_point_capacity: int | None = None,
    object_point_capacity: int | None = None,
) -> SceneGraph:
    """Pad every capacity given (``None`` keeps it); padding never shrinks.

    Padded rooms follow :func:`~lexisg_jax.graph.pad_graph` with frames -1 and no points;
    padded objects are identity poses with zero features, label -1, mask False; padded
    point rows are zero with owner -1.
    """
    n, e = rg.node_capacity(sg.rooms), rg.edge_capacity(sg.rooms)
    m, p, q = sg.objects.mask.shape[0], sg.room_points.shape[0], sg.object_points.shape[0]
    want = {
        "room_capacity": (room_capacity, n),
        "edge_capacity": (edge_capacity, e),
        "object_capacity": (object_capacity, m),
        "room_point_capacity": (room_point_capacity, p),
        "object_point_capacity": (object_point_capacity, q),
    }
    new = {}
    for name, (value, cur) in want.items():
        value = cur if value is None else int(value)
        if value < cur:
            raise field_error(name, None, f"{value} < current capacity {cur}")
        new[name] = value
    dn, dm = new["room_capacity"] - n, new["object_capacity"] - m
    dp, dq = new["room_point_capacity"] - p, new["object_point_capacity"] - q
    rooms = rg.pad_graph(sg.rooms, new["room_capacity"], new["edge_capacity"])
    ra = sg.room_attrs
    attrs = RoomAttributes(
        frame_start=_cat(ra.frame_start, dn, -1),
        frame_end=_cat(ra.frame_end, dn, -1),
        failed=_cat(ra.failed, dn, False),
        failure_reason=_cat(ra.failure_reason, dn, FailureReason.NONE),
        point_offset=_cat(ra.point_offset, dn, 0),
        point_count=_cat(ra.point_count, dn, 0),
    )
    ob = sg.objects
    pose_pad = onp.zeros((dm, 8), dtype=ob.pose.wxyz_xyz_logs.dtype)
    pose_pad[:, 0] = 1.0
    if is_traced(ob.pose.wxyz_xyz_logs):
        pose = jnp.concatenate([ob.pose.wxyz_xyz_logs, pose_pad])
    else:
        pose = _host(onp.concatenate([onp.asarray(ob.pose.wxyz_xyz_logs), pose_pad]))
    objects = ObjectNodes(
        room=_cat(ob.room, dm, 0),
        pose=Sim3(pose),
        feature=_cat(ob.feature, dm, 0),
        label=_cat(ob.label, dm, -1),
        point_offset=_cat(ob.point_offset, dm, 0),
        point_count=_cat(ob.point_count, dm, 0),
        aabb=_cat(ob.aabb, dm, 0),
        mask=_cat(ob.mask, dm, False),
    )
    return SceneGraph(
        rooms=rooms,
        room_attrs=attrs,
        objects=objects,
        room_points=_cat(sg.room_points, dp, 0),
        room_point_owner=_cat(sg.room_point_owner, dp, -1),
        room_points_used=sg.room_points_used,
        object_points=_cat(sg.object_points, dq, 0),
        object_point_owner=_cat(sg.object_point_owner, dq, -1),
        object_points_used=sg.object_points_used,
    )


def num_objects(sg: SceneGraph) -> jax.Array:
    """Number of live objects (int32; jittable)."""
    return jnp.sum(sg.objects.mask, axis=-1, dtype=jnp.int32)


def reserve_scene_graph(
    sg: SceneGraph,
    rooms: int = 0,
    edges: int = 0,
    objects: int = 0,
    room_points: int = 0,
    object_points: int = 0,
) -> SceneGraph:
    """Grow (eagerly, to power-of-two buckets) so that this many more can be added.

    Rooms, edges and objects fill the first free slot, so the live counts decide; point
    rows are appended after ``*_points_used``. Capacities never shrink.
    """

    def need(used: int, extra: int, cap: int) -> int:
        total = int(used) + int(extra)
        return cap if total <= cap else rg.capacity_bucket(total)

    return pad_scene_graph(
        sg,
        need(rg.num_rooms(sg.rooms), rooms, rg.node_capacity(sg.rooms)),
        need(rg.num_edges(sg.rooms), edges, rg.edge_capacity(sg.rooms)),
        need(num_objects(sg), objects, sg.objects.mask.shape[0]),
        need(sg.room_points_used, room_points, sg.room_points.shape[0]),
        need(sg.object_points_used, object_points, sg.object_points.shape[0]),
    )


def stack_scene_graphs(graphs: Sequence[SceneGraph]) -> SceneGraph:
    """Stack scenes on a new leading axis, padding each capacity to the common bucket."""
    graphs = list(graphs)
    if not graphs:
        raise field_error("graphs", None, "nothing to stack")
    for k, g in enumerate(graphs):
        if not isinstance(g, SceneGraph) or g.objects.mask.ndim != 1:
            raise field_error("graphs", k, "expected an un-stacked SceneGraph")
    dims = {g.objects.feature.shape[1] for g in graphs}
    if len(dims) > 1:
        raise field_error("graphs", None, f"feature dimensions differ: {sorted(dims)}")
    caps = [
        rg.capacity_bucket(max(f(g) for g in graphs))
        for f in (
            lambda g: rg.node_capacity(g.rooms),
            lambda g: rg.edge_capacity(g.rooms),
            lambda g: g.objects.mask.shape[0],
            lambda g: g.room_points.shape[0],
            lambda g: g.object_points.shape[0],
        )
    ]
    padded = [pad_scene_graph(g, *caps) for g in graphs]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *padded)


def unstack_scene_graphs(graphs: SceneGraph) -> list[SceneGraph]:
    """Inverse of :func:`stack_scene_graphs`."""
    return [jax.tree.map(lambda x, k=k: x[k], graphs) for k in range(graphs.objects.mask.shape[0])]


# --- point buffers ------------------------------------------------------------------


def _write_points(
    buffer: jax.Array,
    owner: jax.Array,
    used: jax.Array,
    points: jax.Array,
    count: jax.Array,
    owner_id: jax.Array,
    ok: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Append ``points[:count]`` after ``used`` if ``ok`` and they fit.

    Returns ``(buffer, owner, used, offset, ok)``.
    """
    cap = buffer.shape[0]
    k = points.shape[0]
    ok = ok & (count >= 0) & (count <= k) & (used + count <= cap)
    rows = jnp.arange(k, dtype=jnp.int32)
    idx = jnp.where(ok & (rows < count), used + rows, cap)
    buffer = buffer.at[idx].set(points.astype(buffer.dtype), mode="drop")
    owner = owner.at[idx].set(owner_id, mode="drop")
    offset = jnp.where(ok, used, 0).astype(jnp.int32)
    used = jnp.where(ok, used + count, used).astype(jnp.int32)
    return buffer, owner, used, offset, ok


def _points_and_count(points: Any, count: Any, dtype: Any, field: str) -> tuple[jax.Array, jax.Array]:
    if points is None:
        return jnp.zeros((0, 3), dtype), jnp.asarray(0, jnp.int32)
    pts = jnp.asarray(points, dtype)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise field_error(field, None, f"wrong shape {pts.shape}, expected (K, 3)")
    cnt = jnp.asarray(pts.shape[0] if count is None else count, jnp.int32)
    return pts, cnt


def _check_points_eager(points: Any, count: Any, field: str) -> None:
    if points is None:
        return
    pts = check_shape(points, (None, 3), field)
    check_finite(pts, field)
    if count is not None and not 0 <= int(count) <= pts.shape[0]:
        raise field_error("count", None, f"{int(count)} not in [0, {pts.shape[0]}]")


def _live_room(sg: SceneGraph, room: jax.Array) -> jax.Array:
    n = sg.rooms.node_mask.shape[0]
    return (room >= 0) & (room < n) & sg.rooms.node_mask[jnp.clip(room, 0, n - 1)]


def _check_live_room_eager(sg: SceneGraph, room: Any, field: str = "room") -> int:
    r = onp.asarray(room)
    if r.ndim != 0 or r.dtype == bool or not onp.issubdtype(r.dtype, onp.integer):
        raise field_error(field, None, f"expected an integer room index, got {room!r}")
    n = rg.node_capacity(sg.rooms)
    if not (0 <= int(r) < n) or not bool(sg.rooms.node_mask[int(r)]):
        raise field_error(field, None, f"room {int(r)} is not a live room")
    return int(r)


def _check_rows_fit(sg: SceneGraph, buffer: str, count: int) -> None:
    used = int(getattr(sg, f"{buffer}_used"))
    cap = getattr(sg, buffer).shape[0]
    if used + count > cap:
        raise field_error(
            buffer, None,
            f"{count} more rows do not fit ({used} of {cap} used); reserve_scene_graph() first",
        )


@jax.jit
def try_set_room_points(
    sg: SceneGraph, room: Any, points: Any, count: Any = None
) -> tuple[SceneGraph, jax.Array]:
    """Replace room ``room``'s cloud by ``points[:count]`` (room frame); jittable.

    Returns ``(scene, ok)``; not ok (scene unchanged) if the room is not live or the
    rows do not fit. The previous cloud's rows become stale (owner -1).
    """
    room = jnp.asarray(room, jnp.int32)
    pts, cnt = _points_and_count(points, count, _dtype(sg), "points")
    ok = _live_room(sg, room)
    owner = jnp.where(ok & (sg.room_point_owner == room), -1, sg.room_point_owner)
    buf, owner2, used, offset, ok = _write_points(
        sg.room_points, owner, sg.room_points_used, pts, cnt, room, ok
    )
    owner = jnp.where(ok, owner2, sg.room_point_owner)
    n = sg.rooms.node_mask.shape[0]
    slot = jnp.where(ok, room, n)
    ra = sg.room_attrs
    attrs = jdc.replace(
        ra,
        point_offset=ra.point_offset.at[slot].set(offset, mode="drop"),
        point_count=ra.point_count.at[slot].set(cnt, mode="drop"),
    )
    new = jdc.replace(
        sg, room_attrs=attrs, room_points=buf, room_point_owner=owner, room_points_used=used
    )
    return new, ok


def set_room_points(sg: SceneGraph, room: Any, points: Any, count: Any = None) -> SceneGraph:
    """Eager-checked :func:`try_set_room_points` (raises LexisgError on bad input/full)."""
    if not is_traced(sg, room, points, count):
        _check_live_room_eager(sg, room)
        _check_points_eager(points, count, "points")
        k = onp.asarray(points).shape[0] if count is None else int(count)
        _check_rows_fit(sg, "room_points", k)
    sg, _ = try_set_room_points(sg, room, points, count)
    return sg


# --- rooms ---------------------------------------------------------------------------


@jax.jit
def try_add_room(
    sg: SceneGraph,
    pose: Sim3,
    frame_start: Any = -1,
    frame_end: Any = -1,
    points: Any = None,
    count: Any = None,
) -> tuple[SceneGraph, jax.Array, jax.Array]:
    """Add a room (first free slot) with its frame range and optional cloud; jittable.

    Returns ``(scene, index, ok)``; when no room slot is free or the cloud does not fit,
    ``ok`` is False, ``index`` -1 and the scene unchanged.
    """
    rooms, idx, ok = rg.try_add_room(sg.rooms, pose)
    n = rooms.node_mask.shape[0]
    slot = jnp.where(ok, idx, n)
    ra = sg.room_attrs
    attrs = RoomAttributes(
        frame_start=ra.frame_start.at[slot].set(jnp.asarray(frame_start, jnp.int32), mode="drop"),
        frame_end=ra.frame_end.at[slot].set(jnp.asarray(frame_end, jnp.int32), mode="drop"),
        failed=ra.failed.at[slot].set(False, mode="drop"),
        failure_reason=ra.failure_reason.at[slot].set(FailureReason.NONE, mode="drop"),
        point_offset=ra.point_offset.at[slot].set(0, mode="drop"),
        point_count=ra.point_count.at[slot].set(0, mode="drop"),
    )
    new = jdc.replace(sg, rooms=rooms, room_attrs=attrs)
    if points is not None:
        new, ok_pts = try_set_room_points(new, idx, points, count)
        ok = ok & ok_pts
    new = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, sg)
    return new, jnp.where(ok, idx, -1).astype(jnp.int32), ok


def _check_frames_eager(frame_start: Any, frame_end: Any) -> None:
    for name, v in (("frame_start", frame_start), ("frame_end", frame_end)):
        a = onp.asarray(v)
        if a.ndim != 0 or a.dtype == bool or not onp.issubdtype(a.dtype, onp.integer):
            raise field_error(name, None, f"expected an integer, got {v!r}")
    s, e = int(frame_start), int(frame_end)
    if (s, e) != (-1, -1) and not 0 <= s <= e:
        raise field_error("frame_end", None, f"frame range [{s}, {e}) is not 0 <= start <= end")


def add_room(
    sg: SceneGraph,
    pose: Sim3,
    frame_start: Any = -1,
    frame_end: Any = -1,
    points: Any = None,
    count: Any = None,
) -> tuple[SceneGraph, jax.Array]:
    """Eager-checked :func:`try_add_room`; returns ``(scene, index)``."""
    if not is_traced(sg, pose, frame_start, frame_end, points, count):
        check_sim3_params(rg._sim3_params(pose, "pose"), "pose")
        _check_frames_eager(frame_start, frame_end)
        _check_points_eager(points, count, "points")
        if onp.asarray(sg.rooms.node_mask).all():
            raise field_error(
                "rooms.node_mask", None, "all room slots are full; reserve_scene_graph() first"
            )
        if points is not None:
            k = onp.asarray(points).shape[0] if count is None else int(count)
            _check_rows_fit(sg, "room_points", k)
    sg, idx, _ = try_add_room(sg, pose, frame_start, frame_end, points, count)
    return sg, idx


def set_room_failure(sg: SceneGraph, room: Any, reason: Any) -> SceneGraph:
    """Mark room ``room`` failed with a :class:`FailureReason` (``NONE`` clears it).

    Eagerly checks that the room is live and the code known; jittable (an invalid room
    is ignored under jit).
    """
    if not is_traced(sg, room, reason):
        _check_live_room_eager(sg, room)
        if int(reason) not in FailureReason.ALL:
            raise field_error("reason", None, f"unknown failure reason {int(reason)}")
    return _set_failure(sg, rg.as_int32(room), rg.as_int32(reason))


@jax.jit
def _set_failure(sg: SceneGraph, room: jax.Array, reason: jax.Array) -> SceneGraph:
    slot = jnp.where(_live_room(sg, room), room, sg.rooms.node_mask.shape[0])
    ra = sg.room_attrs
    attrs = jdc.replace(
        ra,
        failed=ra.failed.at[slot].set(reason != FailureReason.NONE, mode="drop"),
        failure_reason=ra.failure_reason.at[slot].set(reason, mode="drop"),
    )
    return jdc.replace(sg, room_attrs=attrs)


@jax.jit
def _drop_objects(sg: SceneGraph, drop: jax.Array) -> SceneGraph:
    """Mask objects where ``drop`` (M,) and mark their point rows stale."""
    ob = sg.objects
    m = ob.mask.shape[0]
    owner = sg.object_point_owner
    stale = (owner >= 0) & drop[jnp.clip(owner, 0, m - 1)]
    objects = jdc.replace(
        ob,
        mask=ob.mask & ~drop,
        point_count=jnp.where(drop, 0, ob.point_count),
        point_offset=jnp.where(drop, 0, ob.point_offset),
    )
    return jdc.replace(sg, objects=objects, object_point_owner=jnp.where(stale, -1, owner))


def remove_rooms(sg: SceneGraph, indices: Any) -> SceneGraph:
    """Remove rooms, their edges, their clouds and all their objects.

    Eagerly raises LexisgError for an index that is not a live room; under jit such
    indices are ignored (see :func:`lexisg_jax.graph.try_remove_rooms`).
    """
    if not is_traced(sg, indices):
        rg._check_live_indices(sg.rooms, indices, "indices")
    return _remove_rooms(sg, rg.as_int32(indices, at_least_1d=True))


@jax.jit
def _remove_rooms(sg: SceneGraph, idx: jax.Array) -> SceneGraph:
    n = sg.rooms.node_mask.shape[0]
    removed = rg.index_mask(idx, n) & sg.rooms.node_mask
    rooms = rg.try_remove_rooms(sg.rooms, idx)
    ra = sg.room_attrs
    attrs = jdc.replace(
        ra,
        point_count=jnp.where(removed, 0, ra.point_count),
        point_offset=jnp.where(removed, 0, ra.point_offset),
        failed=jnp.where(removed, False, ra.failed),
        failure_reason=jnp.where(removed, FailureReason.NONE, ra.failure_reason),
    )
    owner = sg.room_point_owner
    stale = (owner >= 0) & removed[jnp.clip(owner, 0, n - 1)]
    sg = jdc.replace(
        sg, rooms=rooms, room_attrs=attrs, room_point_owner=jnp.where(stale, -1, owner)
    )
    ob = sg.objects
    drop = ob.mask & removed[jnp.clip(ob.room, 0, n - 1)]
    return _drop_objects(sg, drop)


# --- objects ---------------------------------------------------------------------------


@jax.jit
def try_add_object(
    sg: SceneGraph,
    room: Any,
    pose: Sim3,
    feature: Any,
    label: Any = -1,
    points: Any = None,
    count: Any = None,
    aabb: Any = None,
) -> tuple[SceneGraph, jax.Array, jax.Array]:
    """Add an object of room ``room`` in the first free object slot; jittable.

    ``pose`` is ``T_ri_oi`` (object-to-room); ``points[:count]`` and ``aabb`` are in the
    room frame. With ``aabb=None`` the box is that of the points, or the degenerate box
    at the object's origin when there are none. Returns ``(scene, index, ok)``; not ok
    (scene unchanged, index -1) when the room is not live, no object slot is free or
    the points do not fit.
    """
    dtype = _dtype(sg)
    ob = sg.objects
    m = ob.mask.shape[0]
    room = jnp.asarray(room, jnp.int32)
    idx, free = rg._first_free(ob.mask)
    ok = free & _live_room(sg, room)
    pts, cnt = _points_and_count(points, count, dtype, "points")
    buf, owner, used, offset, ok = _write_points(
        sg.object_points, sg.object_point_owner, sg.object_points_used, pts, cnt, idx, ok
    )
    params = jnp.asarray(pose.wxyz_xyz_logs, dtype).reshape(8)
    if aabb is None:
        rows = jnp.arange(pts.shape[0])[:, None] < cnt
        lo = jnp.min(jnp.where(rows, pts, jnp.inf), axis=0, initial=jnp.inf)
        hi = jnp.max(jnp.where(rows, pts, -jnp.inf), axis=0, initial=-jnp.inf)
        origin = params[4:7]
        box = jnp.stack([jnp.where(cnt > 0, lo, origin), jnp.where(cnt > 0, hi, origin)])
    else:
        box = jnp.asarray(aabb, dtype).reshape(2, 3)
    slot = jnp.where(ok, idx, m)
    feat = jnp.asarray(feature, dtype).reshape(ob.feature.shape[1:])
    objects = ObjectNodes(
        room=ob.room.at[slot].set(room, mode="drop"),
        pose=Sim3(ob.pose.wxyz_xyz_logs.at[slot].set(params, mode="drop")),
        feature=ob.feature.at[slot].set(feat, mode="drop"),
        label=ob.label.at[slot].set(jnp.asarray(label, jnp.int32), mode="drop"),
        point_offset=ob.point_offset.at[slot].set(offset, mode="drop"),
        point_count=ob.point_count.at[slot].set(jnp.where(ok, cnt, 0), mode="drop"),
        aabb=ob.aabb.at[slot].set(box, mode="drop"),
        mask=ob.mask.at[slot].set(True, mode="drop"),
    )
    new = jdc.replace(
        sg, objects=objects, object_points=buf, object_point_owner=owner, object_points_used=used
    )
    return new, jnp.where(ok, idx, -1).astype(jnp.int32), ok


def add_object(
    sg: SceneGraph,
    room: Any,
    pose: Sim3,
    feature: Any,
    label: Any = -1,
    points: Any = None,
    count: Any = None,
    aabb: Any = None,
) -> tuple[SceneGraph, jax.Array]:
    """Eager-checked :func:`try_add_object`; returns ``(scene, index)``.

    Raises LexisgError for a room that is not live, a bad pose, a feature of the wrong
    shape or not finite, a label below -1, bad points, a box that is not finite or has
    ``min > max``, or exhausted object slots / point rows.
    """
    if not is_traced(sg, room, pose, feature, label, points, count, aabb):
        _check_live_room_eager(sg, room)
        check_sim3_params(rg._sim3_params(pose, "pose"), "pose")
        d = sg.objects.feature.shape[1]
        check_finite(check_shape(feature, (d,), "feature"), "feature")
        lab = onp.asarray(label)
        if lab.ndim != 0 or not onp.issubdtype(lab.dtype, onp.integer) or int(lab) < -1:
            raise field_error("label", None, f"expected an integer id >= -1, got {label!r}")
        _check_points_eager(points, count, "points")
        if aabb is not None:
            box = check_finite(check_shape(aabb, (2, 3), "aabb"), "aabb")
            if (box[0] > box[1]).any():
                raise field_error("aabb", int(onp.argmax(box[0] > box[1])), "min > max")
        if onp.asarray(sg.objects.mask).all():
            raise field_error(
                "objects.mask", None, "all object slots are full; reserve_scene_graph() first"
            )
        if points is not None:
            k = onp.asarray(points).shape[0] if count is None else int(count)
            _check_rows_fit(sg, "object_points", k)
    sg, idx, _ = try_add_object(sg, room, pose, feature, label, points, count, aabb)
    return sg, idx


def add_room_objects(
    sg: SceneGraph, room: Any, objects: Any, labels: LabelTable, grow: bool = True
) -> tuple[SceneGraph, onp.ndarray]:
    """Add every object of one room at once (eager); returns ``(scene, indices)``.

    ``objects`` is duck-typed like :class:`lexisg_jax.mapper.objects.RoomObjects`:
    ``poses (K, 8)`` Sim3 parameters of ``T_ro``, ``features (K, D)``, ``labels`` (K
    strings, mapped through ``labels``), ``aabb (K, 2, 3)``, ``points (P, 3)`` and
    ``point_object (P,)``, all in the room frame. With ``grow`` the scene is first
    enlarged (:func:`reserve_scene_graph`) to fit; point clouds are padded to
    power-of-two row counts so that the jitted insert compiles a bounded number of
    times.
    """
    poses = check_shape(objects.poses, (None, 8), "objects.poses")
    k = poses.shape[0]
    d = sg.objects.feature.shape[1]
    feats = check_shape(objects.features, (k, d), "objects.features")
    aabb = check_shape(objects.aabb, (k, 2, 3), "objects.aabb")
    names = list(objects.labels)
    if len(names) != k:
        raise field_error("objects.labels", None, f"{len(names)} labels for {k} objects")
    pts = check_finite(check_shape(objects.points, (None, 3), "objects.points"), "objects.points")
    owner = check_index_array(objects.point_object, "objects.point_object")
    if owner.shape[0] != pts.shape[0]:
        raise field_error("objects.point_object", None, f"{owner.shape[0]} owners for {pts.shape[0]} points")
    bad = (owner < 0) | (owner >= k)
    if bad.any():
        raise field_error("objects.point_object", int(onp.argmax(bad)), "object index out of range")
    if grow:
        sg = reserve_scene_graph(sg, objects=k, object_points=pts.shape[0])
    out = []
    for i in range(k):
        mine = pts[owner == i]
        rows = onp.zeros((rg.capacity_bucket(mine.shape[0], 16), 3), mine.dtype)
        rows[: mine.shape[0]] = mine
        sg, idx = add_object(
            sg, room, Sim3(rg.to_device(poses[i], _dtype(sg))), feats[i],
            onp.int32(labels.id_of(names[i])), rows, onp.int32(mine.shape[0]), aabb[i],
        )
        out.append(int(idx))
    return sg, onp.asarray(out, dtype=onp.int64)


def remove_objects(sg: SceneGraph, indices: Any) -> SceneGraph:
    """Remove objects (their point rows become stale).

    Eagerly raises LexisgError for an index that is not a live object; under jit such
    indices are ignored.
    """
    m = sg.objects.mask.shape[0]
    if not is_traced(sg, indices):
        idx = check_index_array(indices, "indices")
        mask = onp.asarray(sg.objects.mask)
        for k, v in enumerate(idx):
            if not (0 <= v < m) or not mask[v]:
                raise field_error("indices", k, f"object {int(v)} is not a live object")
    return _remove_objects(sg, rg.as_int32(indices, at_least_1d=True))


@jax.jit
def _remove_objects(sg: SceneGraph, idx: jax.Array) -> SceneGraph:
    return _drop_objects(sg, rg.index_mask(idx, sg.objects.mask.shape[0]) & sg.objects.mask)


def merge_rooms(
    sg: SceneGraph, a: Any, b: Any, pose: Sim3
) -> tuple[SceneGraph, jax.Array]:
    """Merge rooms ``a`` and ``b`` into a new room with world pose ``pose``.

    The room pose graph is updated with :func:`lexisg_jax.graph.merge_rooms` (both rooms
    and their edges removed, the merged room in the first free slot; the caller adds the
    new edges). The objects of ``a`` and ``b`` are re-parented to the merged room, their
    poses, points and boxes re-expressed in its frame (``T_new^-1 T_a``); a box becomes
    the box of the old box's transformed corners. The rooms' clouds, re-expressed, are
    concatenated into the merged room's cloud. The frame range is the union and the
    failure flag is cleared. Eager; raises LexisgError for bad input or when the room
    point buffer cannot take the merged cloud.
    """
    ia = _check_live_room_eager(sg, a, "a")
    ib = _check_live_room_eager(sg, b, "b")
    if ia == ib:
        raise field_error("b", None, f"cannot merge room {ia} with itself")
    check_sim3_params(rg._sim3_params(pose, "pose"), "pose")
    n = rg.node_capacity(sg.rooms)
    pose = Sim3(rg.to_device(onp.asarray(pose.wxyz_xyz_logs).reshape(8), _dtype(sg)))
    moved_rooms = onp.zeros(n, bool)
    moved_rooms[[ia, ib]] = True
    delta, mats = _deltas(sg.rooms.poses, pose)
    mats = onp.asarray(mats)
    ra = sg.room_attrs
    buf = onp.asarray(sg.room_points)
    clouds = []
    for r in (ia, ib):
        off, cnt = int(ra.point_offset[r]), int(ra.point_count[r])
        clouds.append(buf[off : off + cnt] @ mats[r, :3, :3].T + mats[r, :3, 3])
    cloud = onp.concatenate(clouds)
    _check_rows_fit(sg, "room_points", int(cloud.shape[0]))
    fs = [int(ra.frame_start[r]) for r in (ia, ib) if int(ra.frame_start[r]) >= 0]
    fe = [int(ra.frame_end[r]) for r in (ia, ib) if int(ra.frame_end[r]) >= 0]

    ob = sg.objects
    mask_np = onp.asarray(ob.mask)
    moved_objects = mask_np & onp.isin(onp.asarray(ob.room), [ia, ib])
    sg = _reexpress_objects(sg, delta, _host(moved_rooms))
    # Hide the moving objects so remove_rooms keeps them; re-attach them below.
    sg = jdc.replace(sg, objects=jdc.replace(sg.objects, mask=_host(mask_np & ~moved_objects)))
    rooms, new = rg.merge_rooms(sg.rooms, ia, ib, pose)
    sg = remove_rooms(sg, [ia, ib])
    new = int(new)
    attrs = {name: onp.array(getattr(sg.room_attrs, name)) for name in (
        "frame_start", "frame_end", "failed", "failure_reason", "point_offset", "point_count")}
    attrs["frame_start"][new] = min(fs) if fs else -1
    attrs["frame_end"][new] = max(fe) if fe else -1
    attrs["failed"][new] = False
    attrs["failure_reason"][new] = FailureReason.NONE
    attrs["point_offset"][new] = 0
    attrs["point_count"][new] = 0
    sg = jdc.replace(
        sg,
        rooms=rooms,
        room_attrs=RoomAttributes(**{k: _host(v) for k, v in attrs.items()}),
        objects=jdc.replace(
            sg.objects,
            room=_host(onp.where(moved_objects, new, onp.asarray(sg.objects.room)).astype(onp.int32)),
            mask=_host(onp.asarray(sg.objects.mask) | moved_objects),
        ),
    )
    if cloud.shape[0]:
        sg = set_room_points(sg, new, cloud)
    return sg, _host(onp.int32(new))


@jax.jit
def _deltas(poses: Sim3, pose: Sim3) -> tuple[jax.Array, jax.Array]:
    """``pose^-1 @ T_r`` for every room slot, as parameters and 4x4 matrices."""
    delta = pose.inverse() @ poses
    return delta.wxyz_xyz_logs, delta.as_matrix()


@jax.jit
def _reexpress_objects(sg: SceneGraph, delta: jax.Array, moved_rooms: jax.Array) -> SceneGraph:
    """Apply ``delta[room]`` to the objects (poses, boxes, points) of ``moved_rooms``."""
    ob = sg.objects
    n = sg.rooms.node_mask.shape[0]
    m = ob.mask.shape[0]
    r = jnp.clip(ob.room, 0, n - 1)
    move = ob.mask & moved_rooms[r]
    d = delta[r]  # (M, 8)
    pose = jnp.where(move[:, None], (Sim3(d) @ ob.pose).wxyz_xyz_logs, ob.pose.wxyz_xyz_logs)
    sel = jnp.asarray([[cx, cy, cz] for cx in (0, 1) for cy in (0, 1) for cz in (0, 1)])
    corners = jnp.stack(
        [ob.aabb[:, sel[:, 0], 0], ob.aabb[:, sel[:, 1], 1], ob.aabb[:, sel[:, 2], 2]], axis=-1
    )  # (M, 8, 3)
    moved = Sim3(jnp.repeat(d[:, None, :], 8, axis=1)).apply(corners)
    box = jnp.stack([moved.min(axis=1), moved.max(axis=1)], axis=1)
    aabb = jnp.where(move[:, None, None], box, ob.aabb)
    owner = sg.object_point_owner
    oc = jnp.clip(owner, 0, m - 1)
    row_move = (owner >= 0) & move[oc]
    pts = Sim3(d[oc]).apply(sg.object_points)
    points = jnp.where(row_move[:, None], pts, sg.object_points)
    return jdc.replace(
        sg, objects=jdc.replace(ob, pose=Sim3(pose), aabb=aabb), object_points=points
    )


def compact_points(sg: SceneGraph) -> SceneGraph:
    """Repack both point buffers (eager), dropping stale rows; capacities unchanged."""

    def pack(buf, owner, offsets, counts, live):
        owner_np = onp.asarray(owner)
        off_np, cnt_np = onp.asarray(offsets).copy(), onp.asarray(counts).copy()
        order = [k for k in onp.argsort(off_np, kind="stable") if live[k] and cnt_np[k] > 0]
        rows = []
        cursor = 0
        for k in order:
            rows.append(onp.arange(off_np[k], off_np[k] + cnt_np[k]))
            off_np[k] = cursor
            cursor += cnt_np[k]
        rows_np = onp.concatenate(rows) if rows else onp.zeros(0, onp.int64)
        new_buf = onp.zeros_like(onp.asarray(buf))
        new_owner = onp.full_like(owner_np, -1)
        new_buf[:cursor] = onp.asarray(buf)[rows_np]
        new_owner[:cursor] = owner_np[rows_np]
        off_np[~onp.asarray(live)] = 0
        return (
            _host(new_buf),
            _host(new_owner),
            _host(onp.int32(cursor)),
            _host(off_np.astype(onp.int32)),
        )

    ra, ob = sg.room_attrs, sg.objects
    rbuf, rown, rused, roff = pack(
        sg.room_points, sg.room_point_owner, ra.point_offset, ra.point_count,
        onp.asarray(sg.rooms.node_mask),
    )
    obuf, oown, oused, ooff = pack(
        sg.object_points, sg.object_point_owner, ob.point_offset, ob.point_count,
        onp.asarray(ob.mask),
    )
    return jdc.replace(
        sg,
        room_attrs=jdc.replace(ra, point_offset=roff),
        objects=jdc.replace(ob, point_offset=ooff),
        room_points=rbuf,
        room_point_owner=rown,
        room_points_used=rused,
        object_points=obuf,
        object_point_owner=oown,
        object_points_used=oused,
    )


# --- world-frame views ----------------------------------------------------------------


@jax.jit
def room_object_edges(sg: SceneGraph) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The edges ``E_RO``: ``(room (M,), object (M,), valid (M,))``; jittable.

    The relative pose of edge ``k`` is ``sg.objects.pose[k]``.
    """
    m = sg.objects.mask.shape[-1]
    obj = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), sg.objects.mask.shape)
    return sg.objects.room, obj, sg.objects.mask


@jax.jit
def object_poses_world(sg: SceneGraph) -> Sim3:
    """``T_ri @ T_ri_oi`` for every object slot (identity for dead slots); jittable."""
    ob = sg.objects
    n = sg.rooms.node_mask.shape[0]
    parent = Sim3(sg.rooms.poses.wxyz_xyz_logs[jnp.clip(ob.room, 0, n - 1)])
    world = (parent @ ob.pose).wxyz_xyz_logs
    ident = jnp.asarray([1.0, 0, 0, 0, 0, 0, 0, 0], world.dtype)
    return Sim3(jnp.where(ob.mask[:, None], world, ident))


@jax.jit
def room_points_world(sg: SceneGraph) -> tuple[jax.Array, jax.Array]:
    """Room clouds in the world frame: ``(points (P, 3), room (P,))``; jittable.

    ``room`` is -1 for rows that are free, stale or of a removed room; those points are 0.
    """
    n = sg.rooms.node_mask.shape[0]
    owner = sg.room_point_owner
    live = (owner >= 0) & sg.rooms.node_mask[jnp.clip(owner, 0, n - 1)]
    t = Sim3(sg.rooms.poses.wxyz_xyz_logs[jnp.clip(owner, 0, n - 1)])
    pts = t.apply(sg.room_points)
    return jnp.where(live[:, None], pts, 0.0), jnp.where(live, owner, -1)


@jax.jit
def object_points_world(sg: SceneGraph) -> tuple[jax.Array, jax.Array]:
    """Object clouds in the world frame: ``(points (Q, 3), object (Q,))``; jittable.

    Each point is stored in its object's parent-room frame, so this applies the
    *current* room pose: objects follow their room when room poses change. ``object``
    is -1 (point 0) for free or stale rows and for objects whose room is gone.
    """
    ob = sg.objects
    m = ob.mask.shape[0]
    n = sg.rooms.node_mask.shape[0]
    owner = sg.object_point_owner
    oc = jnp.clip(owner, 0, m - 1)
    room = jnp.clip(ob.room[oc], 0, n - 1)
    live = (owner >= 0) & ob.mask[oc] & sg.rooms.node_mask[room]
    t = Sim3(sg.rooms.poses.wxyz_xyz_logs[room])
    pts = t.apply(sg.object_points)
    return jnp.where(live[:, None], pts, 0.0), jnp.where(live, owner, -1)


def validate_scene_graph(sg: "SceneGraph") -> "SceneGraph":
    """Check a (single) scene graph eagerly; return it unchanged.

    Checks the room graph (:func:`validate_room_graph`), shapes
    and dtypes of every array, finite values, frame ranges, failure codes, point ranges
    inside the written rows with matching owners, live parent rooms, unit object
    quaternions, labels >= -1 and boxes with ``min <= max``.

    Raises
    ------
    LexisgError
        Naming the field and index of the first problem.
    """
    if not isinstance(sg, SceneGraph):
        raise field_error("scene", None, f"expected SceneGraph, got {type(sg).__name__}")
    validate_room_graph(sg.rooms)
    n = rg.node_capacity(sg.rooms)
    live_rooms = onp.asarray(sg.rooms.node_mask)
    ra = sg.room_attrs
    for name in ("frame_start", "frame_end", "failure_reason", "point_offset", "point_count"):
        arr = check_shape(getattr(ra, name), (n,), f"room_attrs.{name}")
        if not onp.issubdtype(arr.dtype, onp.integer):
            raise field_error(f"room_attrs.{name}", None, f"wrong dtype {arr.dtype}")
    check_shape(ra.failed, (n,), "room_attrs.failed")
    fs, fe = onp.asarray(ra.frame_start), onp.asarray(ra.frame_end)
    unknown = (fs == -1) & (fe == -1)
    bad = live_rooms & ~unknown & ~((fs >= 0) & (fs <= fe))
    if bad.any():
        k = int(onp.argmax(bad))
        raise field_error("room_attrs.frame_end", k, f"frame range [{fs[k]}, {fe[k]}) is invalid")
    reason = onp.asarray(ra.failure_reason)
    bad = ~onp.isin(reason, FailureReason.ALL) | (onp.asarray(ra.failed) != (reason != 0))
    if bad.any():
        k = int(onp.argmax(bad))
        raise field_error("room_attrs.failure_reason", k, "unknown code or inconsistent with failed")

    def check_buffer(prefix, slots, buf, owner, used, offsets, counts, live):
        """``prefix``: the buffer field; ``slots``: the field holding offsets/counts."""
        cap = check_shape(buf, (None, 3), prefix).shape[0]
        check_finite(buf, prefix)
        own_field = prefix.replace("_points", "_point_owner")
        own = onp.asarray(check_shape(owner, (cap,), own_field))
        u = int(used)
        if not 0 <= u <= cap:
            raise field_error(f"{prefix}_used", None, f"{u} not in [0, {cap}]")
        off, cnt = onp.asarray(offsets), onp.asarray(counts)
        bad_cnt = cnt < 0
        if bad_cnt.any():
            raise field_error(f"{slots}.point_count", int(onp.argmax(bad_cnt)), "negative")
        for k in onp.flatnonzero(live & (cnt > 0)):
            lo, hi = int(off[k]), int(off[k] + cnt[k])
            if lo < 0 or hi > u:
                raise field_error(
                    f"{slots}.point_offset", int(k), f"rows [{lo}, {hi}) outside written [0, {u})"
                )
            if not (own[lo:hi] == k).all():
                raise field_error(own_field, lo + int(onp.argmax(own[lo:hi] != k)),
                                  f"row not owned by slot {int(k)}")

    check_buffer(
        "room_points", "room_attrs", sg.room_points, sg.room_point_owner, sg.room_points_used,
        ra.point_offset, ra.point_count, live_rooms,
    )
    ob = sg.objects
    m = check_shape(ob.mask, (None,), "objects.mask").shape[0]
    alive = onp.asarray(ob.mask)
    check_shape(ob.room, (m,), "objects.room")
    params = check_shape(ob.pose.wxyz_xyz_logs, (m, 8), "objects.pose")
    check_sim3_params(params, "objects.pose")
    feat = check_shape(ob.feature, (m, None), "objects.feature")
    check_finite(feat, "objects.feature")
    label = onp.asarray(check_shape(ob.label, (m,), "objects.label"))
    aabb = check_finite(check_shape(ob.aabb, (m, 2, 3), "objects.aabb"), "objects.aabb")
    parent = onp.asarray(ob.room)
    orphan = alive & ~((parent >= 0) & (parent < n) & live_rooms[onp.clip(parent, 0, n - 1)])
    if orphan.any():
        k = int(onp.argmax(orphan))
        raise field_error("objects.room", k, f"parent room {parent[k]} is not a live room")
    bad = alive & (label < -1)
    if bad.any():
        raise field_error("objects.label", int(onp.argmax(bad)), "label id below -1")
    bad = alive & (aabb[:, 0] > aabb[:, 1]).any(axis=1)
    if bad.any():
        raise field_error("objects.aabb", int(onp.argmax(bad)), "min > max")
    check_buffer(
        "object_points", "objects", sg.object_points, sg.object_point_owner, sg.object_points_used,
        ob.point_offset, ob.point_count, alive,
    )
    return sg
