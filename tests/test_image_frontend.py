"""Image-only front-end: structure from motion, degenerate motion, plane sweep, protocol."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import warnings

import numpy as np
import pytest
from conftest import shared_file

pytest.importorskip("pycolmap", reason="the image front-end needs the 'image' extra (pycolmap)")

from lexisg_jax.protocols import Reconstructor  # noqa: E402
from models.image.densify import plane_sweep  # noqa: E402
from models.image.motion import check_rotation_only  # noqa: E402
from models.image.reconstructor import (  # noqa: E402
    ImageFrontendConfig,
    ImageFrontendError,
    ImageFrontendWarning,
    ImageReconstructor,
    reconstruct_room,
    registered_frames,
)
from models.image.sfm import camera_matrix  # noqa: E402

K = np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]])


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _project(X: np.ndarray, T_cw: np.ndarray) -> np.ndarray:
    p = (X @ T_cw[:3, :3].T + T_cw[:3, 3]) @ K.T
    return p[:, :2] / p[:, 2:]


def test_camera_matrix_from_intrinsics_or_fov():
    k = camera_matrix(320, 240, (300.0, 310.0, 160.0, 120.0))
    assert k[0, 0] == 300.0 and k[1, 1] == 310.0 and k[1, 2] == 120.0
    k = camera_matrix(320, 240, fov_deg=90.0)
    assert k[0, 0] == pytest.approx(160.0) and k[0, 2] == pytest.approx(159.5)
    with pytest.raises(ValueError, match="fov_deg"):
        camera_matrix(320, 240, fov_deg=200.0)
    with pytest.raises(ValueError, match="intrinsics"):
        camera_matrix(320, 240, (0.0, 1.0, 2.0, 3.0))


def _matches(poses_cw, rng, n=200):
    X = rng.uniform([-2, -1.5, 3], [2, 1.5, 6], (n, 3))
    xs = [_project(X, T) + rng.normal(0, 0.2, (n, 2)) for T in poses_cw]
    return {(a, b): (xs[a], xs[b]) for a in range(len(xs)) for b in range(a + 1, len(xs))}


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_rotation_only_motion_is_detected_and_its_rotations_recovered():
    rng = np.random.default_rng(0)
    c2w = [_T(_rot_y(4.0 * k), np.zeros(3)) for k in range(4)]
    check = check_rotation_only(_matches([np.linalg.inv(T) for T in c2w], rng), K, 4)
    assert check.degenerate and check.kind == "rotation"
    for k in range(4):
        assert np.abs(check.rotations[k] - c2w[k][:3, :3]).max() < 2e-3
    still = check_rotation_only(_matches([np.eye(4)] * 3, rng), K, 3)
    assert still.degenerate and still.kind == "still"
    moving = [np.linalg.inv(_T(_rot_y(2.0 * k), [0.3 * k, 0, 0])) for k in range(3)]
    check = check_rotation_only(_matches(moving, rng), K, 3)
    assert not check.degenerate and check.parallax_px > 2.0


def _textured_plane_views(z: float, shifts, size=(64, 48), seed=0):
    """Views of a random texture on the plane ``Z = z`` from cameras translated by ``shifts``."""
    w, h = size
    k = np.array([[60.0, 0, (w - 1) / 2], [0, 60.0, (h - 1) / 2], [0, 0, 1]])
    rng = np.random.default_rng(seed)
    import cv2

    tex = cv2.GaussianBlur(rng.uniform(0, 1, (4 * h, 4 * w)), (0, 0), 1.5)
    views = []
    for s in shifts:
        # Pixel (u, v) of the camera at s sees the plane point (s + z K^-1 [u, v, 1]);
        # the texture is indexed by plane coordinates at 2 texels per pixel of view 0.
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        X = s[0] + z * (u - k[0, 2]) / k[0, 0]
        Y = s[1] + z * (v - k[1, 2]) / k[1, 1]
        tu = (X / z * k[0, 0] + k[0, 2]) * 2 + w
        tv = (Y / z * k[1, 1] + k[1, 2]) * 2 + h
        views.append(cv2.remap(tex.astype(np.float32), tu.astype(np.float32), tv.astype(np.float32),
                               cv2.INTER_LINEAR))
    return np.stack(views), k


def test_plane_sweep_recovers_the_depth_of_a_textured_plane():
    shifts = [np.zeros(3), np.array([0.2, 0, 0]), np.array([-0.2, 0.05, 0])]
    views, k = _textured_plane_views(2.0, shifts)
    T_nr = np.stack([_T(np.eye(3), -s) for s in shifts[1:]])  # reference camera -> neighbour
    depths = 1.0 / np.linspace(1 / 1.0, 1 / 5.0, 40)
    d, c = plane_sweep(views[0], views[1:], T_nr, np.ones(2, bool), k, depths)
    d, c = np.asarray(d), np.asarray(c)
    inner = (slice(8, -8), slice(12, -12))
    assert np.median(np.abs(d[inner] - 2.0)) < 0.04
    assert np.median(c[inner]) > 0.3
    # Without a usable neighbour there is no evidence: confidence 0 everywhere.
    d0, c0 = plane_sweep(views[0], views[1:], T_nr, np.zeros(2, bool), k, depths)
    assert float(np.asarray(c0).max()) == 0.0


def _room_renders(poses, size=(160, 120)):
    from lexisg_jax.synthetic import FloorPlanConfig, PinholeCamera, Renderer, WorldConfig, make_world

    world = make_world(WorldConfig(seed=1, plan=FloorPlanConfig(n_rooms=3)))
    cam = PinholeCamera.from_fov(size[0], size[1], 70.0)
    room = world.plan.rooms[0]
    centre = np.array([room.center[0], room.center[1], 1.4])
    renderer = Renderer(world)
    frames = []
    for R in poses:
        T = np.eye(4)
        # Camera looking along +x (world), OpenCV axes: z forward, y down.
        base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float).T
        T[:3, :3] = R @ base
        T[:3, 3] = centre
        frames.append(np.asarray(renderer.render(cam, T).rgb))
    return np.stack(frames), cam


@pytest.mark.parametrize("kind", ["still", "rotation"])
def test_degenerate_motion_gives_one_finite_room_with_a_warning(kind):
    steps = [0.0] * 4 if kind == "still" else [0.0, 3.0, 6.0, 9.0]
    rz = lambda d: np.array([[np.cos(np.radians(d)), -np.sin(np.radians(d)), 0],  # noqa: E731
                             [np.sin(np.radians(d)), np.cos(np.radians(d)), 0], [0, 0, 1]])
    images, cam = _room_renders([rz(s) for s in steps])
    cfg = ImageFrontendConfig(intrinsics=(cam.fx, cam.fy, cam.cx, cam.cy))
    with pytest.warns(ImageFrontendWarning, match="still" if kind == "still" else "pure rotation"):
        recon, report = reconstruct_room(images, np.arange(10, 14), cfg)
    assert report.status == kind
    assert recon.is_finite()
    assert np.allclose(np.asarray(recon.poses.translation()), 0.0)
    assert float(np.asarray(recon.confidence).max()) == 0.0
    if kind == "rotation":
        # Recovered yaw of the last frame within a degree of the rendered 9 degrees.
        R = np.asarray(recon.poses.rotation().as_matrix())[-1]
        assert abs(np.degrees(np.arccos((np.trace(R) - 1) / 2)) - 9.0) < 1.0


def test_unmatched_frames_fail_through_the_protocol_channel():
    rng = np.random.default_rng(3)
    noise = rng.integers(0, 255, (3, 96, 128, 3), dtype=np.uint8)
    recon, report = reconstruct_room(noise, np.arange(3), ImageFrontendConfig(fov_deg=70.0))
    assert report.status == "failed" and "too few registered frames" in report.reason
    assert not recon.is_finite() and not registered_frames(recon).any()
    model = ImageReconstructor(ImageFrontendConfig(fov_deg=70.0, on_failure="raise"))
    assert isinstance(model, Reconstructor)
    with pytest.raises(ImageFrontendError, match="too few registered frames: 0 of 3"):
        model.reconstruct(noise, np.arange(3))


def test_importing_the_front_end_keeps_opencv_png_writing_alive(tmp_path):
    """pycolmap imported before cv2 breaks OpenCV's PNG encoder; the module orders them."""
    code = ("import models.image.sfm, cv2, numpy as np; "
            f"cv2.imwrite({str(tmp_path / 'x.png')!r}, np.random.randint(0, 255, (480, 640, 3), "
            "np.uint8).astype(np.uint8)); print('ok')")
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0 and "ok" in out.stdout


