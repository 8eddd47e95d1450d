"""Keyframe registration of the image front-end: PnP against model points, rotation-only poses."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pycolmap", reason="the image front-end needs the 'image' extra (pycolmap)")

from models.image.keyframes import (KeyframeOptions, _pnp, _rotation_bridge, _triangulate_new,  # noqa: E402
                                    _turn_agrees, _two_view_pose, consecutive_turns, keyframe_indices,
                                    register_remaining)
from models.image.sfm import SfmOptions, SfmResult  # noqa: E402

K = np.array([[160.0, 0, 159.5], [0, 160.0, 119.5], [0, 0, 1]])


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _project(X: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    T_cw = np.linalg.inv(T_wc)
    p = (X @ T_cw[:3, :3].T + T_cw[:3, 3]) @ K.T
    return p[:, :2] / p[:, 2:]


def _scene(n: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 6, n)]


def test_keyframes_are_every_step_th_frame_and_the_last():
    assert keyframe_indices(10, 3).tolist() == [0, 3, 6, 9]
    assert keyframe_indices(11, 3).tolist() == [0, 3, 6, 9, 10]
    assert keyframe_indices(4, 1).tolist() == [0, 1, 2, 3]


def test_pnp_recovers_the_pose_and_rejects_outliers():
    X = _scene()
    T = np.eye(4)
    T[:3, :3] = _rot_y(12.0)
    T[:3, 3] = [0.3, -0.1, 0.2]
    uv = _project(X, T) + np.random.default_rng(1).normal(0, 0.3, (len(X), 2))
    uv[:60] += np.random.default_rng(2).uniform(20, 60, (60, 2))  # 20 % gross outliers
    got = _pnp(X, uv, K, KeyframeOptions(), 15)
    assert got is not None
    T_est, mask = got
    assert np.abs(T_est[:3, 3] - T[:3, 3]).max() < 0.02
    assert np.abs(T_est[:3, :3] - T[:3, :3]).max() < 0.005
    assert not mask[:60].any() and mask[60:].mean() > 0.95
    # Correspondences that no camera explains give no pose.
    rng = np.random.default_rng(3)
    assert _pnp(X, rng.uniform(0, 320, (len(X), 2)), K, KeyframeOptions(), 15) is None


def _two_frames(second_centre: np.ndarray, turn_deg: float = 15.0):
    X = _scene(400)
    T0 = np.eye(4)
    T1 = np.eye(4)
    T1[:3, :3] = _rot_y(turn_deg)
    T1[:3, 3] = second_centre
    uv0, uv1 = _project(X, T0), _project(X, T1)
    ok = (uv0 >= 0).all(1) & (uv0 < [320, 240]).all(1) & (uv1 >= 0).all(1) & (uv1 < [320, 240]).all(1)
    desc = np.random.default_rng(4).normal(size=(ok.sum(), 128)).astype(np.float32)
    uv1 = uv1 + np.random.default_rng(5).normal(0, 0.4, uv1.shape)  # keypoint noise
    res = SfmResult(registered=np.array([True, False]), cam_to_world=np.stack([T0, np.full((4, 4), np.nan)]),
                    K=K, points=np.zeros((0, 3)), colors=np.zeros((0, 3)), point_error=np.zeros(0),
                    obs_frame=np.zeros(0, np.int64), obs_point=np.zeros(0, np.int64), obs_xy=np.zeros((0, 2)),
                    matches={}, keypoints=[uv0[ok], uv1[ok]], descriptors=[desc, desc.copy()])
    return res, T1


def test_a_camera_turning_on_the_spot_gets_a_rotation_only_pose():
    res, T1 = _two_frames(np.zeros(3))
    counts = {"rotation": 0}
    _rotation_bridge(res, K, KeyframeOptions(), 15, counts)
    assert res.registered[1] and counts["rotation"] == 1
    np.testing.assert_allclose(res.cam_to_world[1], T1, atol=2e-3)


def test_a_camera_that_moved_gets_no_rotation_only_pose():
    res, _ = _two_frames(np.array([0.25, 0.0, 0.0]))
    counts = {"rotation": 0}
    _rotation_bridge(res, K, KeyframeOptions(), 15, counts)
    assert not res.registered[1] and counts["rotation"] == 0
    assert np.isnan(res.cam_to_world[1]).all()



def test_a_turn_with_a_tenth_of_wrong_matches_still_gets_its_rotation_only_pose():
    res, T1 = _two_frames(np.zeros(3))
    n = len(res.keypoints[1])
    bad = np.random.default_rng(6).choice(n, n // 8, replace=False)  # 12 % wrong matches
    res.keypoints[1][bad] = np.random.default_rng(7).uniform([0, 0], [320, 240], (len(bad), 2))
    counts = {"rotation": 0}
    _rotation_bridge(res, K, KeyframeOptions(), 15, counts)
    assert res.registered[1] and counts["rotation"] == 1
    np.testing.assert_allclose(res.cam_to_world[1], T1, atol=3e-3)
    # the same share of wrong matches does not let a camera that moved through
    moved, _ = _two_frames(np.array([0.25, 0.0, 0.0]))
    m = len(moved.keypoints[1])
    wrong = np.random.default_rng(6).choice(m, m // 8, replace=False)
    moved.keypoints[1][wrong] = np.random.default_rng(7).uniform([0, 0], [320, 240], (len(wrong), 2))
    _rotation_bridge(moved, K, KeyframeOptions(), 15, counts)
    assert not moved.registered[1]


def test_frames_dropped_around_a_kept_part_register_again_outwards_by_their_turns():
    """A camera turning on the spot: frame 3 is registered, the others get chained turns."""
    rng = np.random.default_rng(8)
    d = rng.normal(size=(3000, 3))
    X = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(3, 6, (3000, 1))  # all around
    desc = rng.normal(size=(len(X), 128)).astype(np.float32)
    poses, kps, descs = [], [], []
    for k in range(7):
        T = np.eye(4)
        T[:3, :3] = _rot_y(18.0 * k)
        z = (X - T[:3, 3]) @ T[:3, 2]
        uv = _project(X, T)
        vis = np.flatnonzero((z > 0.5) & (uv >= 0).all(1) & (uv < [320, 240]).all(1))[:400]
        poses.append(T)
        kps.append(uv[vis] + rng.normal(0, 0.3, (len(vis), 2)))
        descs.append(desc[vis])
    reg = np.zeros(7, bool)
    reg[3] = True
    start = np.full((7, 4, 4), np.nan)
    start[3] = poses[3]
    res = SfmResult(registered=reg, cam_to_world=start, K=K, points=np.zeros((0, 3)), colors=np.zeros((0, 3)),
                    point_error=np.zeros(0), obs_frame=np.zeros(0, np.int64), obs_point=np.zeros(0, np.int64),
                    obs_xy=np.zeros((0, 2)), matches={}, obs_kp=np.zeros(0, np.int64), keypoints=kps,
                    descriptors=descs)
    counts = {"pnp": 0, "rotation": 0}
    out = register_remaining(res, np.zeros((7, 240, 320, 3), np.uint8), SfmOptions(), KeyframeOptions(), counts,
                             rotation_first=True)
    assert out.registered.all() and counts == {"pnp": 0, "rotation": 6}
    for k in range(7):
        np.testing.assert_allclose(out.cam_to_world[k], poses[k], atol=5e-3)
    assert reg.sum() == 1 and np.isnan(res.cam_to_world[0]).all()  # the input is left as it was



def _stepped_pair(step, turn_deg: float, with_points: int):
    """Frame 0 registered at the origin with ``with_points`` model points among its
    keypoints; frame 1 moved by ``step`` and turned ``turn_deg``; shared descriptors."""
    X = _scene(500, seed=9)
    T1 = np.eye(4)
    T1[:3, :3] = _rot_y(turn_deg)
    T1[:3, 3] = step
    uv0, uv1 = _project(X, np.eye(4)), _project(X, T1)
    ok = (uv0 >= 0).all(1) & (uv0 < [320, 240]).all(1) & (uv1 >= 0).all(1) & (uv1 < [320, 240]).all(1)
    X, uv0, uv1 = X[ok], uv0[ok], uv1[ok] + np.random.default_rng(10).normal(0, 0.3, (ok.sum(), 2))
    desc = np.random.default_rng(11).normal(size=(len(X), 128)).astype(np.float32)
    kp2pt = {0: np.full(len(X), -1, np.int64)}
    kp2pt[0][:with_points] = np.arange(with_points)
    res = SfmResult(registered=np.array([True, False]), cam_to_world=np.stack([np.eye(4), np.full((4, 4), np.nan)]),
                    K=K, points=X[:with_points], colors=np.zeros((with_points, 3)), point_error=np.zeros(with_points),
                    obs_frame=np.zeros(0, np.int64), obs_point=np.zeros(0, np.int64), obs_xy=np.zeros((0, 2)),
                    matches={}, keypoints=[uv0, uv1], descriptors=[desc, desc.copy()])
    m = np.c_[np.arange(len(X)), np.arange(len(X))]  # (kp of frame 1, kp of frame 0)
    return res, T1, kp2pt, m


def test_a_frame_with_too_few_model_points_for_pnp_registers_by_its_essential_matrix_scaled_by_them():
    res, T1, kp2pt, m = _stepped_pair([0.5, 0.03, 0.15], 6.0, with_points=10)
    opts = KeyframeOptions()
    assert _pnp(res.points, res.keypoints[1][:10], K, opts, 15) is None  # 10 points: PnP refuses
    got = _two_view_pose(res, 1, {0: m}, kp2pt, K, opts, 15)
    assert got is not None
    T, rows = got
    np.testing.assert_allclose(T[:3, 3], T1[:3, 3], atol=0.02)
    np.testing.assert_allclose(T[:3, :3], T1[:3, :3], atol=5e-3)
    assert len(rows) >= 8 and set(rows[:, 2]) == {0}
    # a camera that only turned has no step direction to scale: no two-view pose
    turned, _, kp2pt_t, m_t = _stepped_pair([0.0, 0.0, 0.0], 6.0, with_points=10)
    assert _two_view_pose(turned, 1, {0: m_t}, kp2pt_t, K, opts, 15) is None
    # and none from a frame that is not adjacent
    assert _two_view_pose(res, 1, {4: m}, {4: kp2pt[0]}, K, opts, 15) is None


def _matched_pairs(monkeypatch, res):
    """Record the ordered frame pairs ``register_remaining`` matches (by descriptor identity)."""
    import models.image.keyframes as keyframes

    inner, calls = keyframes.match_descriptors, []
    owner = {id(d): k for k, d in enumerate(res.descriptors)}

    def counting(da, db, ratio):
        calls.append((owner[id(da)], owner[id(db)]))
        return inner(da, db, ratio)

    monkeypatch.setattr(keyframes, "match_descriptors", counting)
    return calls


@pytest.mark.parametrize("with_points", [0, 200])
def test_each_frame_pair_is_matched_once_per_registration(monkeypatch, with_points):
    """A frame that moved: the pure rotation is refused, then PnP against 200 model points
    registers it (and its neighbour's turn checks the pose), or with no points nothing
    does, over every sweep and the rotation bridge; each ordered pair is matched once."""
    import dataclasses

    res, T1, _, _ = _stepped_pair([0.5, 0.03, 0.15], 6.0, with_points=with_points)
    res = dataclasses.replace(res, obs_frame=np.zeros(with_points, np.int64), obs_point=np.arange(with_points),
                              obs_xy=res.keypoints[0][:with_points], obs_kp=np.arange(with_points))
    calls = _matched_pairs(monkeypatch, res)
    counts = {"pnp": 0, "rotation": 0}
    out = register_remaining(res, np.zeros((2, 240, 320, 3), np.uint8), SfmOptions(), KeyframeOptions(), counts,
                             rotation_first=True)
    assert sorted(calls) == [(0, 1), (1, 0)]
    assert counts == ({"pnp": 1, "rotation": 0} if with_points else {"pnp": 0, "rotation": 0})
    assert bool(out.registered[1]) == bool(with_points)
    if with_points:
        np.testing.assert_allclose(out.cam_to_world[1][:3, 3], T1[:3, 3], atol=0.02)


def test_the_pure_rotation_test_passes_a_turn_and_fails_each_threshold():
    from models.image.motion import is_pure_rotation

    resid = np.r_[np.linspace(0.1, 1.1, 90), np.full(10, 20.0)]  # inliers: median 0.6 px, p90 1.0 px
    rng = np.random.default_rng(0)
    resid = resid[rng.permutation(len(resid))]
    ok = dict(inlier_px=4.0, share=0.7, median_px=1.0, p90_px=2.0, min_inliers=90)
    assert is_pure_rotation(resid, **ok)
    assert not is_pure_rotation(resid, **{**ok, "share": 0.95})  # 90 % inliers
    assert not is_pure_rotation(resid, **{**ok, "inlier_px": 0.5})  # a third of them within 0.5 px
    assert not is_pure_rotation(resid, **{**ok, "median_px": 0.5})
    assert not is_pure_rotation(resid, **{**ok, "p90_px": 0.9})
    assert is_pure_rotation(resid, **{**ok, "p90_px": None, "median_px": 0.6})  # no percentile test
    assert not is_pure_rotation(resid, **{**ok, "min_inliers": 91})
    assert not is_pure_rotation(np.zeros(0), **ok)
    # the outliers are left out of the median and the percentile, not ignored in the share
    assert not is_pure_rotation(np.r_[np.full(60, 0.5), np.full(40, 20.0)], **{**ok, "min_inliers": 0})


def test_a_pose_turned_away_from_what_the_neighbours_matches_show_is_refused():
    res, T1, _, _ = _stepped_pair([0.5, 0.03, 0.15], 6.0, with_points=10)
    opts = KeyframeOptions()
    assert _turn_agrees(res, 1, T1, K, opts, 15)
    flipped = T1.copy()
    flipped[:3, :3] = _rot_y(180.0) @ T1[:3, :3]
    assert not _turn_agrees(res, 1, flipped, K, opts, 15)
    res.registered[0] = False  # no registered neighbour: nothing to test against
    assert _turn_agrees(res, 1, flipped, K, opts, 15)


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        img += cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)


def test_a_pair_that_only_turned_gets_its_rotation_and_no_translation():
    import cv2

    from models.image.pairs import DepthCache, estimate_pairs

    p = _texture()
    R = _rot_y(8.0)
    H = K @ R @ np.linalg.inv(K)  # pixels of p -> pixels of q under X_q = R X_p
    q = cv2.warpPerspective(p, H, (320, 240), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    cache = DepthCache()
    for im in (p, q):
        cache.put(im, np.full((240, 320), 2.0), np.ones((240, 320)), K, K)
    est, reasons = estimate_pairs(p[None], q[None], cache)
    assert bool(np.asarray(est.valid)[0]), reasons
    T = np.asarray(est.T_pq.as_matrix())[0]
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    assert abs(s - 1) < 0.05
    assert np.abs(T[:3, :3] / s - R.T).max() < 0.01
    assert np.abs(T[:3, 3]).max() < 1e-9


def test_a_turning_camera_gets_more_keyframes_and_a_break_keyframes_on_both_sides():
    turns = np.array([2.0, 2.0, 2.0, 2.0, 2.0, 15.0, 15.0, 15.0, 2.0, np.inf, 2.0, 2.0])
    kf = keyframe_indices(13, 3, turns, 12.0).tolist()
    # every 3rd frame while slow, every frame of the 15-degree turns (6, 7, 8), both
    # frames of the unmatched pair (9, 10), the last frame
    assert kf == [0, 3, 6, 7, 8, 9, 10, 12]
    # without turns: the plain rule
    assert keyframe_indices(13, 3, None, 12.0).tolist() == [0, 3, 6, 9, 12]
    assert keyframe_indices(13, 3, np.zeros(12), None).tolist() == [0, 3, 6, 9, 12]


def test_consecutive_turns_measure_the_rotation_between_frames():
    X = _scene(400)
    T1 = np.eye(4)
    T1[:3, :3] = _rot_y(14.0)
    T1[:3, 3] = [0.05, 0.0, 0.0]
    a, b = _project(X, np.eye(4)), _project(X, T1)
    turns = consecutive_turns({(0, 1): (a, b), (1, 2): (a[:5], b[:5])}, K, 3, 15)
    assert abs(turns[0] - 14.0) < 1.5
    assert np.isinf(turns[1])  # too few matches


def test_triangulated_points_grow_the_model_and_a_third_frame_registers_against_them():
    X = _scene(400, seed=7)
    poses = []
    for k, (turn, x) in enumerate([(0.0, 0.0), (6.0, 0.5), (12.0, 1.0)]):
        T = np.eye(4)
        T[:3, :3] = _rot_y(turn)
        T[:3, 3] = [x, 0.0, 0.0]
        poses.append(T)
    uv = [_project(X, T) + np.random.default_rng(10 + k).normal(0, 0.3, (len(X), 2)) for k, T in enumerate(poses)]
    res = SfmResult(registered=np.array([True, True, False]),
                    cam_to_world=np.stack([poses[0], poses[1], np.full((4, 4), np.nan)]), K=K,
                    points=np.zeros((0, 3)), colors=np.zeros((0, 3)), point_error=np.zeros(0),
                    obs_frame=np.zeros(0, np.int64), obs_point=np.zeros(0, np.int64), obs_xy=np.zeros((0, 2)),
                    matches={}, keypoints=[u for u in uv], descriptors=[np.zeros((len(X), 128), np.float32)] * 3)
    kp2pt = {0: np.full(len(X), -1), 1: np.full(len(X), -1)}
    kp2pt[1][:20] = 0  # keypoints that already have a point are left alone
    images = np.full((3, 240, 320, 3), 128, np.uint8)
    m = np.c_[np.arange(len(X)), np.arange(len(X))]
    frames, pts, xy, kps = _triangulate_new(res, kp2pt, 1, 0, m, K, images, KeyframeOptions())
    assert len(res.points) > 300 and not np.isin(np.arange(20), kps[frames == 1]).any()
    # the new points are where the scene is (rows follow the matches kept)
    truth = X[kps[frames == 1]]
    rel = np.linalg.norm(res.points - truth, axis=1) / truth[:, 2]
    assert np.median(rel) < 0.02 and np.percentile(rel, 95) < 0.1
    assert (kp2pt[0] >= 0).sum() == len(res.points)
    # the third camera registers by PnP against the grown model alone
    have = kp2pt[1] >= 0
    have[:20] = False
    got = _pnp(res.points[kp2pt[1][have]], uv[2][have], K, KeyframeOptions(), 15)
    assert got is not None
    np.testing.assert_allclose(got[0][:3, 3], poses[2][:3, 3], atol=0.02)
    # rays that meet at a small angle (a second camera that only turned) add nothing
    res.points = np.zeros((0, 3))
    res.colors, res.point_error = np.zeros((0, 3)), np.zeros(0)
    res.cam_to_world[1] = poses[1].copy()
    res.cam_to_world[1][:3, 3] = 0.0
    res.keypoints[1] = _project(X, res.cam_to_world[1])
    kp2pt = {0: np.full(len(X), -1), 1: np.full(len(X), -1)}
    out = _triangulate_new(res, kp2pt, 1, 0, m, K, images, KeyframeOptions())
    assert len(out[0]) == 0 and len(res.points) == 0


def test_descriptor_matches_are_mutual_ratio_test_nearest_neighbours_as_opencv_finds_them():
    import cv2

    from models.image.pairs import match_descriptors

    rng = np.random.default_rng(0)
    da = rng.normal(size=(300, 128)).astype(np.float32)
    db = rng.normal(size=(280, 128)).astype(np.float32)
    db[:150] = da[:150] + rng.normal(0, 0.3, (150, 128)).astype(np.float32)  # planted matches
    got = {tuple(r) for r in match_descriptors(da, db, 0.8).tolist()}
    bf = cv2.BFMatcher(cv2.NORM_L2)
    back = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(db, da, k=1)}
    ref = {(m.queryIdx, m.trainIdx) for m, n in bf.knnMatch(da, db, k=2)
           if m.distance < 0.8 * n.distance and back[m.trainIdx] == m.queryIdx}
    assert got == ref and len(got) >= 140
    assert {(i, i) for i in range(150)} >= {r for r in got if r[0] < 150}
    assert match_descriptors(da[:1], db, 0.8).shape == (0, 2)


def test_the_turn_between_two_frames_needs_no_room_depth():
    import cv2

    from models.image.motion import rotation_angle_deg
    from models.image.pairs import estimate_turn, estimate_turns

    p = _texture(seed=3)
    R_qp = _rot_y(10.0) @ np.array([[1, 0, 0], [0, np.cos(0.05), -np.sin(0.05)], [0, np.sin(0.05), np.cos(0.05)]])
    q = cv2.warpPerspective(p, K @ R_qp @ np.linalg.inv(K), (320, 240), flags=cv2.INTER_LINEAR)
    R, weight, why = estimate_turn(p, q, K)
    assert why == "" and weight == 1.0 and rotation_angle_deg(R @ R_qp) < 0.3  # R_pq = R_qp^T
    est, reasons = estimate_turns(np.stack([p, p]), np.stack([q, _texture(seed=4)]), K)
    valid = np.asarray(est.valid)
    assert valid.tolist() == [True, False] and "overlap" in reasons[1]
    par = np.asarray(est.T_pq.wxyz_xyz_logs)
    assert np.allclose(par[0, 4:], 0.0) and np.isnan(par[1]).all()
