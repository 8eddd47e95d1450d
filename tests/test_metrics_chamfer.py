"""Chamfer distance: analytic values on constructed clouds, the 0.5 m clip, ICP, rooms."""

from __future__ import annotations

import numpy as np
import pytest
from jax import numpy as jnp
from jaxlie import SO3
from scipy.spatial.transform import Rotation

from lexisg_jax.errors import LexisgError
from lexisg_jax.metrics.chamfer import (
    IcpSettings,
    chamfer_distance,
    chamfer_per_room,
    icp_point_to_point,
)
from lexisg_jax.metrics.geometry import RoomBoxes, apply_sim3, voxel_downsample
from lexisg_jax.sim3 import Sim3


def _grid(n: int = 6, spacing: float = 1.0) -> np.ndarray:
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


def _sim3(rotvec, t, s) -> Sim3:
    return Sim3.from_rotation_translation_scale(
        SO3.exp(jnp.asarray(rotvec, dtype=jnp.float64)), jnp.asarray(t, dtype=jnp.float64), s
    )


def test_known_offset_gives_the_offset_after_alignment():
    gt = _grid()
    d = np.array([0.03, -0.04, 0.12])  # |d| = 0.13 < 0.5 (no clip), < spacing / 2
    align = _sim3([0.2, -0.5, 0.3], [1.0, 2.0, -3.0], 1.7)
    # The estimate lives in another frame: est = align^-1 (gt + d).
    est = apply_sim3(align.inverse(), gt + d)
    r = chamfer_distance(est, gt, alignment=align)
    assert r.accuracy == pytest.approx(0.13, rel=1e-12)
    assert r.completion == pytest.approx(0.13, rel=1e-12)
    assert r.chamfer == pytest.approx(0.13, rel=1e-12)
    assert (r.num_est, r.num_gt) == (216, 216)
    # Without the alignment the clouds are far apart: every distance clips at 0.5.
    far = chamfer_distance(est, gt)
    assert far.accuracy > 0.13 and far.completion > 0.13


