"""One object per object: fusing the rooms' objects across rooms and revisits.

Each room batch lifts its own objects (:mod:`lexisg_jax.mapper.objects`), and a room
merged by a loop closure lifts the objects of both visits from one reconstruction, so
an object seen from a doorway of the next room, or on two visits, comes out two or
three times. After the final optimisation :func:`fuse_map_objects` fuses them in the
world frame:

1. **Candidates**: two objects with the same label whose world boxes, grown by
   ``fuse_radius``, intersect.
2. **3D overlap**: the fraction of one object's points within ``fuse_radius`` of the
   other's (scipy ``cKDTree``), the larger of the two directions. A pair at or above
   ``fuse_overlap`` is joined (union-find, strongest first), so chains of views fuse
   into one object.
3. **Fused object**: the members' world points, assigned to the room that contains the
   centroid (the live room with the most cloud points within ``4 * fuse_radius`` of it;
   the members' rooms first among ties; this also moves a single object lifted from a
   doorway into the room it stands in), mapped into that room's frame and
   voxel-downsampled again; pose and extents from the principal axes; feature the
   point-weighted mean; frames the sum; track ids the union.

Labels must agree: two different labels stay two objects even where they overlap (a
chair pushed under a table). Everything is numpy on the host.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as onp
from scipy.spatial import cKDTree

from .objects import ObjectConfig, apply_params, ObjectEntry, RoomObjects, pack_objects, voxel_downsample, weighted_feature
from .state import MapResult

__all__ = ["fuse_map_objects", "object_overlap"]


def object_overlap(a: onp.ndarray, b: onp.ndarray, radius: float) -> float:
    """The larger of: the fraction of ``a``'s points within ``radius`` of ``b``'s, and
    the other way round (0 for an empty cloud)."""
    if a.shape[0] == 0 or b.shape[0] == 0:
        return 0.0
    da, _ = cKDTree(b).query(a, distance_upper_bound=radius)
    db, _ = cKDTree(a).query(b, distance_upper_bound=radius)
    return float(max(onp.mean(onp.isfinite(da)), onp.mean(onp.isfinite(db))))


def _find(parent: List[int], x: int) -> int:
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


def fuse_map_objects(result: MapResult, config: ObjectConfig = ObjectConfig()) -> Dict[int, RoomObjects]:
    """Fused objects of every live room (room id -> objects in its room frame).

    Rooms keep their own objects where nothing fuses; see the module docstring."""
    rooms = result.live_rooms()
    items: List[Tuple[int, int]] = [(r.id, k) for r in rooms for k in range(r.objects.count)]
    by_id = {r.id: r for r in rooms}
    world = [result.object_points_world(by_id[rid], k) for rid, k in items]
    labels = [by_id[rid].objects.labels[k] for rid, k in items]
    radius = float(config.fuse_radius)
    lo = onp.asarray([p.min(axis=0) - radius if p.shape[0] else onp.full(3, onp.inf) for p in world]).reshape(-1, 3)
    hi = onp.asarray([p.max(axis=0) + radius if p.shape[0] else onp.full(3, -onp.inf) for p in world]).reshape(-1, 3)
    pairs: List[Tuple[float, int, int]] = []
    for i in range(len(items)):
        for j in range(i + 1, len(items)):
            if labels[i] != labels[j] or (lo[i] > hi[j]).any() or (lo[j] > hi[i]).any():
                continue
            ov = object_overlap(world[i], world[j], radius)
            if ov >= config.fuse_overlap:
                pairs.append((-ov, i, j))
    parent = list(range(len(items)))
    for _, i, j in sorted(pairs):
        ri, rj = _find(parent, i), _find(parent, j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    groups: Dict[int, List[int]] = {}
    for i in range(len(items)):
        groups.setdefault(_find(parent, i), []).append(i)
    trees = {r.id: cKDTree(result.room_points_world(r)) for r in rooms if r.points.shape[0]}
    dim = result.object_feature_dim or next((r.objects.features.shape[1] for r in rooms if r.objects.count), 0)
    out: Dict[int, List[ObjectEntry]] = {r.id: [] for r in rooms}
    for members in groups.values():
        pts = onp.concatenate([world[m] for m in members])
        centroid = pts.mean(axis=0)
        own = [items[m][0] for m in members]
        near = {rid: len(t.query_ball_point(centroid, 4 * radius)) for rid, t in trees.items()}
        target = max(near, key=lambda rid: (near[rid], rid in own, -rid)) if near else own[0]
        if len(members) == 1 and target == own[0]:
            rid, k = items[members[0]]
            obj = by_id[rid].objects
            out[rid].append(ObjectEntry(obj.object_points(k), obj.features[k], obj.labels[k],
                                        int(obj.num_frames[k]), tuple(obj.track_ids[k])))
            continue
        room_pts = apply_params(result.room_pose(by_id[target]), pts, inverse=True)
        cloud, _ = voxel_downsample(room_pts, config.voxel_size)
        objs = [by_id[items[m][0]].objects for m in members]
        ks = [items[m][1] for m in members]
        weights = onp.asarray([world[m].shape[0] for m in members], onp.float64)
        feature = weighted_feature(onp.stack([o.features[k] for o, k in zip(objs, ks)]), weights)
        tracks = tuple(sorted({t for o, k in zip(objs, ks) for t in o.track_ids[k]}))
        out[target].append(ObjectEntry(cloud, feature, labels[members[0]],
                                       int(sum(int(o.num_frames[k]) for o, k in zip(objs, ks))), tracks))
    return {rid: pack_objects(entries, dim) for rid, entries in out.items()}
