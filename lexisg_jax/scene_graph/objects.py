"""Object updates of a scene graph: add objects (one, or a room's at once), remove them."""

from __future__ import annotations

from typing import Any

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import (
    check_finite,
    check_index_array,
    check_shape,
    check_sim3_params,
    is_traced,
)
from ..graph import pytree as rg
from ..sim3 import Sim3
from .build import reserve_scene_graph
from .points import (
    _check_live_room_eager, _check_points_eager, _check_rows_fit, _live_room, _points_and_count,
    _write_points,
)
from .pytree import LabelTable, ObjectNodes, SceneGraph, _dtype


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
    if k == 0:
        return sg, onp.zeros(0, onp.int64)
    # One host-side write for the whole room: an insert per object would copy every
    # buffer (object point rows included) once per object.
    room = _check_live_room_eager(sg, room)
    check_sim3_params(poses, "objects.poses")
    check_finite(feats, "objects.features")
    box = check_finite(aabb, "objects.aabb")
    if (box[:, 0] > box[:, 1]).any():
        raise field_error("objects.aabb", int(onp.argmax((box[:, 0] > box[:, 1]).any(axis=1))), "min > max")
    ob = sg.objects
    free = onp.flatnonzero(~onp.asarray(ob.mask))
    if free.size < k:
        raise field_error("objects.mask", None, "all object slots are full; reserve_scene_graph() first")
    _check_rows_fit(sg, "object_points", pts.shape[0])
    slots = free[:k]
    dtype = _dtype(sg)
    counts = onp.bincount(owner, minlength=k)
    order = onp.argsort(owner, kind="stable")  # each object's rows contiguous, in object order
    used = int(sg.object_points_used)
    buf, own = onp.array(sg.object_points), onp.array(sg.object_point_owner)
    buf[used: used + pts.shape[0]] = pts[order]
    own[used: used + pts.shape[0]] = slots[owner[order]]
    offsets = used + onp.concatenate([[0], onp.cumsum(counts)[:-1]])

    def put(field: Any, values: Any) -> jax.Array:
        a = onp.array(field)
        a[slots] = values
        return rg.to_device(a)

    objects = ObjectNodes(
        room=put(ob.room, room),
        pose=Sim3(put(ob.pose.wxyz_xyz_logs, onp.asarray(poses, dtype))),
        feature=put(ob.feature, onp.asarray(feats, dtype)),
        label=put(ob.label, [labels.id_of(n) for n in names]),
        point_offset=put(ob.point_offset, offsets),
        point_count=put(ob.point_count, counts),
        aabb=put(ob.aabb, onp.asarray(box, dtype)),
        mask=put(ob.mask, True),
    )
    sg = jdc.replace(sg, objects=objects, object_points=rg.to_device(buf), object_point_owner=rg.to_device(own),
                     object_points_used=rg.to_device(onp.asarray(used + pts.shape[0], onp.asarray(sg.object_points_used).dtype)))
    return sg, slots.astype(onp.int64)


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
