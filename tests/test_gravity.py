"""Up from the data: the floor plane per room, the camera prior, the map's mean, the view."""

from __future__ import annotations

import numpy as onp
import pytest
from scipy.spatial.transform import Rotation

from lexisg_jax.rooms.gravity import RoomUp, estimate_map_up, estimate_room_up, quat_wxyz_to_matrix, top_down_rotation


def _deg(a, b):
    return float(onp.degrees(onp.arccos(onp.clip(onp.dot(a, b) / onp.linalg.norm(a) / onp.linalg.norm(b), -1, 1))))


def _room(up_world, pitch_deg=-10.0, n_cams=40, seed=0, noise=0.01):
    """A box room (floor, walls, a table top) seen by level-ish cameras, all expressed
    in a frame where ``up_world`` is up; returns (points, camera-to-room params)."""
    rng = onp.random.default_rng(seed)
    floor = onp.c_[rng.uniform(0, 5, (4000, 2)), onp.zeros(4000)]
    ceiling = onp.c_[rng.uniform(0, 5, (3000, 2)), onp.full(3000, 2.6)]
    wall = onp.c_[rng.uniform(0, 5, 2000), onp.zeros(2000), rng.uniform(0, 2.6, 2000)]
    table = onp.c_[rng.uniform(1, 2, (600, 2)), onp.full(600, 0.75)]
    pts = onp.concatenate([floor, ceiling, wall, table]) + rng.normal(0, noise, (9600, 3))
    yaw = rng.uniform(0, 2 * onp.pi, n_cams)
    pitch = onp.radians(pitch_deg + rng.normal(0, 3, n_cams))
    # OpenCV camera: z forward, y down. Level camera looking along +x: columns x=-y_w, y=-z_w, z=x_w.
    level = onp.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    rots = [Rotation.from_euler("zy", [y, -p]).as_matrix() @ level for y, p in zip(yaw, pitch)]
    cam_pos = onp.c_[rng.uniform(1, 4, (n_cams, 2)), onp.full(n_cams, 1.5)]
    # Rotate the whole room so that +z goes to up_world.
    to = Rotation.align_vectors([up_world], [[0, 0, 1]])[0]
    pts_r, pos_r = to.apply(pts), to.apply(cam_pos)
    rot_r = [to.as_matrix() @ r for r in rots]
    q = Rotation.from_matrix(rot_r).as_quat()[:, [3, 0, 1, 2]]
    params = onp.c_[q, pos_r, onp.zeros(n_cams)]
    return pts_r, params


@pytest.mark.parametrize("up", [(0, 0, 1), (0, -1, 0), (0.3, -0.9, 0.2)])
def test_floor_plane_gives_up_within_a_degree(up):
    up = onp.asarray(up, float) / onp.linalg.norm(up)
    pts, cams = _room(up)
    est = estimate_room_up(pts, cams)
    assert est.source == "floor" and est.floor_points > 1000
    assert _deg(est.up, up) < 1.0
    # The cameras alone are off by about their mean pitch: the floor is what fixes it.
    prior = estimate_room_up(pts[:10], cams)
    assert prior.source == "cameras" and _deg(prior.up, up) < 20.0


def test_no_cameras_gives_none_and_scale_does_not_matter():
    up = onp.array([0.0, -1.0, 0.0])
    pts, cams = _room(up)
    assert estimate_room_up(pts, cams[:0]) is None
    cams_scaled = cams.copy()
    cams_scaled[:, 4:7] *= 7.0
    est = estimate_room_up(pts * 7.0, cams_scaled)
    assert est.source == "floor" and _deg(est.up, up) < 1.0


def test_map_up_rotates_rooms_into_the_world_and_drops_an_outlier():
    world_up = onp.array([0.0, 0.0, 1.0])
    rots = {k: Rotation.from_rotvec(v).as_matrix() for k, v in
            {0: [0, 0, 0], 1: [0.4, 0.1, 0.0], 2: [0.0, -0.3, 1.0]}.items()}
    ups = {k: RoomUp(r.T @ world_up, "floor", 1000) for k, r in rots.items()}
    ups[3] = RoomUp(onp.array([1.0, 0.0, 0.0]), "floor", 900)  # a wrong floor
    rots[3] = onp.eye(3)
    m = estimate_map_up(ups, rots)
    assert _deg(m.up, world_up) < 1e-6
    assert m.used == (0, 1, 2)


def test_top_down_rotation_takes_up_to_z():
    for up in ([0, -1, 0], [0.2, 0.3, -0.9], [0, 0, 1], [0, 0, -1]):
        r = top_down_rotation(up)
        assert onp.allclose(r @ r.T, onp.eye(3)) and onp.isclose(onp.linalg.det(r), 1.0)
        assert onp.allclose(r @ (onp.asarray(up) / onp.linalg.norm(up)), [0, 0, 1])
    assert onp.allclose(top_down_rotation(None), onp.eye(3))


def test_quaternion_matrix_matches_scipy():
    q = onp.random.default_rng(1).normal(size=(5, 4))
    want = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    assert onp.allclose(quat_wxyz_to_matrix(q), want)


def test_wall_yaw_turns_walls_onto_the_picture_axes():
    from lexisg_jax.viz import wall_yaw

    rng = onp.random.default_rng(2)
    t = rng.uniform(0, 1, 4000)
    walls = onp.concatenate([onp.c_[t * 6, onp.zeros_like(t)], onp.c_[t * 6, onp.full_like(t, 4)],
                             onp.c_[onp.zeros_like(t), t * 4], onp.c_[onp.full_like(t, 6), t * 4]])
    walls += rng.normal(0, 0.01, walls.shape)
    for turn in (0.0, 30.0, 71.0):
        a = onp.radians(turn)
        r = onp.array([[onp.cos(a), -onp.sin(a)], [onp.sin(a), onp.cos(a)]])
        pts = onp.c_[walls @ r.T, rng.uniform(0, 2.5, walls.shape[0])]
        yaw = onp.degrees(wall_yaw(pts * 3.0))  # any scale
        assert min((yaw + turn) % 90.0, 90.0 - (yaw + turn) % 90.0) <= 1.0, (turn, yaw)
