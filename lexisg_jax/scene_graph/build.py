"""Building, padding, reserving and stacking scene graphs (eager, host-side)."""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import is_traced
from ..graph import RoomPoseGraph, validate_room_graph
from ..graph import build as rg_build
from ..graph import pytree as rg
from ..sim3 import Sim3
from .pytree import (
    FailureReason, ObjectNodes, RoomAttributes, SceneGraph, _dtype, _empty_objects,
    _empty_room_attrs, _host,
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
    rooms = rg_build.empty_room_graph(room_capacity, edge_capacity, dtype)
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
    rooms = rg_build.pad_graph(sg.rooms, new["room_capacity"], new["edge_capacity"])
    ra = sg.room_attrs
    attrs = RoomAttributes(
        frame_start=_cat(ra.frame_start, dn, -1),
        frame_end=_cat(ra.frame_end, dn, -1),
        failed=_cat(ra.failed, dn, False),
        failure_reason=_cat(ra.failure_reason, dn, FailureReason.NONE),
        point_offset=_cat(ra.point_offset, dn, 0),
        point_count=_cat(ra.point_count, dn, 0),
        area_of=_cat(ra.area_of, dn, -1),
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


def with_object_feature_dim(sg: SceneGraph, feature_dim: int) -> SceneGraph:
    """The scene with its object feature width set to ``feature_dim`` (eager); only while
    it has no live object (the width is fixed by the first objects added)."""
    if onp.asarray(sg.objects.mask).any():
        raise field_error("feature_dim", None, "the scene already has objects")
    if int(feature_dim) < 0:
        raise field_error("feature_dim", None, f"{feature_dim} is negative")
    objects = _empty_objects(sg.objects.mask.shape[0], int(feature_dim), _dtype(sg))
    return jdc.replace(sg, objects=objects)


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
