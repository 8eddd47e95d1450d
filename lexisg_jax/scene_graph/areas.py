"""Open-plan areas in a scene graph: one room node per area of a split room.

A room batch that spans two functional areas joined by a wide opening (a living room
open to its kitchen) is split after reconstruction by
:func:`lexisg_jax.rooms.open_plan.split_open_plan`. In the scene graph each area is a
room node of its own:

* area 0 stays on the room's node; every further area ``a`` gets a new node with the
  room's pose and frame range, ``room_attrs.area_of`` = the room's slot;
* the area's rows of the room cloud (the cloud is ordered by area, so each area is a
  contiguous run of rows) change owner to its node: nothing is copied, and the points
  stay in the shared room frame;
* each object of the room goes to the area of the cloud point nearest its position
  (its pose is room-relative, and the area's frame is the room's, so it does not move);
* a leaf edge (room -> area, identity measurement) joins the area to its room: a leaf
  moves no other node, so optimising the scene graph's rooms leaves the rooms' optimum
  unchanged and the area on its room's pose.

Scores, exports and pictures then see every area as a room (:func:`area_roots` maps an
area node back to its room, for views of the whole room). Removing a room (or merging
it) leaves its area nodes as rooms of their own (``area_of`` -1).
"""

from __future__ import annotations

from typing import Any, List, Sequence, Tuple

import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp
from scipy.spatial import cKDTree

from ..errors import field_error
from ..graph import EdgeKind, add_edge
from ..sim3 import Sim3
from .build import reserve_scene_graph
from .points import _check_live_room_eager
from .pytree import SceneGraph, _dtype, _host
from .rooms import add_room

__all__ = ["area_roots", "join_room_areas", "nearest_area", "split_room_areas"]


def nearest_area(points: onp.ndarray, labels: onp.ndarray, queries: onp.ndarray) -> onp.ndarray:
    """``(Q,)`` area label of the point of ``points`` (``(P, 3)``, labelled) nearest each query."""
    q = onp.asarray(queries, onp.float64).reshape(-1, 3)
    if q.shape[0] == 0 or len(points) == 0:
        return onp.zeros(q.shape[0], onp.int32)
    _, k = cKDTree(onp.asarray(points, onp.float64)).query(q)
    return onp.asarray(labels, onp.int32)[k]


def _check_labels(labels: Any, count: int, field: str) -> onp.ndarray:
    lab = onp.asarray(labels)
    if lab.shape != (count,) or not onp.issubdtype(lab.dtype, onp.integer):
        raise field_error(field, None, f"shape {lab.shape} {lab.dtype}, expected ({count},) integers")
    if count and (lab[0] != 0 or (onp.diff(lab) < 0).any() or (onp.diff(lab) > 1).any()):
        raise field_error(field, None, "must run 0, 1, ... in order (the room cloud ordered by area)")
    return lab.astype(onp.int32)


