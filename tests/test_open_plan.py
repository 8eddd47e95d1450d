"""The open-plan split: clouds of known rooms, scale-free, and the mapper hook."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as onp
import pytest

from lexisg_jax import LexisgError
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.graph import EdgeKind
from lexisg_jax.rooms.open_plan import OpenPlanConfig, order_by_area, split_open_plan
from lexisg_jax.scene_graph import (
    add_object, add_room, empty_scene_graph, room_points_world, set_room_points,
    validate_scene_graph,
)
from lexisg_jax.scene_graph.areas import area_roots, join_room_areas, split_room_areas
from lexisg_jax.sim3 import Sim3
from test_mapper_fakes import FakeReconstructor, FakeWorld, run_fake

HEIGHT = 2.6


def _inside(xy, rect, tol=0.0):
    x0, y0, x1, y1 = rect
    return (xy[:, 0] > x0 + tol) & (xy[:, 0] < x1 - tol) & (xy[:, 1] > y0 + tol) & (xy[:, 1] < y1 - tol)


def room_cloud(rects, stubs=(), density=150.0, seed=0):
    """Floor, ceiling and the outline walls of a union of rectangles (z up, metres),
    plus wall segments ``stubs`` ``((x0, y0), (x1, y1))``; returned in a camera-like
    room frame (x, -up, y) with the cameras' poses (level, at 1.5 m, around the middle)."""
    rng = onp.random.default_rng(seed)
    pts = []
    for rect in rects:
        x0, y0, x1, y1 = rect
        n = int(density * (x1 - x0) * (y1 - y0))
        xy = rng.uniform([x0, y0], [x1, y1], size=(n, 2))
        for z in (0.0, HEIGHT):
            pts.append(onp.c_[xy, onp.full(n, z)])
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
        segs = list(zip(corners[:-1], corners[1:]))
        for a, b in segs:
            a, b = onp.asarray(a), onp.asarray(b)
            m = int(density * onp.linalg.norm(b - a) * HEIGHT / 2)
            u = rng.uniform(size=(m, 1))
            xy = a + u * (b - a)
            keep = ~onp.any([_inside(xy, r, 0.05) for r in rects if r is not rect], axis=0) if len(rects) > 1 else \
                onp.ones(m, bool)
            pts.append(onp.c_[xy[keep], rng.uniform(0, HEIGHT, keep.sum())])
    for a, b in stubs:
        a, b = onp.asarray(a), onp.asarray(b)
        m = int(density * onp.linalg.norm(b - a) * HEIGHT / 2)
        pts.append(onp.c_[a + rng.uniform(size=(m, 1)) * (b - a), rng.uniform(0, HEIGHT, m)])
    world = onp.concatenate(pts)
    lo = onp.min([r[:2] for r in rects], axis=0)
    hi = onp.max([r[2:] for r in rects], axis=0)
    cams = onp.c_[rng.uniform(lo + 0.5, hi - 0.5, size=(20, 2)), onp.full(20, 1.5)]
    frame = onp.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # world (x, y, z up) -> room (x, -z, y)
    poses = onp.zeros((20, 8))
    poses[:, 0] = 1.0  # level cameras looking along +z (north), OpenCV axes
    poses[:, 4:7] = cams @ frame.T
    return world @ frame.T, poses


OPEN = ([(0.0, 0.0, 5.5, 4.5), (5.5, 0.0, 9.0, 3.6)], [((5.5, 0.0), (5.5, 0.3)), ((5.5, 3.3), (5.5, 3.6))])


def test_open_plan_pair_is_split_at_the_shared_wall():
    pts, poses = room_cloud(*OPEN)
    out = split_open_plan(pts, poses)
    assert out.areas == 2, out.reason
    assert out.extent > 3.0 and 1.0 < out.width < 2.0
    x = pts[:, 0]
    assert onp.unique(out.labels).tolist() == [0, 1]
    side = out.labels[x < 5.0]
    assert (side == side[0]).mean() > 0.97  # the living room's points: one area
    other = out.labels[x > 6.0]
    assert (other != side[0]).mean() > 0.97  # the kitchen's: the other
    axis, offset = out.cut
    cut_x = offset / axis[0]  # the cut plane crosses the long (x) axis here
    assert abs(abs(axis[0]) - 1.0) < 0.05 and 4.8 < abs(cut_x) < 6.2


