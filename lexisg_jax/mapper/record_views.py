"""Room and edge records read off the scene graph and the frame store (host, eager).

A :class:`~lexisg_jax.mapper.records.RoomRecord` takes its status, node, frame range,
cloud and objects from the :class:`~lexisg_jax.scene_graph.SceneGraph` and the rest (stream
ids, camera-to-room poses, colours, features, provenance) from its
:class:`~lexisg_jax.mapper.store.RoomFrames`; an
:class:`~lexisg_jax.mapper.records.EdgeRecord` takes its kind, measurement and information
from the scene graph's edge slot and its frame pairs from its
:class:`~lexisg_jax.mapper.store.EdgePairs`.
"""

from __future__ import annotations

from typing import List, Sequence

import numpy as onp

from ..scene_graph import LabelTable, SceneGraph
from .objects import RoomObjects, empty_room_objects
from .records import EdgeRecord, RoomRecord, RoomStatus
from .store import EdgePairs, RoomFrames

__all__ = ["edge_records", "room_objects", "room_records"]


def room_objects(sg: SceneGraph, labels: LabelTable, frames: RoomFrames) -> RoomObjects:
    """A room's objects (room frame) from its object slots in the scene graph."""
    slots = onp.asarray(frames.object_slots, onp.int64)
    ob = sg.objects
    d = int(ob.feature.shape[1])
    if not slots.size:
        return empty_room_objects(d)
    owner = onp.asarray(sg.object_point_owner)
    buf = onp.asarray(sg.object_points, onp.float64)
    pts, which = [], []
    for k, s in enumerate(slots.tolist()):
        rows = buf[owner == s]
        pts.append(rows)
        which.append(onp.full(rows.shape[0], k, onp.int64))
    return RoomObjects(
        poses=onp.asarray(ob.pose.wxyz_xyz_logs, onp.float64)[slots],
        features=onp.asarray(ob.feature, onp.float64)[slots],
        labels=tuple(labels.name_of(int(v)) for v in onp.asarray(ob.label)[slots]),
        aabb=onp.asarray(ob.aabb, onp.float64)[slots],
        extents=onp.asarray(frames.object_extents, onp.float64),
        num_frames=onp.asarray(frames.object_num_frames, onp.int64),
        track_ids=tuple(frames.object_track_ids),
        points=onp.concatenate(pts),
        point_object=onp.concatenate(which),
    )


def _status(sg: SceneGraph, frames: RoomFrames) -> str:
    if frames.merged_into >= 0:
        return RoomStatus.MERGED
    node = frames.node
    if node < 0 or not bool(onp.asarray(sg.rooms.node_mask)[node]):
        return RoomStatus.FAILED  # failed before any live room could hold it
    return RoomStatus.FAILED if bool(onp.asarray(sg.room_attrs.failed)[node]) else RoomStatus.OK


def room_records(sg: SceneGraph, labels: LabelTable, store: Sequence[RoomFrames]) -> List[RoomRecord]:
    """Every room in creation order (live, failed and merged)."""
    ra = sg.room_attrs
    start, end = onp.asarray(ra.frame_start), onp.asarray(ra.frame_end)
    off, cnt = onp.asarray(ra.point_offset), onp.asarray(ra.point_count)
    buf = onp.asarray(sg.room_points)
    mask, area_of = onp.asarray(sg.rooms.node_mask), onp.asarray(ra.area_of)
    out = []
    for f in store:
        status = _status(sg, f)
        segment = tuple(int(v) for v in f.segment)
        points = onp.zeros((0, 3))
        objects = empty_room_objects(int(sg.objects.feature.shape[1]))
        node = -1
        if f.merged_into < 0 and f.node >= 0 and bool(onp.asarray(sg.rooms.node_mask)[f.node]):
            segment = (int(start[f.node]), int(end[f.node]) - 1)
        if status == RoomStatus.OK:
            node = f.node
            total = int(cnt[node] + cnt[mask & (area_of == node)].sum())  # with its open-plan areas' rows
            points = onp.array(buf[off[node]: off[node] + total], onp.float64)
            objects = room_objects(sg, labels, f)
        out.append(RoomRecord(
            id=f.id, frame_ids=f.frame_ids, segment=segment, status=status, reason=f.reason, node=node,
            local_poses=f.local_poses, points=points, colors=f.colors, objects=objects, features=f.features,
            images=f.images, boundary_depth=f.boundary_depth, unregistered=f.unregistered,
            merged_from=f.merged_from, merged_into=f.merged_into, areas=f.areas, closed=f.closed,
            length_cut=f.length_cut))
    return out


def edge_records(sg: SceneGraph, store: Sequence[EdgePairs]) -> List[EdgeRecord]:
    """Every edge ever added, in order; a live one from its scene-graph slot, a superseded
    one with the measurement it had when a merge removed it."""
    e = sg.rooms.edges
    kind, valid = onp.asarray(e.kind), onp.asarray(e.valid)
    measured = onp.asarray(e.measured.wxyz_xyz_logs, onp.float64)
    info = onp.asarray(e.sqrt_info, onp.float64)
    out = []
    for p in store:
        if p.slot >= 0 and valid[p.slot]:
            k, z, s, live = int(kind[p.slot]), measured[p.slot].copy(), info[p.slot].copy(), True
        else:
            k, z, s = p.superseded
            live = False
        out.append(EdgeRecord(p.a, p.b, k, z, s, p.p_ids, p.q_ids, p.T_pq, p.pair_valid, inliers=p.inliers,
                              note=p.note, live=live))
    return out
