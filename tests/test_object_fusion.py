"""One object per object: fusion across rooms, label agreement, room by centroid."""

from __future__ import annotations

import numpy as onp
from jax import numpy as jnp
from scipy.spatial.transform import Rotation

from lexisg_jax.graph import add_room, empty_room_graph
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.object_fusion import fuse_map_objects, object_overlap
from lexisg_jax.mapper.objects import ObjectConfig, ObjectEntry, apply_params, pack_objects
from lexisg_jax.mapper.state import MapResult, RoomRecord
from lexisg_jax.sim3 import Sim3

RNG = onp.random.default_rng(3)


def _box(lo, hi, n=400):
    """Points on the surface of an axis-aligned box (world frame)."""
    lo, hi = onp.asarray(lo, float), onp.asarray(hi, float)
    p = RNG.uniform(lo, hi, (n, 3))
    axis = RNG.integers(0, 3, n)
    side = RNG.integers(0, 2, n)
    p[onp.arange(n), axis] = onp.where(side == 1, hi[axis], lo[axis])
    return p


def _pose(rotvec, t, log_s):
    q = Rotation.from_rotvec(rotvec).as_quat()[[3, 0, 1, 2]]
    return onp.r_[q, t, log_s]


def _map(rooms):
    """A MapResult of live rooms ``[(pose (8,), room cloud world, [(label, world points, track)])]``."""
    records, poses = [], []
    for k, (pose, cloud, objs) in enumerate(rooms):
        entries = [ObjectEntry(apply_params(pose, pts, inverse=True), onp.eye(4)[k % 4], label, 5, (track,))
                   for label, pts, track in objs]
        records.append(RoomRecord(id=k, frame_ids=onp.arange(3), segment=(0, 2), node=k,
                                  local_poses=onp.tile(_pose([0, 0, 0], [0, 0, 0], 0.0), (3, 1)),
                                  points=apply_params(pose, cloud, inverse=True), colors=onp.zeros((len(cloud), 3)),
                                  objects=pack_objects(entries, 4)))
        poses.append(pose)
    graph = empty_room_graph(8, 8)
    for pose in poses:
        graph, _ = add_room(graph, Sim3(jnp.asarray(pose)))
    return MapResult.from_records(MapperConfig(), graph, records)


def _two_rooms():
    room_a = RNG.uniform([0, 0, 0], [4, 4, 2.5], (3000, 3))
    room_b = RNG.uniform([4, 0, 0], [8, 4, 2.5], (3000, 3))
    chair = _box([4.3, 1.0, 0.0], [4.8, 1.5, 0.9])  # stands in room B, seen from both rooms
    seen_from_a = chair[:250] + RNG.normal(0, 0.01, (250, 3))
    seen_from_b = chair[150:] + RNG.normal(0, 0.01, (250, 3))
    table = _box([1.0, 1.0, 0.0], [2.0, 2.0, 0.75])
    sofa_under = _box([1.0, 1.0, 0.0], [2.0, 2.0, 0.7])  # overlaps the table: another label
    chair2 = _box([6.0, 3.0, 0.0], [6.5, 3.5, 0.9])
    chair3 = _box([6.7, 3.0, 0.0], [7.2, 3.5, 0.9])  # next to chair2, 0.2 m apart
    a = (_pose([0, 0, 0], [0, 0, 0], 0.0), room_a,
         [("chair", seen_from_a, 1), ("table", table, 2), ("sofa", sofa_under, 3)])
    b = (_pose([0.1, -0.2, 0.7], [3.0, -1.0, 0.5], onp.log(1.7)), room_b,
         [("chair", seen_from_b, 11), ("chair", chair2, 12), ("chair", chair3, 13)])
    return _map([a, b]), chair


def test_an_object_seen_from_two_rooms_becomes_one_in_the_room_holding_it():
    result, chair = _two_rooms()
    assert sum(r.objects.count for r in result.live_rooms()) == 6
    fused = fuse_map_objects(result, ObjectConfig())
    assert sum(o.count for o in fused.values()) == 5
    assert fused[0].labels == ("table", "sofa")  # different labels never fuse
    assert sorted(fused[1].labels) == ["chair", "chair", "chair"]
    k = [t for t in fused[1].track_ids].index((1, 11))  # the fused chair carries both tracks
    pts = apply_params(result.room_pose(result.rooms[1]), fused[1].object_points(k))
    # Its points cover the whole chair, in room B's frame (mapped back to the world).
    assert object_overlap(chair, pts, 0.05) > 0.95
    assert onp.allclose(pts.mean(axis=0), chair.mean(axis=0), atol=0.05)
    assert fused[1].num_frames[k] == 10
    # The pose is the centroid in the room frame, scale 1.
    room_centroid = apply_params(result.room_pose(result.rooms[1]), fused[1].poses[k, 4:7][None])[0]
    assert onp.allclose(room_centroid, pts.mean(axis=0), atol=1e-9) and fused[1].poses[k, 7] == 0.0


def test_nothing_fuses_below_the_overlap_threshold_or_with_fusion_radius_tiny():
    result, _ = _two_rooms()
    fused = fuse_map_objects(result, ObjectConfig(fuse_radius=1e-4))
    assert sum(o.count for o in fused.values()) == 6
    fused = fuse_map_objects(result, ObjectConfig(fuse_overlap=1.0))
    assert sum(o.count for o in fused.values()) == 6


def test_a_lone_object_lifted_through_a_doorway_moves_to_its_room():
    room_a = RNG.uniform([0, 0, 0], [4, 4, 2.5], (3000, 3))
    room_b = RNG.uniform([4, 0, 0], [8, 4, 2.5], (3000, 3))
    lamp = _box([6.0, 2.0, 0.0], [6.3, 2.3, 1.6])
    result = _map([(_pose([0, 0, 0], [0, 0, 0], 0.0), room_a, [("lamp", lamp, 1)]),
                   (_pose([0, 0, 0.3], [1.0, 0.0, 0.0], 0.2), room_b, [])])
    fused = fuse_map_objects(result, ObjectConfig())
    assert fused[0].count == 0 and fused[1].labels == ("lamp",)
    back = apply_params(result.room_pose(result.rooms[1]), fused[1].object_points(0))
    assert onp.allclose(back.mean(axis=0), lamp.mean(axis=0), atol=0.03)


def test_object_overlap_is_the_larger_direction():
    a = _box([0, 0, 0], [1, 1, 1])
    assert object_overlap(a, a[:100], 1e-9) == 1.0  # all of the small one lies on the big one
    assert object_overlap(a, a + 5.0, 0.1) == 0.0
    assert object_overlap(a, onp.zeros((0, 3)), 0.1) == 0.0