def _slambook():
    """The five real RGB-D frames of slambook2 ch5 (RGB, metric depth, camera-to-world poses)."""
    import cv2
    from scipy.spatial.transform import Rotation

    pose_file = shared_file("slambook2", "ch5", "rgbd", "pose.txt")
    root = pose_file.parent
    rgb = np.stack([cv2.cvtColor(cv2.imread(str(root / "color" / f"{i}.png")), cv2.COLOR_BGR2RGB)
                    for i in range(1, 6)])
    depth = np.stack([cv2.imread(str(root / "depth" / f"{i}.pgm"), -1) for i in range(1, 6)]) / 1000.0
    gt = np.loadtxt(pose_file)  # x y z qx qy qz qw, camera-to-world
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.from_quat(gt[:, 3:]).as_matrix()
    T[:, :3, 3] = gt[:, :3]
    return rgb, depth, T


#: The camera of those frames (slambook2 ch5 joinMap: fx, fy, cx, cy; depth in millimetres).
SLAMBOOK_K = (518.0, 519.0, 325.5, 253.5)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


@pytest.mark.slow
def test_real_frames_register_and_agree_with_their_poses_and_depth():
    rgb, depth_gt, T_gt = _slambook()
    cfg = ImageFrontendConfig(intrinsics=SLAMBOOK_K)
    recon, report = reconstruct_room(rgb, np.arange(5), cfg)
    assert report.status == "ok" and registered_frames(recon).all(), report
    T = np.asarray(recon.poses.as_matrix())
    rot, tdir, ratios = [], [], []
    for i in range(5):
        for j in range(i + 1, 5):
            Te, Tg = np.linalg.inv(T[i]) @ T[j], np.linalg.inv(T_gt[i]) @ T_gt[j]
            rot.append(_angle_deg(Te[:3, :3].T @ Tg[:3, :3]))
            a, b = Te[:3, 3], Tg[:3, 3]
            tdir.append(np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))))
            ratios.append(np.linalg.norm(b) / np.linalg.norm(a))
    # Relative rotations within a degree, translation directions within 6 degrees, one
    # scale for all pairs (Sim(3): the spread of metres per room unit stays small).
    assert np.median(rot) < 1.0 and max(rot) < 2.0, rot
    assert np.median(tdir) < 3.0 and max(tdir) < 8.0, tdir
    assert np.std(ratios) / np.mean(ratios) < 0.1, ratios
    # Depth against the sensor's depth after one scale: triangulated pixels within 5 %,
    # densified pixels mostly within 20 %.
    d, c = np.asarray(recon.depth), np.asarray(recon.confidence)
    g = depth_gt  # depth maps come at the input resolution
    sparse, dense = (c >= 1.0) & (g > 0), (d > 0) & (c < 1.0) & (g > 0)
    s = np.median(g[sparse] / d[sparse])
    assert s == pytest.approx(np.mean(ratios), rel=0.1)
    assert np.median(np.abs(d[sparse] * s - g[sparse]) / g[sparse]) < 0.05
    assert np.median(np.abs(d[dense] * s - g[dense]) / g[dense]) < 0.2
    assert dense.sum() > 0.3 * g.size