def test_missing_half_and_partial_estimate_are_analytic():
    gt = _grid()
    d = np.array([0.0, 0.0, 0.1])
    est = gt[: len(gt) // 2] + d  # estimate covers the first half only (x < 3)
    r = chamfer_distance(est, gt)
    assert r.accuracy == pytest.approx(0.1, rel=1e-12)
    # GT points of the missing half: nearest estimate point is >= 1 m away -> clip 0.5.
    want_comp = np.sqrt((108 * 0.1**2 + 108 * 0.5**2) / 216)
    assert r.completion == pytest.approx(want_comp, rel=1e-12)
    assert r.chamfer == pytest.approx(0.5 * (0.1 + want_comp), rel=1e-12)


def test_clip_at_max_error():
    gt = _grid()
    d = np.array([0.2, 0.0, 0.0])
    outlier = np.array([[100.0, 100.0, 100.0]])
    est = np.concatenate([gt + d, outlier])
    r = chamfer_distance(est, gt)
    n = len(gt)
    assert r.accuracy == pytest.approx(np.sqrt((n * 0.2**2 + 0.5**2) / (n + 1)), rel=1e-12)
    assert r.completion == pytest.approx(0.2, rel=1e-12)
    unclipped = chamfer_distance(est, gt, max_error=1e9)
    assert unclipped.accuracy > 10 * r.accuracy
    # All distances above the clip: both sides equal max_error exactly.
    r = chamfer_distance(gt + 30.0, gt, max_error=0.25)
    assert r.accuracy == r.completion == r.chamfer == 0.25


def _corner_cloud(seed: int, n: int = 6000) -> np.ndarray:
    """Points on three walls of a room corner and a box: no symmetry for ICP to slide along."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 1, size=(n, 2))
    k = n // 4
    floor = np.column_stack([3 * u[:k, 0], 2 * u[:k, 1], np.zeros(k)])
    wall_x = np.column_stack([np.zeros(k), 2 * u[k : 2 * k, 0], 2.5 * u[k : 2 * k, 1]])
    wall_y = np.column_stack([3 * u[2 * k : 3 * k, 0], np.zeros(k), 2.5 * u[2 * k : 3 * k, 1]])
    m = n - 3 * k
    box = np.column_stack([1 + 0.6 * u[3 * k :, 0], 0.8 + 0.5 * u[3 * k :, 1], 0.7 * np.ones(m)])
    return np.concatenate([floor, wall_x, wall_y, box])


def test_icp_recovers_exact_small_misalignment():
    dst = _corner_cloud(0, 2000)
    true = _sim3([0.02, -0.015, 0.03], [0.03, -0.02, 0.025], 1.0)
    src = apply_sim3(true.inverse(), dst)
    r = icp_point_to_point(src, dst, max_distance=0.1)
    assert r.converged and r.fitness == 1.0 and r.inlier_rmse < 1e-9
    np.testing.assert_allclose(np.asarray(r.transform.as_matrix()), np.asarray(true.as_matrix()), atol=1e-9)


def test_chamfer_icp_step_removes_residual_misalignment():
    gt = _corner_cloud(1)
    small = _sim3([0.0, 0.0, 0.035], [0.04, -0.03, 0.02], 1.0)  # 2 degrees, ~5 cm
    est_moved = apply_sim3(small, gt)
    without = chamfer_distance(est_moved, gt)
    with_icp = chamfer_distance(est_moved, gt, icp=True)
    assert without.chamfer > 0.02
    # ICP runs on 5 cm voxel centroids, which differ slightly between the two
    # clouds, so the recovery is good to a few millimetres, not exact.
    assert with_icp.chamfer < 0.1 * without.chamfer
    coarse = chamfer_distance(est_moved, gt, icp=IcpSettings(voxel_size=0.1, max_iterations=1))
    assert with_icp.chamfer < coarse.chamfer < without.chamfer  # one step helps, less
    # ICP moved the estimate back onto the ground truth.
    down_src, _ = voxel_downsample(est_moved, 0.05)
    down_dst, _ = voxel_downsample(gt, 0.05)
    fit = icp_point_to_point(down_src, down_dst, max_distance=0.1).transform
    residual = np.asarray((fit @ small).as_matrix())
    angle = np.linalg.norm(Rotation.from_matrix(residual[:3, :3]).as_rotvec())
    assert angle < np.deg2rad(0.3) and np.linalg.norm(residual[:3, 3]) < 0.01


def test_per_room_segments_both_clouds_with_boxes():
    gt = _grid(8, 0.5)  # 0 .. 3.5 m
    rooms = RoomBoxes.axis_aligned(
        ["kitchen", "hall", "kitchen"],
        mins=[[-0.1, -0.1, -0.1], [1.9, -0.1, -0.1], [0.9, -0.1, -0.1]],
        maxs=[[1.4, 3.8, 3.8], [3.6, 3.8, 3.8], [2.4, 3.8, 3.8]],
    )  # x = 2.0 lies in the hall box and the second kitchen box: the hall box comes first
    est = gt.copy()
    in_kitchen = gt[:, 0] < 1.9
    np.testing.assert_array_equal(rooms.assign(gt), np.where(in_kitchen, 0, 1))
    est[in_kitchen] += [0.0, 0.0, 0.05]
    est[~in_kitchen] += [0.0, 0.12, 0.0]
    res = chamfer_per_room(est, gt, rooms)
    assert set(res) == {"kitchen", "hall"}
    assert res["kitchen"].accuracy == pytest.approx(0.05, rel=1e-12)
    assert res["kitchen"].completion == pytest.approx(0.05, rel=1e-12)
    assert res["hall"].chamfer == pytest.approx(0.12, rel=1e-12)
    assert res["kitchen"].num_gt == 4 * 64 and res["hall"].num_est == 4 * 64
    # A room with no reconstruction: accuracy undefined, completion = the clip.
    empty = chamfer_per_room(est[in_kitchen], gt, rooms)
    assert empty["hall"].accuracy is None and empty["hall"].chamfer is None
    assert empty["hall"].completion == 0.5


def test_first_box_wins_and_oriented_boxes():
    rot = Rotation.from_euler("z", 45, degrees=True).as_matrix()
    rooms = RoomBoxes(
        room_ids=(7, 8),
        centers=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        extents=np.array([[2.0, 0.2, 1.0], [4.0, 4.0, 4.0]]),
        rotations=np.stack([rot, np.eye(3)]),
    )
    p = np.array([[0.6, 0.6, 0.0], [0.6, -0.6, 0.0], [5.0, 0.0, 0.0]])
    np.testing.assert_array_equal(rooms.assign(p), [0, 1, -1])
    with pytest.raises(LexisgError, match=r"rotations\[0\]: not a rotation"):
        RoomBoxes((1,), np.zeros((1, 3)), np.ones((1, 3)), 2 * np.eye(3)[None])
    with pytest.raises(LexisgError, match=r"est_points\[1\]: point is not finite"):
        chamfer_distance(np.array([[0.0, 0, 0], [np.nan, 0, 0]]), np.zeros((2, 3)))
