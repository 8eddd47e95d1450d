"""Merging two rooms of a scene graph into one, objects and clouds re-expressed (eager)."""

from __future__ import annotations

from typing import Any

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import check_sim3_params
from ..graph import edits as rg_edits
from ..graph import pytree as rg
from ..sim3 import Sim3
from .points import _check_live_room_eager, _check_rows_fit, set_room_points
from .pytree import FailureReason, RoomAttributes, SceneGraph, _dtype, _host
from .rooms import remove_rooms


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
    rooms, new = rg_edits.merge_rooms(sg.rooms, ia, ib, pose)
    sg = remove_rooms(sg, [ia, ib])
    new = int(new)
    attrs = {name: onp.array(getattr(sg.room_attrs, name)) for name in (
        "frame_start", "frame_end", "failed", "failure_reason", "point_offset", "point_count", "area_of")}
    attrs["frame_start"][new] = min(fs) if fs else -1
    attrs["frame_end"][new] = max(fe) if fe else -1
    attrs["failed"][new] = False
    attrs["failure_reason"][new] = FailureReason.NONE
    attrs["point_offset"][new] = 0
    attrs["point_count"][new] = 0
    attrs["area_of"][new] = -1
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
