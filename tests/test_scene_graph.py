"""Scene graph pytrees: rooms, objects, point buffers, world views, validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lexisg_jax import graph as rg
from lexisg_jax.errors import LexisgError
from lexisg_jax.scene_graph import (
    FailureReason,
    LabelTable,
    SceneGraph,
    add_object,
    add_room_objects,
    add_room,
    compact_points,
    empty_scene_graph,
    merge_rooms,
    num_objects,
    object_points_world,
    object_poses_world,
    remove_objects,
    remove_rooms,
    reserve_scene_graph,
    room_object_edges,
    room_points_world,
    scene_graph_from_rooms,
    set_room_failure,
    set_room_points,
    stack_scene_graphs,
    try_add_object,
    try_add_room,
    unstack_scene_graphs,
    validate_scene_graph,
)
from lexisg_jax.sim3 import Sim3

D = 4


def _sim3(seed, scale=True):
    rng = np.random.default_rng(seed)
    q = Rotation.random(random_state=rng).as_quat()
    ls = rng.uniform(-0.5, 0.5) if scale else 0.0
    return np.concatenate([q[3:], q[:3], rng.normal(size=3), [ls]])


def _apply(params, pts):
    """numpy s R p + t for wxyz_xyz_logs params (independent of Sim3.apply)."""
    rot = Rotation.from_quat(np.r_[params[1:4], params[0]]).as_matrix()
    return np.exp(params[7]) * pts @ rot.T + params[4:7]


def _scene():
    rng = np.random.default_rng(0)
    labels = LabelTable()
    sg = empty_scene_graph(D, room_capacity=4, object_capacity=4, room_point_capacity=64,
                           object_point_capacity=64)
    sg, r0 = add_room(sg, Sim3(jnp.asarray(_sim3(1))), 0, 30, rng.normal(size=(10, 3)))
    sg, r1 = add_room(sg, Sim3(jnp.asarray(_sim3(2))), 28, 60)
    sg = set_room_points(sg, r1, rng.normal(size=(6, 3)))
    pts_a = rng.normal(size=(5, 3))
    sg, o0 = add_object(sg, r0, Sim3(jnp.asarray(_sim3(3, False))), rng.normal(size=D),
                        labels.id_of("chair"), pts_a)
    sg, o1 = add_object(sg, r1, Sim3(jnp.asarray(_sim3(4, False))), rng.normal(size=D),
                        labels.id_of("table"), rng.normal(size=(3, 3)))
    sg, o2 = add_object(sg, r0, Sim3(jnp.asarray(_sim3(5, False))), rng.normal(size=D),
                        labels.id_of("chair"))
    return sg, labels, pts_a


def test_build_scene_and_attributes():
    sg, labels, pts_a = _scene()
    validate_scene_graph(sg)
    assert int(rg.num_rooms(sg.rooms)) == 2 and int(num_objects(sg)) == 3
    assert labels.names == ("chair", "table") and labels.name_of(int(sg.objects.label[1])) == "table"
    np.testing.assert_array_equal(np.asarray(sg.room_attrs.frame_start[:2]), [0, 28])
    np.testing.assert_array_equal(np.asarray(sg.room_attrs.point_count[:2]), [10, 6])
    np.testing.assert_array_equal(np.asarray(sg.room_attrs.point_offset[:2]), [0, 10])
    assert int(sg.room_points_used) == 16 and int(sg.object_points_used) == 8
    # Default box: the points' box; with no points, the degenerate box at the origin.
    np.testing.assert_allclose(np.asarray(sg.objects.aabb[0]), [pts_a.min(0), pts_a.max(0)])
    t2 = np.asarray(sg.objects.pose.translation()[2])
    np.testing.assert_allclose(np.asarray(sg.objects.aabb[2]), [t2, t2])
    rooms, objs, valid = room_object_edges(sg)
    np.testing.assert_array_equal(np.asarray(rooms)[np.asarray(valid)], [0, 1, 0])
    np.testing.assert_array_equal(np.asarray(objs)[np.asarray(valid)], [0, 1, 2])


def test_objects_follow_their_room():
    sg, _, pts_a = _scene()
    pts, owner = object_points_world(sg)
    pts, owner = np.asarray(pts), np.asarray(owner)
    p0 = np.asarray(sg.rooms.poses.wxyz_xyz_logs[0])
    np.testing.assert_allclose(pts[owner == 0], _apply(p0, pts_a), atol=1e-12)
    assert (owner == -1).sum() == 64 - 8 and np.all(pts[owner == -1] == 0)
    # Move room 0: its object points and poses move with it, room 1's do not.
    new_pose = _sim3(99)
    moved = jdc.replace(
        sg, rooms=jdc.replace(sg.rooms, poses=Sim3(sg.rooms.poses.wxyz_xyz_logs.at[0].set(new_pose)))
    )
    pts2, owner2 = jax.jit(object_points_world)(moved)
    pts2 = np.asarray(pts2)
    np.testing.assert_allclose(pts2[owner == 0], _apply(new_pose, pts_a), atol=1e-12)
    np.testing.assert_allclose(pts2[owner == 1], pts[owner == 1], atol=1e-15)
    world = np.asarray(object_poses_world(moved).as_matrix())
    expect = np.asarray((Sim3(jnp.asarray(new_pose)) @ Sim3(sg.objects.pose.wxyz_xyz_logs[0])).as_matrix())
    np.testing.assert_allclose(world[0], expect, atol=1e-12)
    rpts, rown = room_points_world(moved)
    np.testing.assert_allclose(
        np.asarray(rpts)[np.asarray(rown) == 0],
        _apply(new_pose, np.asarray(sg.room_points[:10])), atol=1e-12,
    )


def test_remove_rooms_drops_their_objects_and_points():
    sg, _, _ = _scene()
    r = remove_rooms(sg, [0])
    validate_scene_graph(r)
    np.testing.assert_array_equal(np.asarray(r.objects.mask[:3]), [False, True, False])
    _, owner = object_points_world(r)
    assert set(np.unique(np.asarray(owner))) == {-1, 1}
    _, rown = room_points_world(r)
    assert set(np.unique(np.asarray(rown))) == {-1, 1}
    assert int(r.rooms.anchor) == 1
    with pytest.raises(LexisgError, match=r"^indices\[0\]: node 0 is not a live node"):
        remove_rooms(r, [0])
    # jit: same result, bad indices ignored.
    rj = jax.jit(remove_rooms)(sg, jnp.array([0, 7]))
    np.testing.assert_array_equal(np.asarray(rj.objects.mask), np.asarray(r.objects.mask))
    ro = remove_objects(sg, [1])
    assert int(num_objects(ro)) == 2 and int(ro.objects.point_count[1]) == 0
    with pytest.raises(LexisgError, match=r"^indices\[0\]: object 3 is not a live object"):
        remove_objects(sg, [3])


def test_set_room_points_replaces_and_compact_repacks():
    sg, _, _ = _scene()
    new = np.arange(12.0).reshape(4, 3)
    sg2 = set_room_points(sg, 0, new)
    assert int(sg2.room_points_used) == 20 and int(sg2.room_attrs.point_offset[0]) == 16
    rpts, rown = room_points_world(sg2)
    assert int((np.asarray(rown) == 0).sum()) == 4
    c = compact_points(remove_objects(sg2, [0]))
    validate_scene_graph(c)
    assert int(c.room_points_used) == 10 and int(c.object_points_used) == 3
    # Same world points after compaction (as multisets per owner).
    for f in (room_points_world, object_points_world):
        a_pts, a_own = f(remove_objects(sg2, [0]))
        b_pts, b_own = f(c)
        for k in set(np.asarray(a_own).tolist()) - {-1}:
            x = np.sort(np.asarray(a_pts)[np.asarray(a_own) == k], axis=0)
            y = np.sort(np.asarray(b_pts)[np.asarray(b_own) == k], axis=0)
            np.testing.assert_allclose(x, y, atol=1e-15)


def test_merge_rooms_reparents_objects():
    sg, _, _ = _scene()
    before_pts, before_own = object_points_world(sg)
    before_poses = np.asarray(object_poses_world(sg).as_matrix())
    before_room, _ = room_points_world(sg)
    merged_pose = Sim3(jnp.asarray(_sim3(7)))
    m, k = merge_rooms(sg, 0, 1, merged_pose)
    validate_scene_graph(m)
    assert int(k) == 0 and int(rg.num_rooms(m.rooms)) == 1
    np.testing.assert_array_equal(np.asarray(m.objects.room[:3]), [0, 0, 0])
    assert int(num_objects(m)) == 3
    np.testing.assert_array_equal(np.asarray(m.room_attrs.frame_start[0]), 0)
    np.testing.assert_array_equal(np.asarray(m.room_attrs.frame_end[0]), 60)
    # World geometry is unchanged by the merge (only the frames changed).
    after_pts, after_own = object_points_world(m)
    np.testing.assert_array_equal(np.asarray(after_own), np.asarray(before_own))
    np.testing.assert_allclose(np.asarray(after_pts), np.asarray(before_pts), atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(object_poses_world(m).as_matrix())[:3], before_poses[:3], atol=1e-12
    )
    after_room, rown = room_points_world(m)
    assert int(m.room_attrs.point_count[0]) == 16
    np.testing.assert_allclose(
        np.sort(np.asarray(after_room)[np.asarray(rown) == 0], axis=0),
        np.sort(np.asarray(before_room)[:16], axis=0), atol=1e-12,
    )
    with pytest.raises(LexisgError, match="itself"):
        merge_rooms(sg, 1, 1, merged_pose)


def test_failure_flags():
    sg, _, _ = _scene()
    sg = set_room_failure(sg, 1, FailureReason.NO_TRANSITION_EDGE)
    assert bool(sg.room_attrs.failed[1]) and int(sg.room_attrs.failure_reason[1]) == 2
    validate_scene_graph(sg)
    sg = set_room_failure(sg, 1, FailureReason.NONE)
    assert not bool(sg.room_attrs.failed[1])
    with pytest.raises(LexisgError, match="unknown failure reason 9"):
        set_room_failure(sg, 1, 9)
    with pytest.raises(LexisgError, match="^room: room 3 is not a live room"):
        set_room_failure(sg, 3, 1)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(room=3), r"^room: room 3 is not a live room"),
        (dict(feature=np.ones(D + 1)), r"^feature: wrong shape"),
        (dict(feature=np.r_[np.ones(D - 1), np.nan]), r"^feature\[3\]: not finite"),
        (dict(points=np.ones((2, 2))), r"^points: wrong shape"),
        (dict(points=np.array([[0.0, np.inf, 0]])), r"^points\[0, 1\]: not finite"),
        (dict(aabb=np.array([[1.0, 0, 0], [0, 1, 1]])), r"^aabb\[0\]: min > max"),
        (dict(label=-2), r"^label: expected an integer id >= -1"),
        (dict(pose=Sim3(jnp.array([0.5, 0, 0, 0, 0, 0, 0, 0]))), r"^pose\[0\]: quaternion not unit"),
        (dict(points=np.zeros((70, 3))), r"^object_points: 70 more rows do not fit"),
    ],
)
def test_add_object_rejects(kwargs, pattern):
    sg, _, _ = _scene()
    args = dict(room=0, pose=Sim3.identity(), feature=np.zeros(D), label=0)
    args.update(kwargs)
    with pytest.raises(LexisgError, match=pattern):
        add_object(sg, **args)


def test_add_room_rejects_and_capacity():
    sg, _, _ = _scene()
    with pytest.raises(LexisgError, match=r"^frame_end: frame range \[5, 2\)"):
        add_room(sg, Sim3.identity(), 5, 2)
    with pytest.raises(LexisgError, match=r"^pose\[0\]: not finite|^pose\[0, 4\]: not finite"):
        add_room(sg, Sim3(jnp.array([1.0, 0, 0, 0, np.nan, 0, 0, 0])))
    with pytest.raises(LexisgError, match="room_points: 100 more rows"):
        add_room(sg, Sim3.identity(), points=np.zeros((100, 3)))
    sg, _ = add_room(sg, Sim3.identity())
    sg, _ = add_room(sg, Sim3.identity())
    with pytest.raises(LexisgError, match="all room slots are full"):
        add_room(sg, Sim3.identity())
    _, idx, ok = jax.jit(try_add_room)(sg, Sim3.identity())
    assert int(idx) == -1 and not bool(ok)
    big = reserve_scene_graph(sg, rooms=1, objects=5, room_points=100)
    assert big.rooms.node_mask.shape == (8,) and big.objects.mask.shape == (8,)
    assert big.room_points.shape == (128, 3) and big.object_points.shape == (64, 3)
    validate_scene_graph(big)
    big, idx = add_room(big, Sim3.identity(), points=np.zeros((100, 3)))
    assert int(idx) == 4


def test_jit_stream_of_objects_does_not_recompile():
    sg, _, _ = _scene()
    sg = reserve_scene_graph(sg, objects=10, object_points=40)
    step = jax.jit(lambda s, p, c: try_add_object(s, 1, Sim3.identity(), jnp.zeros(D), 0, p, c)[0])
    rng = np.random.default_rng(1)
    for k in range(1, 6):
        pts = np.zeros((8, 3))
        pts[:k] = rng.normal(size=(k, 3))
        sg = step(sg, pts, k)  # padded to 8 rows, count k
    assert step._cache_size() == 1
    assert int(num_objects(sg)) == 8 and int(sg.object_points_used) == 8 + 15
    validate_scene_graph(sg)
    np.testing.assert_array_equal(np.asarray(sg.objects.point_count[3:8]), [1, 2, 3, 4, 5])
    # Overflow under jit (23 + 50 > 64 rows): status, not an exception, nothing written.
    _, idx, ok = jax.jit(try_add_object)(sg, 1, Sim3.identity(), jnp.zeros(D), 0, jnp.zeros((50, 3)))
    assert not bool(ok) and int(idx) == -1


def test_stack_and_unstack_scenes():
    a, _, _ = _scene()
    b = empty_scene_graph(D)
    s = stack_scene_graphs([a, b])
    assert s.objects.mask.shape == (2, 8) and s.room_points.shape == (2, 1024, 3)
    pts, own = jax.vmap(object_points_world)(s)
    assert pts.shape == (2, 1024, 3)
    assert int((np.asarray(own[0]) >= 0).sum()) == 8 and int((np.asarray(own[1]) >= 0).sum()) == 0
    a2, b2 = unstack_scene_graphs(s)
    validate_scene_graph(a2)
    np.testing.assert_array_equal(np.asarray(a2.objects.label[:4]), np.asarray(a.objects.label))
    with pytest.raises(LexisgError, match="feature dimensions differ"):
        stack_scene_graphs([a, empty_scene_graph(D + 1)])


def test_validate_scene_graph_catches_problems():
    sg, _, _ = _scene()
    bad = jdc.replace(sg, objects=jdc.replace(sg.objects, room=sg.objects.room.at[0].set(3)))
    with pytest.raises(LexisgError, match=r"^objects.room\[0\]: parent room 3 is not a live room"):
        validate_scene_graph(bad)
    bad = jdc.replace(sg, object_points=sg.object_points.at[2, 1].set(jnp.nan))
    with pytest.raises(LexisgError, match=r"^object_points\[2, 1\]: not finite"):
        validate_scene_graph(bad)
    ra = sg.room_attrs
    bad = jdc.replace(sg, room_attrs=jdc.replace(ra, point_count=ra.point_count.at[1].set(60)))
    with pytest.raises(LexisgError, match=r"^room_attrs.point_offset\[1\]: rows \[10, 70\) outside"):
        validate_scene_graph(bad)
    bad = jdc.replace(sg, object_point_owner=sg.object_point_owner.at[6].set(0))
    with pytest.raises(LexisgError, match=r"^object_point_owner\[6\]: row not owned by slot 1"):
        validate_scene_graph(bad)
    bad = jdc.replace(sg, room_attrs=jdc.replace(ra, failure_reason=ra.failure_reason.at[0].set(2)))
    with pytest.raises(LexisgError, match=r"^room_attrs.failure_reason\[0\]"):
        validate_scene_graph(bad)
    bad = jdc.replace(sg, room_attrs=jdc.replace(ra, frame_end=ra.frame_end.at[1].set(3)))
    with pytest.raises(LexisgError, match=r"^room_attrs.frame_end\[1\]"):
        validate_scene_graph(bad)
    bad = jdc.replace(sg, objects=jdc.replace(sg.objects, aabb=sg.objects.aabb.at[1, 0, 2].set(1e9)))
    with pytest.raises(LexisgError, match=r"^objects.aabb\[1\]: min > max"):
        validate_scene_graph(bad)
    with pytest.raises(LexisgError, match="^scene: expected SceneGraph"):
        validate_scene_graph(sg.rooms)  # type: ignore[arg-type]


def test_scene_from_room_graph_and_labels():
    rooms = rg.make_room_graph(
        Sim3(jnp.asarray(np.stack([_sim3(1), _sim3(2)]))), [0], [1], Sim3.identity((1,)), np.eye(7)
    )
    sg = scene_graph_from_rooms(rooms, feature_dim=3)
    assert isinstance(sg, SceneGraph) and int(num_objects(sg)) == 0
    np.testing.assert_array_equal(np.asarray(sg.room_attrs.frame_start), -1)
    validate_scene_graph(sg)
    table = LabelTable(["door", "sofa"])
    assert table.id_of("sofa") == 1 and table.id_of("lamp") == 2 and len(table) == 3
    with pytest.raises(LexisgError, match="unknown label 'x'"):
        table.id_of("x", add=False)
    with pytest.raises(LexisgError, match="unknown label id 7"):
        table.name_of(7)


def test_float32_scene():
    sg = empty_scene_graph(D, dtype=jnp.float32)
    sg, r = add_room(sg, Sim3(jnp.asarray(_sim3(1))), 0, 5, np.ones((4, 3)))
    sg, o = add_object(sg, r, Sim3.identity(), np.ones(D), 0, np.zeros((2, 3)))
    validate_scene_graph(sg)
    pts, owner = object_points_world(sg)
    assert pts.dtype == jnp.float32 and sg.objects.feature.dtype == jnp.float32
    p0 = np.asarray(sg.rooms.poses.wxyz_xyz_logs[0], np.float64)
    np.testing.assert_allclose(np.asarray(pts)[np.asarray(owner) == 0], _apply(p0, np.zeros((2, 3))),
                               atol=1e-5)


def test_add_room_objects_in_bulk():
    from types import SimpleNamespace

    sg, labels, _ = _scene()
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(30, 3))
    owner = np.repeat([0, 1, 2], [17, 3, 10])
    poses = np.stack([_sim3(20 + i, False) for i in range(3)])
    aabb = np.stack([[pts[owner == i].min(0), pts[owner == i].max(0)] for i in range(3)])
    objs = SimpleNamespace(
        poses=poses, features=rng.normal(size=(3, D)), labels=("lamp", "chair", "lamp"),
        aabb=aabb, points=pts, point_object=owner,
    )
    sg2, idx = add_room_objects(sg, 1, objs, labels)
    validate_scene_graph(sg2)
    assert list(idx) == [3, 4, 5] and int(num_objects(sg2)) == 6  # grew from 4 slots
    assert [labels.name_of(int(v)) for v in np.asarray(sg2.objects.label)[idx]] == ["lamp", "chair", "lamp"]
    wp, wo = object_points_world(sg2)
    p1 = np.asarray(sg2.rooms.poses.wxyz_xyz_logs[1])
    np.testing.assert_allclose(np.asarray(wp)[np.asarray(wo) == 3], _apply(p1, pts[owner == 0]), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(sg2.objects.point_count)[idx], [17, 3, 10])
    bad = SimpleNamespace(**{**vars(objs), "point_object": np.repeat([0, 1, 5], [17, 3, 10])})
    with pytest.raises(LexisgError, match=r"^objects.point_object\[20\]: object index out of range"):
        add_room_objects(sg, 1, bad, labels)
