"""The image front-end keeps the part of a room model that the frames' own matches support."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pycolmap", reason="the image front-end needs the 'image' extra (pycolmap)")

from models.image.consistency import ConsistencyOptions, consistent_part  # noqa: E402
from models.image.sfm import SfmResult  # noqa: E402
from test_image_keyframes import K, _project, _rot_y  # noqa: E402


def _walk(n: int, turn: float = 8.0, step=(0.05, 0.0, 0.0)):
    """A camera turning ``turn`` degrees and moving ``step`` per frame in front of points."""
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-6, 6, 3000), rng.uniform(-1.5, 1.5, 3000), rng.uniform(3, 12, 3000)]
    poses = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = _rot_y(turn * k)
        T[:3, 3] = np.asarray(step) * k
        poses.append(T)
    matches = {}
    for k in range(n - 1):
        a, b = _project(X, poses[k]), _project(X, poses[k + 1])
        za = (X - poses[k][:3, 3]) @ poses[k][:3, 2]
        zb = (X - poses[k + 1][:3, 3]) @ poses[k + 1][:3, 2]
        vis = (za > 0) & (zb > 0) & (a >= 0).all(1) & (a < [320, 240]).all(1) & (b >= 0).all(1) & (b < [320, 240]).all(1)
        matches[(k, k + 1)] = (a[vis][:200], b[vis][:200])
    return np.stack(poses), matches


def _result(poses: np.ndarray, registered: np.ndarray, obs_frame, obs_point, num_points: int) -> SfmResult:
    n = len(obs_frame)
    return SfmResult(registered=registered.copy(), cam_to_world=poses.copy(), K=K,
                     points=np.arange(num_points * 3, dtype=float).reshape(-1, 3), colors=np.zeros((num_points, 3)),
                     point_error=np.zeros(num_points), obs_frame=np.asarray(obs_frame), obs_point=np.asarray(obs_point),
                     obs_xy=np.zeros((n, 2)), matches={}, obs_kp=np.arange(n))


def test_a_model_that_turns_frames_against_their_matches_keeps_its_larger_consistent_part():
    poses, matches = _walk(8)
    wrong = poses.copy()
    for k in range(5, 8):  # the model turns frames 5-7 another 90 degrees
        wrong[k][:3, :3] = _rot_y(90.0) @ wrong[k][:3, :3]
    reg = np.ones(8, bool)
    # point 0 seen by frames 0 and 1, point 1 by 6 and 7 only, point 2 by 4 and 5
    res = _result(wrong, reg, [0, 1, 6, 7, 4, 5], [0, 0, 1, 1, 2, 2], 3)
    out, notes = consistent_part(res, matches, K)
    assert out.registered.tolist() == [True] * 5 + [False] * 3
    assert np.isnan(out.cam_to_world[5:]).all() and np.isfinite(out.cam_to_world[:5]).all()
    assert len(notes) == 1 and "frames 4 and 5" in notes[0] and "90 degrees" in notes[0]
    # points seen twice by kept frames stay (renumbered); the others go
    np.testing.assert_array_equal(out.points, res.points[[0]])
    assert out.obs_frame.tolist() == [0, 1] and out.obs_point.tolist() == [0, 0]
    # the true model is left as it is
    same, none = consistent_part(_result(poses, reg, [0, 1], [0, 0], 1), matches, K)
    assert none == [] and same.registered.all()
    # switched off: nothing cut
    kept, _ = consistent_part(res, matches, K, ConsistencyOptions(enabled=False))
    assert kept.registered.all()


def test_parts_joined_only_across_unregistered_frames_without_matches_are_cut_unless_the_model_links_them():
    poses, matches = _walk(9)
    reg = np.array([True, True, True, False, False, True, True, True, True])
    res = _result(poses, reg, [0, 1], [0, 0], 1)
    out, notes = consistent_part(res, matches, K)  # no matches between frames 2 and 5
    assert out.registered.tolist() == [False] * 5 + [True] * 4
    assert "across 2 unregistered frames" in notes[0]
    # verified matches of the model between the two sides support the join
    res.matches = {(1, 6): (np.zeros((150, 2)), np.zeros((150, 2)))}
    out, notes = consistent_part(res, matches, K)
    assert out.registered.tolist() == reg.tolist() and notes == []


def test_a_corridor_folded_onto_itself_is_cut_where_the_model_steps_backwards():
    poses, matches = _walk(8, turn=1.0, step=(0.0, 0.0, 0.4))  # walking forward down a corridor
    folded = poses.copy()
    folded[5:, :3, 3] -= [0.0, 0.0, 2.0]  # frames 5-7 placed back where frames 0-2 were
    reg = np.ones(8, bool)
    out, notes = consistent_part(_result(folded, reg, [0, 1], [0, 0], 1), matches, K)
    assert out.registered.tolist() == [True] * 5 + [False] * 3
    assert len(notes) == 1 and "frames 4 and 5" in notes[0] and "steps" in notes[0]
    same, none = consistent_part(_result(poses, reg, [0, 1], [0, 0], 1), matches, K)
    assert none == [] and same.registered.all()
