"""The eager check of a whole scene graph (shapes, dtypes, values, buffers, parents)."""

from __future__ import annotations


import numpy as onp

from ..errors import field_error
from ..field_checks import check_finite, check_shape, check_sim3_params
from ..graph import validate_room_graph
from ..graph import pytree as rg
from .pytree import FailureReason, SceneGraph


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
    for name in ("frame_start", "frame_end", "failure_reason", "point_offset", "point_count", "area_of"):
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
    area_of = onp.asarray(ra.area_of)
    parent_ok = (area_of >= 0) & (area_of < n) & (area_of != onp.arange(n))
    parent_ok &= live_rooms[onp.clip(area_of, 0, n - 1)] & (onp.asarray(ra.area_of)[onp.clip(area_of, 0, n - 1)] < 0)
    bad = live_rooms & (area_of != -1) & ~parent_ok
    if bad.any():
        k = int(onp.argmax(bad))
        raise field_error("room_attrs.area_of", k, f"{area_of[k]} is not -1 or another live room (not an area)")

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
