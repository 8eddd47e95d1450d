"""Walkthroughs: door passages, room ids, revisits, smooth motion, clearances."""

from __future__ import annotations

import numpy as np
import pytest

from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.floorplan import FloorPlanConfig
from lexisg_jax.synthetic.groundtruth import CLASS_NAMES
from lexisg_jax.synthetic.meshes import FRAME_WIDTH
from lexisg_jax.synthetic.sequence import CueThresholds, SyntheticSequence
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WALL_CLEARANCE, WorldConfig, make_world


@pytest.fixture(
    scope="module",
    params=[(7, "apartment", 6, 0.0), (8, "office", 9, 0.0), (9, "apartment", 3, 0.0), (1, "apartment", 7, 1.0)],
)
def walk(request):
    seed, style, n, open_plan = request.param
    world = make_world(WorldConfig(seed=seed, plan=FloorPlanConfig(n_rooms=n, style=style, open_plan_prob=open_plan)))
    return world, plan_walkthrough(world, WalkthroughConfig(seed=seed, fps=10.0))


def test_room_changes_pass_through_a_door(walk):
    world, w = walk
    plan = world.plan
    pos = w.poses_c2w[:, :3, 3]
    changes = np.flatnonzero(w.room_ids[1:] != w.room_ids[:-1]) + 1
    assert len(changes) == len(w.passages) >= 2
    for k in changes:
        a, b = int(w.room_ids[k - 1]), int(w.room_ids[k])
        doors = [c for c in plan.connections_between(a, b) if c.kind == "door"]
        if not doors:  # only an open-plan opening joins them: walk through that
            doors = plan.connections_between(a, b)
            assert doors and all(c.kind == "open" for c in doors), f"rooms {a}->{b} share no door"
        p0, p1 = pos[k - 1], pos[k]
        passed = False
        for c in doors:
            ax = 1 if c.axis == 1 else 0  # coordinate that is constant on the wall
            s0, s1 = p0[ax] - c.wall, p1[ax] - c.wall
            if s0 * s1 > 0:
                continue  # this segment does not cross this wall line
            t = s0 / (s0 - s1) if s0 != s1 else 0.0
            cross = p0 + t * (p1 - p0)
            along = cross[1 - ax]
            inset = FRAME_WIDTH if c.kind == "door" else 0.0
            if c.lo + inset < along < c.hi - inset and cross[2] < c.top - inset:
                passed = True
        assert passed, f"frames {k - 1}->{k}: camera does not pass through a door of rooms {a}, {b}"
    kinds = [plan.connections[p.connection].kind for p in w.passages]
    if not any(c.kind == "open" for c in plan.connections):
        assert set(kinds) == {"door"}
    else:  # the open-plan world of the fixture is walked through its opening too
        assert "open" in kinds
    # The planned room sequence is what the frames show.
    seq = [int(w.room_ids[0])] + [int(w.room_ids[k]) for k in changes]
    assert tuple(seq) == w.room_sequence


def test_room_ids_agree_with_room_boxes(walk):
    world, w = walk
    pos = w.poses_c2w[:, :3, 3]
    boxes = world.plan.room_boxes()
    for rid in np.unique(w.room_ids):
        sel = w.room_ids == rid
        inside = np.any([b.contains(pos[sel]) for b in boxes[int(rid)]], axis=0)
        assert inside.all()
    # Strictly inside exactly one room whenever not on a wall line.
    inside_all = np.stack([np.any([b.contains(pos, tol=-1e-6) for b in bs], axis=0) for bs in boxes.values()])
    assert (inside_all.sum(axis=0) <= 1).all()
    assert (inside_all.sum(axis=0) == 1).mean() > 0.99


def test_revisits_give_loop_closures(walk):
    world, w = walk
    rooms = [r for r in w.room_sequence if not world.plan.rooms[r].is_corridor]
    assert len(rooms) > len(set(rooms))  # a non-corridor room is entered twice
    assert set(w.room_sequence) == {r.id for r in world.plan.rooms}  # every room visited


