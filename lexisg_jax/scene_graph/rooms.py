"""Room updates of a scene graph: add a room, mark it failed, remove rooms (with objects)."""

from __future__ import annotations

from typing import Any

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import check_sim3_params, is_traced
from ..graph import edits as rg_edits
from ..graph import pytree as rg
from ..sim3 import Sim3
from .objects import _drop_objects
from .points import (
    _check_live_room_eager, _check_points_eager, _check_rows_fit, _live_room, try_set_room_points,
)
from .pytree import FailureReason, RoomAttributes, SceneGraph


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
    rooms, idx, ok = rg_edits.try_add_room(sg.rooms, pose)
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
        area_of=ra.area_of.at[slot].set(-1, mode="drop"),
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


def remove_rooms(sg: SceneGraph, indices: Any) -> SceneGraph:
    """Remove rooms, their edges, their clouds and all their objects.

    Eagerly raises LexisgError for an index that is not a live room; under jit such
    indices are ignored (see :func:`lexisg_jax.graph.try_remove_rooms`).
    """
    if not is_traced(sg, indices):
        rg_edits._check_live_indices(sg.rooms, indices, "indices")
    return _remove_rooms(sg, rg.as_int32(indices, at_least_1d=True))


@jax.jit
def _remove_rooms(sg: SceneGraph, idx: jax.Array) -> SceneGraph:
    n = sg.rooms.node_mask.shape[0]
    removed = rg.index_mask(idx, n) & sg.rooms.node_mask
    rooms = rg_edits.try_remove_rooms(sg.rooms, idx)
    ra = sg.room_attrs
    attrs = jdc.replace(
        ra,
        point_count=jnp.where(removed, 0, ra.point_count),
        point_offset=jnp.where(removed, 0, ra.point_offset),
        failed=jnp.where(removed, False, ra.failed),
        failure_reason=jnp.where(removed, FailureReason.NONE, ra.failure_reason),
        area_of=jnp.where(removed | removed[jnp.clip(ra.area_of, 0, n - 1)], -1, ra.area_of),
    )
    owner = sg.room_point_owner
    stale = (owner >= 0) & removed[jnp.clip(owner, 0, n - 1)]
    sg = jdc.replace(
        sg, rooms=rooms, room_attrs=attrs, room_point_owner=jnp.where(stale, -1, owner)
    )
    ob = sg.objects
    drop = ob.mask & removed[jnp.clip(ob.room, 0, n - 1)]
    return _drop_objects(sg, drop)