def test_pairs_without_overlap_or_room_depth_are_invalid():
    from models.image.pairs import DepthCache, estimate_pairs

    rng = np.random.default_rng(5)
    p = rng.integers(0, 255, (2, 96, 128, 3), dtype=np.uint8)
    q = rng.integers(0, 255, (2, 96, 128, 3), dtype=np.uint8)
    est, reasons = estimate_pairs(p, q, DepthCache())
    assert not np.asarray(est.valid).any() and est.is_finite()
    assert all("room depth unknown" in r for r in reasons)
    cache = DepthCache()
    for im in (*p, *q):
        cache.put(im, np.ones((48, 64)), np.ones((48, 64)), K / 2, K)
    est, reasons = estimate_pairs(p, q, cache)
    assert not np.asarray(est.valid).any()
    assert all("too little overlap" in r for r in reasons), reasons
    assert np.isnan(np.asarray(est.T_pq.wxyz_xyz_logs)).all()


@pytest.mark.slow
def test_real_frames_pair_estimate_links_two_rooms_in_sim3():
    """Rooms {0,1,2} and {2,3,4} reconstructed apart (own frames, own scales); the pair
    (1 in the first, 3 in the second) predicts where the shared frame 2 lies in the first."""
    rgb, depth_gt, _ = _slambook()
    model = ImageReconstructor(ImageFrontendConfig(intrinsics=SLAMBOOK_K))
    ra = model.reconstruct(rgb[:3], np.arange(3))
    rb = model.reconstruct(rgb[2:], np.arange(2, 5))
    assert registered_frames(ra).all() and registered_frames(rb).all()
    est = model.relative_pose(rgb[1:2], rgb[3:4])
    assert bool(np.asarray(est.valid)[0]), model.last_pair_reasons
    Ta, Tb = np.asarray(ra.poses.as_matrix()), np.asarray(rb.poses.as_matrix())
    T_pq = np.asarray(est.T_pq.as_matrix())[0]
    pred = Ta[1] @ T_pq @ np.linalg.inv(Tb[1]) @ Tb[0]  # frame 2 in room a, via the pair
    s_pred = np.cbrt(np.linalg.det(pred[:3, :3]))
    # Rotation within 2 degrees, position within 10 % of the distance from frame 0 to 2,
    # and the unit ratio (room a units per room b unit) within 15 % of the true one,
    # from the sensor's metric depth of the shared frame 2 in each room.
    assert _angle_deg(pred[:3, :3] / s_pred @ Ta[2][:3, :3].T) < 2.0
    assert np.linalg.norm(pred[:3, 3] - Ta[2][:3, 3]) < 0.1 * np.linalg.norm(Ta[2][:3, 3])
    g = depth_gt[2]
    metres = []
    for r, k in ((ra, 2), (rb, 0)):
        d, c = np.asarray(r.depth)[k], np.asarray(r.confidence)[k]
        tri = (c >= 1.0) & (d > 0) & (g > 0)
        metres.append(np.median(g[tri] / d[tri]))
    truth = metres[1] / metres[0]
    print(f"unit ratio: pair {s_pred:.3f}, sensor depth {truth:.3f}")
    assert abs(s_pred / truth - 1) < 0.15


