"""Floor plans, meshes and world ground truth of the synthetic world."""

from __future__ import annotations

import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.synthetic.floorplan import ROOM_SIZES, FloorPlanConfig, generate_floorplan
from lexisg_jax.synthetic.groundtruth import CLASS_NAMES
from lexisg_jax.synthetic.world import HUB_CLEARANCE, WorldConfig, make_world


@pytest.mark.parametrize("style", ["apartment", "office"])
@pytest.mark.parametrize("n_rooms", [3, 6, 12])
def test_floorplan_rooms_doors_and_sizes(style, n_rooms):
    plan = generate_floorplan(3, FloorPlanConfig(n_rooms=n_rooms, style=style))
    rooms = [r for r in plan.rooms if not r.is_corridor]
    assert len(rooms) == n_rooms
    assert plan.is_connected()
    for r in rooms:
        w0, w1, d0, d1 = ROOM_SIZES[r.kind]
        assert w0 - 1e-6 <= r.size[0] <= w1 + 1e-6 and d0 - 1e-6 <= r.size[1] <= d1 + 1e-6
    # Rooms do not overlap (interiors disjoint).
    for a in plan.rooms:
        for b in plan.rooms:
            if a.id < b.id:
                ox = min(a.x1, b.x1) - max(a.x0, b.x0)
                oy = min(a.y1, b.y1) - max(a.y0, b.y0)
                assert ox <= 1e-9 or oy <= 1e-9, (a, b)
    # Every connection lies on a wall both rooms share, inside both rooms' sides.
    for c in plan.connections:
        ra, rb = plan.rooms[c.room_a], plan.rooms[c.room_b]
        for r in (ra, rb):
            if c.axis == 1:
                assert c.wall in (r.y0, r.y1) and r.x0 <= c.lo < c.hi <= r.x1
            else:
                assert c.wall in (r.x0, r.x1) and r.y0 <= c.lo < c.hi <= r.y1
        mid = c.center
        assert plan.rooms[c.room_b].contains(mid + 0.1 * np.array(c.normal))
        assert plan.rooms[c.room_a].contains(mid - 0.1 * np.array(c.normal))
        if c.kind == "door":
            assert c.top == plan.door_height and c.width == pytest.approx(0.9 if style == "apartment" else 1.0)


def test_floorplan_sizes_span_bathrooms_to_meeting_rooms():
    kinds = {}
    for seed in range(6):
        for style in ("apartment", "office"):
            for r in generate_floorplan(seed, FloorPlanConfig(n_rooms=10, style=style)).rooms:
                area = r.size.prod()
                kinds.setdefault(r.kind, []).append(area)
    assert min(min(v) for v in kinds.values()) < 5.0  # bathrooms / storage
    assert max(max(v) for v in kinds.values()) > 30.0  # meeting rooms
    assert "corridor" in kinds


def test_open_plan_connections_have_no_frame():
    plan = None
    for seed in range(20):
        plan = generate_floorplan(seed, FloorPlanConfig(n_rooms=6, open_plan_prob=1.0))
        if any(c.kind == "open" for c in plan.connections):
            break
    opens = [c for c in plan.connections if c.kind == "open"]
    assert opens, "no open-plan pair drawn in 20 seeds"
    assert all(c.top == plan.height and c.width > 1.4 for c in opens)
    world = make_world(WorldConfig(seed=plan.seed, plan=FloorPlanConfig(n_rooms=6, open_plan_prob=1.0)))
    n_doors = sum(c.kind == "door" for c in plan.connections)
    frames = [i for i in world.instances.values() if i.label == "door_frame"]
    assert len(frames) == n_doors


def test_bad_config_is_refused():
    with pytest.raises(LexisgError, match="n_rooms"):
        generate_floorplan(0, FloorPlanConfig(n_rooms=13))
    with pytest.raises(LexisgError, match="style"):
        generate_floorplan(0, FloorPlanConfig(style="castle"))
    with pytest.raises(LexisgError, match="open_plan_prob"):
        generate_floorplan(0, FloorPlanConfig(open_plan_prob=1.5))


def test_same_seed_same_world_bit_for_bit():
    a, b = make_world(WorldConfig(seed=11)), make_world(WorldConfig(seed=11))
    c = make_world(WorldConfig(seed=12))
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.faces, b.mesh.faces)
    for name in ("face_instance", "face_class", "face_room", "face_texture", "face_uv", "face_tint"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert a.instances == b.instances
    assert a.atlas.names == b.atlas.names and np.array_equal(a.atlas.texels, b.atlas.texels)
    assert a.mesh.vertices.shape != c.mesh.vertices.shape or not np.array_equal(a.mesh.vertices, c.mesh.vertices)


def test_labels_instances_and_object_boxes():
    world = make_world(WorldConfig(seed=2))
    ids = set(np.unique(world.face_instance).tolist())
    assert ids == set(world.instances)  # every instance has faces and vice versa
    for iid, info in world.instances.items():
        faces = world.face_instance == iid
        assert set(np.unique(world.face_class[faces]).tolist()) == {info.class_id}
        assert CLASS_NAMES[info.class_id] == info.label
        if info.is_object:
            # The object's vertices lie in its oriented box, and the box in its room.
            v = world.mesh.vertices[np.unique(world.mesh.faces[faces])]
            assert info.box.contains(v, tol=1e-6).all()
            room = world.plan.rooms[info.room_id]
            assert room.contains(v[:, :2]).all()
    labels = {i.label for i in world.objects()}
    assert len(labels) >= 6
    # Room textures differ between rooms (wall tints).
    walls = {info.room_id: world.face_tint[world.face_instance == iid][0]
             for iid, info in world.instances.items() if info.label == "wall"}
    cols = np.array(list(walls.values()))
    d = np.linalg.norm(cols[:, None] - cols[None], axis=-1)
    assert (d + np.eye(len(cols)) > 0.02).all()


def test_furniture_keeps_hubs_clear():
    world = make_world(WorldConfig(seed=4, plan=FloorPlanConfig(n_rooms=8)))
    for obj in world.objects():
        if obj.label == "rug":  # 1 cm on the floor: the camera walks over it
            continue
        hub = world.hubs[obj.room_id]
        c = np.asarray(obj.box.center[:2])
        R = np.asarray(obj.box.rotation)[:2, :2]
        half = np.abs(R) @ (np.asarray(obj.box.extents[:2]) / 2)
        gap = np.maximum(np.abs(hub - c) - half, 0.0)
        assert np.linalg.norm(gap) >= HUB_CLEARANCE - 1e-6


def test_point_cloud_samples_visible_surfaces():
    world = make_world(WorldConfig(seed=2))
    pts, inst, cls, rgba = world.sample_point_cloud(4000, seed=1)
    assert pts.shape == (4000, 3) and rgba.shape == (4000, 4)
    assert set(np.unique(inst)) <= set(world.instances)
    assert (pts[:, 2] >= -1e-9).all() and (pts[:, 2] <= world.plan.height + 1e-9).all()
    # No sample lies on a slab back (exactly on a room boundary at mid height).
    walls = cls == CLASS_NAMES.index("wall")
    for r in world.plan.rooms:
        on = r.contains(pts[walls, :2], tol=0) & (
            np.isclose(pts[walls, 0], r.x0) | np.isclose(pts[walls, 0], r.x1)
            | np.isclose(pts[walls, 1], r.y0) | np.isclose(pts[walls, 1], r.y1)
        )
        assert not on.any()