def test_split_is_scale_free():
    pts, poses = room_cloud(*OPEN)
    a = split_open_plan(pts, poses)
    small = poses.copy()
    small[:, 4:7] *= 0.3
    b = split_open_plan(pts * 0.3, small)
    assert b.areas == 2 and (a.labels == b.labels).mean() > 0.99
    assert b.extent == pytest.approx(a.extent, rel=0.05)


@pytest.mark.parametrize("rects", [
    [(0.0, 0.0, 6.5, 5.5)],  # the largest single room of the generator
    [(0.0, 0.0, 14.0, 1.4)],  # a corridor: long but narrow
    [(0.0, 0.0, 5.5, 4.5), (5.5, 1.8, 8.5, 2.7)],  # floor seen through a 0.9 m door, 3 m deep
], ids=["big_room", "corridor", "through_door"])
def test_single_rooms_are_left_whole(rects):
    pts, poses = room_cloud(rects)
    out = split_open_plan(pts, poses)
    assert out.areas == 1 and not out.labels.any(), out.reason


def test_inputs_are_validated():
    with pytest.raises(LexisgError, match="points"):
        split_open_plan(onp.zeros((10, 2)), onp.zeros((1, 8)))
    with pytest.raises(LexisgError, match="camera_poses"):
        split_open_plan(onp.zeros((10, 3)), onp.zeros((1, 7)))
    with pytest.raises(LexisgError, match="band"):
        OpenPlanConfig(band=(0.7, 0.3))
    assert split_open_plan(onp.zeros((10, 3)), onp.zeros((1, 8))).areas == 1  # too few points


def test_order_by_area_keeps_the_cloud_and_orders_it():
    pts, poses = room_cloud(*OPEN)
    cols = onp.random.default_rng(1).uniform(size=pts.shape)
    out, out_cols, areas = order_by_area(pts, cols, poses)
    assert areas is not None and (onp.diff(areas) >= 0).all() and set(areas.tolist()) == {0, 1}
    order = onp.lexsort(pts.T)
    back = onp.lexsort(out.T)
    assert onp.array_equal(out[back], pts[order]) and onp.array_equal(out_cols[back], cols[order])
    whole, _ = room_cloud([(0.0, 0.0, 6.5, 5.5)])
    same, _, none = order_by_area(whole, whole, poses)
    assert none is None and same is whole


def _scene_with_room(n=60, pose=(0.9, 0.1, 0.3, -0.3, 1.0, 2.0, 0.5, 0.2)):
    sg = empty_scene_graph(feature_dim=2, room_capacity=2, edge_capacity=2)
    q = onp.asarray(pose, onp.float64)
    q[:4] /= onp.linalg.norm(q[:4])
    sg, other = add_room(sg, Sim3(jnp.asarray(onp.r_[1.0, 0, 0, 0, 0, 0, 0, 0])), onp.int32(0), onp.int32(5))
    sg, room = add_room(sg, Sim3(jnp.asarray(q)), onp.int32(5), onp.int32(20))
    x = onp.linspace(0.0, 6.0, n)
    pts = onp.c_[x, onp.sin(x), onp.cos(x)]
    sg = set_room_points(sg, room, pts)
    for centre in ((1.0, 0.0, 0.0), (5.0, 0.0, 0.0)):
        sg, _ = add_object(sg, room, Sim3(jnp.asarray(onp.r_[1.0, 0, 0, 0, centre, 0.0])), onp.ones(2))
    return sg, int(room), pts