@pytest.mark.slow
def test_a_frame_that_does_not_register_is_marked_not_invented():
    rgb, _, _ = _slambook()
    small = np.ascontiguousarray(rgb[:, ::2, ::2])
    noise = np.random.default_rng(0).integers(0, 255, small.shape[1:], dtype=np.uint8)
    images = np.concatenate([noise[None], small[1:]])
    cfg = ImageFrontendConfig(intrinsics=tuple(np.array(SLAMBOOK_K) / 2), densify=False)
    with pytest.warns(ImageFrontendWarning, match=r"1 of 5 frames did not register \(batch indices \[0\]\)"):
        recon, report = reconstruct_room(images, np.arange(5), cfg)
    assert report.status == "ok"
    assert registered_frames(recon).tolist() == [False, True, True, True, True]
    # The room frame is the first registered camera; the unregistered frame has no depth.
    assert np.allclose(np.asarray(recon.poses.as_matrix())[1], np.eye(4), atol=1e-5)
    assert float(np.abs(np.asarray(recon.depth)[0]).max()) == 0.0
    assert float(np.asarray(recon.confidence)[0].max()) == 0.0
    assert (np.asarray(recon.point_frame) >= 1).all()


def test_dense_points_back_project_densified_pixels_into_the_room_frame():
    from models.image.reconstructor import _dense_points

    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    depth = np.full((3, 24, 32), 2.0)
    depth[0, :4] = 0.0  # unknown there
    sparse = np.zeros_like(depth)
    sparse[0, 10, 10] = 2.0  # a triangulated pixel: already a point of the room
    T = np.stack([np.eye(4)] * 3)
    T[1, :3, :3] = _rot_y(90.0)
    T[1, :3, 3] = [1.0, 0.0, 0.0]
    T[2] = np.nan  # did not register
    images = np.full((3, 24, 32, 3), 255, np.uint8)
    pts, cols, frame, conf = _dense_points(images, T, K, depth, np.full_like(depth, 0.5), sparse)
    assert len(pts) == (20 * 32 - 1) + 24 * 32  # frame 0 minus unknown and triangulated pixels, frame 1 whole
    assert set(frame.tolist()) == {0, 1}
    np.testing.assert_allclose(pts[frame == 0, 2], 2.0)  # on the plane z = 2 in front of camera 0
    np.testing.assert_allclose(pts[frame == 1, 0], 1.0 + 2.0, atol=1e-9)  # camera 1 looks along +x
    np.testing.assert_allclose(cols, 1.0)
    np.testing.assert_allclose(conf, 0.5)


def test_densified_frames_are_the_registered_ends_and_spread_between():
    from models.image.reconstructor import _densify_targets

    assert _densify_targets(4, 4, 1) is None  # few frames: all
    all_reg = _densify_targets(24, 4, 1)
    assert np.flatnonzero(all_reg).tolist() == [0, 1, 22, 23]
    reg = np.ones(24, bool)
    reg[:3] = reg[20:] = False  # both batch ends did not register
    out = _densify_targets(24, 4, 1, reg)
    assert np.flatnonzero(out).tolist() == [3, 4, 18, 19] and not (out & ~reg).any()
    few = np.zeros(24, bool)
    few[[5, 9, 11]] = True
    assert np.array_equal(_densify_targets(24, 4, 1, few), few)  # every registered frame


def test_sfm_returns_every_frames_descriptors_beside_its_keypoints():
    """Every frame's descriptors come back from COLMAP's database, one row per keypoint
    (keyframe registration matches new frames against them)."""
    from models.image.sfm import run_sfm

    poses = [_rot_y(a) for a in (0.0, 4.0, 8.0, 12.0)]
    rgb, cam = _room_renders(poses)
    res = run_sfm((rgb * 255).astype(np.uint8) if rgb.dtype != np.uint8 else rgb,
                  camera_matrix(rgb.shape[2], rgb.shape[1], (cam.fx, cam.fy, cam.cx, cam.cy)))
    assert all(len(k) > 50 for k in res.keypoints)
    assert [d.shape for d in res.descriptors] == [(len(k), 128) for k in res.keypoints]
