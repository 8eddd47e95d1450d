"""Renderer: determinism, z-depth, and depth consistency between frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.groundtruth import class_id
from lexisg_jax.synthetic.render import Renderer, look_at
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world

CAM = PinholeCamera.from_fov(64, 48, 90.0)


@pytest.fixture(scope="module")
def scene():
    world = make_world(WorldConfig(seed=5))
    walk = plan_walkthrough(world, WalkthroughConfig(fps=10.0))
    return world, walk, Renderer(world)


def test_same_seed_same_images_bit_for_bit(scene):
    world, walk, renderer = scene
    other = Renderer(make_world(WorldConfig(seed=5)))
    for i in (0, 57, 131, 1239):
        a = renderer.render(CAM, walk.poses_c2w[i])
        b = other.render(CAM, walk.poses_c2w[i])
        for name in ("rgb", "depth", "instance", "semantic"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    diff = renderer.render(CAM, walk.poses_c2w[100]).rgb != renderer.render(CAM, walk.poses_c2w[0]).rgb
    assert diff.mean() > 0.3


def test_outputs_are_complete_and_labelled(scene):
    world, walk, renderer = scene
    f = renderer.render(CAM, walk.poses_c2w[10])
    assert f.rgb.shape == (48, 64, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (48, 64) and f.depth.dtype == np.float64
    # Closed rooms: every ray hits something, and the labels agree with the faces.
    assert (f.depth > 0).all() and (f.instance > 0).all()
    assert np.array_equal(f.instance, world.face_instance[f.face])
    assert np.array_equal(f.semantic, world.face_class[f.face])
    assert f.rgb.std() > 10  # textured, not flat


def test_depth_is_z_depth_not_ray_length(scene):
    world, _, renderer = scene
    room = max((r for r in world.plan.rooms if not r.is_corridor), key=lambda r: r.size.prod())
    hub = world.hubs[room.id]
    eye = np.array([hub[0], hub[1], 1.3])
    pose = look_at(eye, eye + [1.0, 0.0, 0.0])  # facing +x, level
    f = renderer.render(CAM, pose)
    wall_x = room.x1 - world.plan.wall_thickness / 2
    on_wall = (f.semantic == class_id("wall")) & (np.abs(renderer.plane_of(f.face)[0][..., 0]) > 0.999)
    on_wall &= np.isclose(renderer.plane_of(f.face)[1] * np.sign(renderer.plane_of(f.face)[0][..., 0]), wall_x)
    assert on_wall.sum() > 50
    assert np.abs(f.depth[on_wall] - (wall_x - eye[0])).max() < 1e-9
    # Off-centre pixels of that wall are farther along their ray than the z-depth.
    rays = CAM.pixel_rays()
    ray_len = f.depth * np.linalg.norm(rays, axis=-1)
    assert (ray_len[on_wall] - f.depth[on_wall]).max() > 0.1


@pytest.mark.parametrize("gap", [3, 12])
def test_reprojected_depth_matches_other_frame(scene, gap):
    world, walk, renderer = scene
    checked = 0
    for i in (20, 90, 150, 200, 400, 800):
        j = i + gap
        Ti, Tj = walk.poses_c2w[i], walk.poses_c2w[j]
        fi = renderer.render(CAM, Ti)
        rays = CAM.pixel_rays().reshape(-1, 3)
        pts_w = (rays * fi.depth.reshape(-1, 1)) @ Ti[:3, :3].T + Ti[:3, 3]
        pj = (pts_w - Tj[:3, 3]) @ Tj[:3, :3]
        front = pj[:, 2] > 0.05
        uv = CAM.project(pj[front])
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= CAM.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= CAM.height - 1)
        uv, z_expected = uv[inside], pj[front][inside, 2]
        src_tri = fi.face.reshape(-1)[front][inside]
        tri, z = renderer.cast(Tj, CAM.rays_at(uv))
        # Visible in j: frame j's ray at that image point hits the same plane.
        ns, os_ = renderer.plane_of(src_tri)
        nd, od = renderer.plane_of(np.maximum(tri, 0))
        visible = (tri >= 0) & (np.einsum("ij,ij->i", ns, nd) > 1 - 1e-12) & (np.abs(os_ - od) < 1e-9)
        if visible.sum() < 200:
            continue
        checked += 1
        assert np.abs(z[visible] - z_expected[visible]).max() < 1e-3
        # Frame j's depth map is the same cast at its integer pixels, and every
        # back-projected pixel lies on the plane of the triangle it shows.
        fj = renderer.render(CAM, Tj)
        tri_j, z_j = renderer.cast(Tj, CAM.pixel_rays().reshape(-1, 3))
        assert np.array_equal(z_j, fj.depth.reshape(-1)) and np.array_equal(tri_j, fj.face.reshape(-1))
        xw = (rays * z_j[:, None]) @ Tj[:3, :3].T + Tj[:3, 3]
        n, o = renderer.plane_of(tri_j)
        assert np.abs(np.einsum("ij,ij->i", n, xw) - o).max() < 1e-9
    assert checked >= 2


def test_bad_pose_is_refused(scene):
    _, walk, renderer = scene
    pose = walk.poses_c2w[0].copy()
    pose[0, 0] = np.nan
    with pytest.raises(LexisgError, match="pose_c2w"):
        renderer.render(CAM, pose)
    pose = walk.poses_c2w[0].copy()
    pose[:3, :3] *= 2.0
    with pytest.raises(LexisgError, match="rotation"):
        renderer.render(CAM, pose)
    with pytest.raises(LexisgError, match="fx"):
        PinholeCamera(64, 48, -1.0, 50.0, 32.0, 24.0)


def test_camera_scaling_keeps_rays():
    big = PinholeCamera.from_fov(64, 48, 90.0)
    small = big.scaled(0.5)
    # The centre of a 2x2 block of the big image is the small image's pixel centre.
    r_small = small.rays_at(np.array([[3.0, 5.0]]))
    r_big = big.rays_at(np.array([[2 * 3 + 0.5, 2 * 5 + 0.5]]))
    assert np.allclose(r_small, r_big, atol=1e-12)


def test_radial_distortion_and_motion_blur():
    from lexisg_jax.synthetic.floorplan import FloorPlanConfig
    from lexisg_jax.synthetic.sequence import SyntheticSequence
    from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough

    cam = PinholeCamera(64, 48, 40.0, 40.0, 31.5, 23.5, (-0.25, 0.06, 0.001, -0.002))
    rays = cam.pixel_rays()
    v, u = np.mgrid[0:48, 0:64]
    assert np.abs(cam.project(rays) - np.stack([u, v], -1)).max() < 1e-9  # distort o undistort = id
    ideal = PinholeCamera(64, 48, 40.0, 40.0, 31.5, 23.5)
    assert np.abs(rays - ideal.pixel_rays()).max() > 0.05  # the corners do move
    assert cam.to_json()["distortion"] == list(cam.distortion)
    with pytest.raises(LexisgError, match="distortion"):
        PinholeCamera(64, 48, 40.0, 40.0, 31.5, 23.5, (0.1, 0.2, 0.3))
    world = make_world(WorldConfig(seed=2, plan=FloorPlanConfig(n_rooms=3), texture_size=64))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=2, n_frames=60))
    sharp = SyntheticSequence(world, walk, ideal)
    blur = SyntheticSequence(world, walk, ideal, motion_blur=4)
    moving = int(np.argmax(np.linalg.norm(np.diff(walk.poses_c2w[:, :3, 2], axis=0), axis=1))) + 1
    assert np.array_equal(blur.depth(moving), sharp.depth(moving))
    gs, gb = (cv2.Laplacian(s.rgb(moving).mean(-1).astype(np.float32), cv2.CV_32F).var() for s in (sharp, blur))
    assert gb < gs  # averaging over the shutter removes fine detail