def test_split_room_areas_gives_each_area_a_node_on_its_room_pose():
    sg, room, pts = _scene_with_room()
    labels = (pts[:, 0] > 3.0).astype(onp.int32)
    before_pts, before_owner = (onp.asarray(a) for a in room_points_world(sg))
    out, (slots,) = split_room_areas(sg, [(room, labels)], onp.eye(7) * 10.0)
    validate_scene_graph(out)
    assert slots[0] == room and len(slots) == 2
    area = slots[1]
    ra = out.room_attrs
    assert int(ra.area_of[area]) == room and int(ra.area_of[room]) == -1
    assert onp.array_equal(onp.asarray(out.rooms.poses.wxyz_xyz_logs)[area],
                           onp.asarray(out.rooms.poses.wxyz_xyz_logs)[room])
    assert (int(ra.frame_start[area]), int(ra.frame_end[area])) == (5, 20)
    assert (int(ra.point_count[room]), int(ra.point_count[area])) == (int((labels == 0).sum()), int(labels.sum()))
    wp, owner = (onp.asarray(a) for a in room_points_world(out))
    assert onp.array_equal(wp, before_pts)  # no point moved or was copied
    assert onp.array_equal(owner == area, (before_owner == room) & (onp.r_[labels, onp.zeros(wp.shape[0] - labels.size)] == 1))
    assert onp.array_equal(area_roots(out, owner), before_owner)
    parents = onp.asarray(out.objects.room)[onp.asarray(out.objects.mask)]
    assert parents.tolist() == [room, area]  # each object goes to the area around it
    e = onp.flatnonzero(onp.asarray(out.rooms.edges.valid))[-1]
    ed = out.rooms.edges
    assert (int(ed.i[e]), int(ed.j[e]), int(ed.kind[e])) == (room, area, EdgeKind.TRANSITION)
    assert onp.allclose(onp.asarray(ed.measured.wxyz_xyz_logs)[e], [1, 0, 0, 0, 0, 0, 0, 0])
    # Joined again: the room whole, the area node and its leaf edge gone.
    back = validate_scene_graph(join_room_areas(out))
    assert int(onp.asarray(back.rooms.node_mask).sum()) == int(onp.asarray(sg.rooms.node_mask).sum())
    assert int(back.room_attrs.point_count[room]) == int(sg.room_attrs.point_count[room])
    bp, bo = (onp.asarray(a) for a in room_points_world(back))
    assert onp.array_equal(bp, before_pts) and onp.array_equal(bo, before_owner)
    assert onp.asarray(back.objects.room)[onp.asarray(back.objects.mask)].tolist() == [room, room]
    assert int(onp.asarray(back.rooms.edges.valid).sum()) == int(onp.asarray(sg.rooms.edges.valid).sum())


def test_split_room_areas_checks_its_labels():
    sg, room, pts = _scene_with_room()
    with pytest.raises(LexisgError, match=r"^splits\[0\].labels"):
        split_room_areas(sg, [(room, (pts[:, 0] < 3.0).astype(onp.int32))], onp.eye(7))  # 1 then 0
    with pytest.raises(LexisgError, match=r"^splits\[0\].labels"):
        split_room_areas(sg, [(room, onp.zeros(3, onp.int32))], onp.eye(7))
    with pytest.raises(LexisgError, match=r"^splits\[0\]"):
        split_room_areas(sg, [(7, onp.zeros(pts.shape[0], onp.int32))], onp.eye(7))
    same, (slots,) = split_room_areas(sg, [(room, onp.zeros(pts.shape[0], onp.int32))], onp.eye(7))
    assert slots == [room] and same is sg


class OpenPlanReconstructor(FakeReconstructor):
    """The fake's reconstruction, with the cloud of an open-plan pair for the room
    that holds frame ``open_frame`` (other rooms keep the fake's single wall)."""

    def __init__(self, world, open_frame):
        super().__init__(world)
        self.open_frame = open_frame
        self.cloud, _ = room_cloud(*OPEN, density=60.0)

    def reconstruct(self, images, frame_ids):
        rec = super().reconstruct(images, frame_ids)
        if self.open_frame not in onp.asarray(frame_ids).tolist():
            return rec
        n = self.cloud.shape[0]
        return dataclasses.replace(rec, points=jnp.asarray(self.cloud), point_colors=jnp.full((n, 3), 0.5),
                                   point_frame=jnp.zeros(n, jnp.int32), point_confidence=jnp.ones(n))


@pytest.mark.slow  # a streaming run, ~15-40 s on a shared 2-core VM
def test_mapper_marks_the_areas_of_an_open_plan_room():
    world = FakeWorld(visits=(0, 1, 2), frames_per_room=40)
    rec = OpenPlanReconstructor(world, open_frame=60)
    cfg = MapperConfig(min_room_length=10, persistence=3, lift_objects=False, open_plan_split=True)
    res = run_fake(world, rec, cfg, segmenter=False)
    live = res.live_rooms()
    split = [r for r in live if r.areas is not None]
    assert len(split) == 1 and 60 in split[0].frame_ids.tolist()
    assert split[0].areas.shape == (split[0].points.shape[0],) and set(onp.unique(split[0].areas)) == {0, 1}
    assert all(r.areas is None for r in live if r is not split[0])
    assert (onp.diff(split[0].areas) >= 0).all()  # the cloud is ordered by area
    sg = res.scene_graph
    area_nodes = onp.flatnonzero(onp.asarray(sg.room_attrs.area_of) == split[0].node)
    assert area_nodes.size == 1 and int(sg.room_attrs.point_count[area_nodes[0]]) == int(split[0].areas.sum())
