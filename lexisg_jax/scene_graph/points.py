"""The scene graph's append-only point buffers: write a room's cloud, check rows, repack."""

from __future__ import annotations

from typing import Any

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import check_finite, check_shape, is_traced
from ..graph import pytree as rg
from .pytree import SceneGraph, _dtype, _host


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