def test_motion_is_smooth_and_clear_of_walls_and_furniture(walk):
    world, w = walk
    cfg = WalkthroughConfig(fps=10.0)
    pos = w.poses_c2w[:, :3, 3]
    dt = np.diff(w.timestamps)
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / dt
    assert speed.max() <= cfg.speed + 0.03  # peak speed (+ the step bob)
    fwd = w.poses_c2w[:, :3, 2]
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    assert np.degrees(np.abs(np.diff(yaw)) / dt).max() <= cfg.turn_rate + 1e-6  # at most 60 deg/s
    turn = np.degrees(np.arccos(np.clip((fwd[1:] * fwd[:-1]).sum(1), -1, 1))) / dt
    assert turn.max() <= cfg.turn_rate + 6.0  # + the slow pitch oscillation
    R = w.poses_c2w[:, :3, :3]
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-12)
    # Camera centre is never inside a wall slab except inside an opening, nor inside furniture.
    h = world.plan.wall_thickness / 2
    for k, p in enumerate(pos):
        room = world.plan.rooms[int(w.room_ids[k])]
        gap = min(p[0] - room.x0, room.x1 - p[0], p[1] - room.y0, room.y1 - p[1])
        if gap < h + 0.1:
            in_opening = any(
                c.lo < (p[0] if c.axis == 1 else p[1]) < c.hi and abs((p[1] if c.axis == 1 else p[0]) - c.wall) < 1.0
                for _, c in world.plan.neighbours(room.id)
            )
            assert in_opening, f"frame {k} at {p} is inside a wall of room {room.id}"
    for obj in world.objects():
        assert not obj.box.contains(pos).any()
    # At least WALL_CLEARANCE from the walls, except near a door and in corridors.
    for k, p in enumerate(pos):
        room = world.plan.rooms[int(w.room_ids[k])]
        if room.is_corridor or any(np.linalg.norm(p[:2] - c.center) < 1.0 for c in world.plan.connections):
            continue
        gap = min(p[0] - room.x0, room.x1 - p[0], p[1] - room.y0, room.y1 - p[1]) - h
        small = min(room.x1 - room.x0, room.y1 - room.y0) - 2 * h < 2 * WALL_CLEARANCE
        assert gap >= (WALL_CLEARANCE if not small else 0.5 * (min(room.x1 - room.x0, room.y1 - room.y0) - 2 * h)) - 1e-6, (
            f"frame {k} at {p}: {gap:.2f} m from a wall of room {room.id}")


def test_same_seed_same_walkthrough():
    world = make_world(WorldConfig(seed=7))
    a = plan_walkthrough(world, WalkthroughConfig(seed=3, n_frames=500))
    b = plan_walkthrough(world, WalkthroughConfig(seed=3, n_frames=500))
    c = plan_walkthrough(world, WalkthroughConfig(seed=4, n_frames=500))
    assert np.array_equal(a.poses_c2w, b.poses_c2w) and a.poses_c2w.shape == (500, 4, 4)
    assert not np.array_equal(a.poses_c2w, c.poses_c2w)


def test_cue_flags_follow_door_and_corridor_pixels():
    world = make_world(WorldConfig(seed=7))
    w = plan_walkthrough(world, WalkthroughConfig(seed=0, n_frames=300))
    seq = SyntheticSequence(world, w, PinholeCamera.from_fov(32, 24, 90.0), CueThresholds(door=0.05, corridor=0.3))
    corridor = [r.id for r in world.plan.rooms if r.is_corridor][0]
    infos = [seq.frame_info(i) for i in range(0, 300, 3)]
    assert all(i.door_in_view == (i.door_fraction >= 0.05) for i in infos)
    assert all(i.corridor_in_view == (i.corridor_fraction >= 0.3) for i in infos)
    in_corr = [i for i in infos if i.room_id == corridor]
    assert in_corr and np.mean([i.corridor_in_view for i in in_corr]) > 0.85
    # Frames on both sides of each passage see the door they walk through.
    near = [seq.frame_info(p.frame - 1).door_in_view or seq.frame_info(p.frame - 1).corridor_in_view
            for p in w.passages]
    assert np.mean(near) > 0.9
    # Some frames deep inside rooms see no cue at all.
    assert any(not i.cue_in_view for i in infos)


def test_open_plan_opening_gives_no_door_cue():
    """Looking through an open-plan connection is not a doorway (paper section V)."""
    from lexisg_jax.synthetic.render import Renderer, look_at
    from lexisg_jax.synthetic.sequence import frame_cues

    world = make_world(WorldConfig(seed=1, plan=FloorPlanConfig(n_rooms=7, open_plan_prob=1.0)))
    opens = [c for c in world.plan.connections if c.kind == "open"]
    doors = [c for c in world.plan.connections if c.kind == "door"]
    assert opens and doors
    renderer = Renderer(world)
    cam = PinholeCamera.from_fov(48, 36, 70.0)

    def view_through(c):
        a = c.room_a
        eye2 = c.center - c.normal_from(a) * 1.2
        target2 = c.center + c.normal_from(a) * 1.0
        pose = look_at([eye2[0], eye2[1], 1.5], [target2[0], target2[1], 1.2])
        f = renderer.render(cam, pose)
        return f, frame_cues(world, f, a)

    c = opens[0]
    f, cue = view_through(c)
    partner = (f.room == c.room_b).mean()
    assert partner > 0.3  # the open-plan neighbour fills much of the view ...
    # ... and none of it counts as a door (only door frames and rooms behind doors do).
    frames = f.semantic == CLASS_NAMES.index("door_frame")
    beyond = (f.room >= 0) & (f.room != c.room_a) & (f.room != c.room_b)
    assert cue.door_fraction == pytest.approx((frames | beyond).mean())
    assert cue.door_fraction < (f.room != c.room_a).mean() - 0.3
    f, cue = view_through(doors[0])
    assert cue.door_in_view