def split_room_areas(sg: SceneGraph, splits: Sequence[Tuple[int, Any]], sqrt_info: Any
                     ) -> Tuple[SceneGraph, List[List[int]]]:
    """Give each area of each split room a node (see the module doc); eager.

    ``splits``: ``(room slot, labels)`` pairs, ``labels`` ``(count,)`` the area of each
    row of the room's cloud, running ``0, 1, ...`` in order. ``sqrt_info`` ``(7, 7)``: of
    the leaf edges. Returns the scene and, per split, the slots of its areas (area 0
    first: the room's own slot).
    """
    out: List[List[int]] = []
    info = jnp.asarray(onp.asarray(sqrt_info), _dtype(sg))
    ident = Sim3(jnp.asarray([1.0, 0, 0, 0, 0, 0, 0, 0], _dtype(sg)))
    for k, (room, labels) in enumerate(splits):
        room = _check_live_room_eager(sg, room, f"splits[{k}]")
        ra = sg.room_attrs
        if int(ra.area_of[room]) >= 0:
            raise field_error(f"splits[{k}]", None, f"node {room} is an area itself")
        off, cnt = int(ra.point_offset[room]), int(ra.point_count[room])
        lab = _check_labels(labels, cnt, f"splits[{k}].labels")
        n_areas = int(lab[-1]) + 1 if cnt else 1
        if n_areas < 2:
            out.append([room])
            continue
        sg = reserve_scene_graph(sg, rooms=n_areas - 1, edges=n_areas - 1)
        pose = Sim3(jnp.asarray(sg.rooms.poses.wxyz_xyz_logs[room]))
        slots = [room]
        for _ in range(1, n_areas):
            sg, node = add_room(sg, pose, onp.int32(ra.frame_start[room]), onp.int32(ra.frame_end[room]))
            sg = jdc.replace(sg, rooms=add_edge(sg.rooms, room, int(node), ident, info, EdgeKind.TRANSITION))
            slots.append(int(node))
        ra = sg.room_attrs
        offset, count = onp.array(ra.point_offset), onp.array(ra.point_count)
        area_of, owner = onp.array(ra.area_of), onp.array(sg.room_point_owner)
        starts = onp.searchsorted(lab, onp.arange(n_areas + 1))
        for a, node in enumerate(slots):
            offset[node], count[node] = off + starts[a], starts[a + 1] - starts[a]
            owner[off + starts[a]: off + starts[a + 1]] = node
            area_of[node] = -1 if a == 0 else room
        ob = sg.objects
        mine = onp.flatnonzero(onp.asarray(ob.mask) & (onp.asarray(ob.room) == room))
        parent = onp.array(ob.room)
        if mine.size:
            cloud = onp.asarray(sg.room_points)[off: off + cnt]
            where = nearest_area(cloud, lab, onp.asarray(ob.pose.wxyz_xyz_logs)[mine, 4:7])
            parent[mine] = onp.asarray(slots)[where]
        sg = jdc.replace(
            sg, room_attrs=jdc.replace(ra, point_offset=_host(offset), point_count=_host(count),
                                       area_of=_host(area_of)),
            room_point_owner=_host(owner), objects=jdc.replace(ob, room=_host(parent.astype(onp.int32))))
        out.append(slots)
    return sg, out


def area_roots(sg: SceneGraph, slots: Any = None) -> onp.ndarray:
    """The room slot of each node slot in ``slots`` (default: every slot): an area node's
    room, any other node itself; -1 stays -1."""
    area_of = onp.asarray(sg.room_attrs.area_of)
    root = onp.where(area_of >= 0, area_of, onp.arange(area_of.shape[0]))
    if slots is None:
        return root
    s = onp.asarray(slots)
    return onp.where(s >= 0, root[onp.clip(s, 0, root.shape[0] - 1)], -1)


def join_room_areas(sg: SceneGraph) -> SceneGraph:
    """The inverse of :func:`split_room_areas`: every room whole again (eager). Each area
    node's cloud rows and objects return to its room, the area nodes and their leaf edges
    leave the graph; the rooms' own poses, edges and frame ranges are untouched."""
    ra = sg.room_attrs
    area_of = onp.asarray(ra.area_of)
    live = onp.asarray(sg.rooms.node_mask)
    areas = live & (area_of >= 0)
    if not areas.any():
        return sg
    offset, count = onp.array(ra.point_offset), onp.array(ra.point_count)
    for room in onp.unique(area_of[areas]).tolist():
        mine = onp.flatnonzero(areas & (area_of == room))
        count[room] += int(count[mine].sum())  # the areas' rows follow the room's (ordered by area)
        count[mine] = 0
    owner = onp.array(sg.room_point_owner)
    owner = area_roots(sg, owner)
    parent = area_roots(sg, onp.asarray(sg.objects.room)).astype(onp.int32)
    e = sg.rooms.edges
    touch = areas[onp.asarray(e.i)] | areas[onp.asarray(e.j)]
    rooms = jdc.replace(sg.rooms, node_mask=_host(live & ~areas),
                        edges=jdc.replace(e, valid=_host(onp.asarray(e.valid) & ~touch)))
    return jdc.replace(
        sg, rooms=rooms,
        room_attrs=jdc.replace(ra, point_offset=_host(offset), point_count=_host(count),
                               area_of=_host(onp.full_like(area_of, -1))),
        room_point_owner=_host(owner.astype(onp.asarray(sg.room_point_owner).dtype)),
        objects=jdc.replace(sg.objects, room=_host(parent)))
