"""Object lifting (paper III.F): tracklet association by mask IoU, lifting, poses."""

from __future__ import annotations

import numpy as onp
import pytest
from jax import numpy as jnp

from lexisg_jax.errors import LexisgError
from lexisg_jax.mapper.objects import (
    ObjectConfig,
    associate_tracklets,
    lift_objects,
    mask_iou,
    principal_pose,
)
from lexisg_jax.protocols import InstanceMasks, RoomReconstruction
from lexisg_jax.sim3 import Sim3

H, W = 40, 60
K = onp.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])


def _recon(tx: onp.ndarray, depth: onp.ndarray) -> RoomReconstruction:
    """Frames translated by ``tx`` along x (camera-to-room), fronto-parallel depth."""
    f = len(tx)
    params = onp.zeros((f, 8))
    params[:, 0] = 1.0
    params[:, 4] = tx
    return RoomReconstruction(
        frame_ids=jnp.arange(10, 10 + f, dtype=jnp.int32),
        poses=Sim3(jnp.asarray(params)),
        depth=jnp.asarray(depth),
        intrinsics=jnp.asarray(onp.broadcast_to(K, (f, 3, 3)).copy()),
        confidence=jnp.ones((f, H, W)),
        points=jnp.zeros((1, 3)),
        point_colors=jnp.zeros((1, 3)),
        point_frame=jnp.zeros((1,), jnp.int32),
        point_confidence=jnp.ones((1,)),
    )


def _box_pixels(x0: float, x1: float, y0: float, y1: float, z: float, tx: float):
    """Pixel rectangle of a room-frame square [x0,x1]x[y0,y1] at depth z seen from tx."""
    c0 = int(round(K[0, 0] * (x0 - tx) / z + K[0, 2]))
    c1 = int(round(K[0, 0] * (x1 - tx) / z + K[0, 2]))
    r0 = int(round(K[1, 1] * y0 / z + K[1, 2]))
    r1 = int(round(K[1, 1] * y1 / z + K[1, 2]))
    return slice(r0, r1), slice(c0, c1)


def _scene(split_track: bool):
    """Four frames; object A (a square at z=1.5) and object B (at z=2.5).

    With ``split_track`` object A is tracked as instance 1 in frames 0-1 and as
    instance 3 in frames 2-3 (a lost and re-seeded track)."""
    tx = onp.array([0.0, 0.02, 0.04, 0.06])
    depth = onp.full((4, H, W), 4.0)
    masks = onp.zeros((4, H, W), onp.int32)
    for f, t in enumerate(tx):
        ra, ca = _box_pixels(-0.3, 0.1, -0.2, 0.2, 1.5, t)
        rb, cb = _box_pixels(0.6, 1.0, -0.3, 0.1, 2.5, t)
        depth[f][ra, ca] = 1.5
        depth[f][rb, cb] = 2.5
        masks[f][ra, ca] = 3 if (split_track and f >= 2) else 1
        masks[f][rb, cb] = 2
    n_inst = 3 if split_track else 2
    feats = onp.zeros((n_inst, 4))
    feats[0, 0] = 1.0
    feats[1, 1] = 2.0
    if split_track:
        feats[2, 0] = 1.0
        feats[2, 2] = 1.0
    labels = ("chair", "table", "stool") if split_track else ("chair", "table")
    im = InstanceMasks(
        frame_ids=jnp.arange(10, 14, dtype=jnp.int32),
        masks=jnp.asarray(masks),
        features=jnp.asarray(feats),
        track_ids=jnp.arange(100, 100 + n_inst, dtype=jnp.int32),
        first_frame=jnp.asarray([0, 0, 2][:n_inst], jnp.int32),
        scores=jnp.ones((n_inst,)),
        labels=labels,
    )
    return _recon(tx, depth), im


def test_mask_iou_matches_definition():
    a = onp.zeros((4, 4), onp.int32)
    b = onp.zeros((4, 4), onp.int32)
    a[:2, :2] = 1  # 4 px
    b[:2, :3] = 2  # 6 px, 4 shared with a's instance 1
    iou = mask_iou(a, b, 2)
    assert iou[0, 1] == pytest.approx(4 / 6)
    assert iou[0, 0] == 0 and iou[1, 1] == 0


def test_split_tracklets_are_joined_and_covisible_ones_not():
    _, im = _scene(split_track=True)
    group = associate_tracklets(onp.asarray(im.masks), ObjectConfig())
    assert group.tolist() == [0, 1, 0]
    # The same masks with every instance co-visible in frame 0 can never join.
    masks = onp.asarray(im.masks).copy()
    masks[0, 0, 0] = 3
    group = associate_tracklets(masks, ObjectConfig())
    assert len(set(group.tolist())) == 3


def test_lifted_objects_in_room_frame():
    recon, im = _scene(split_track=True)
    objs = lift_objects(recon, im, ObjectConfig(voxel_size=0.02, min_points=5))
    assert objs.count == 2
    a, b = 0, 1
    assert objs.track_ids[a] == (100, 102) and objs.track_ids[b] == (101,)
    # Object A is the square x in [-0.3, 0.1], y in [-0.2, 0.2] at z = 1.5 (pixel
    # quantisation: 1 px = 3 cm at that depth).
    centroid = objs.poses[a, 4:7]
    onp.testing.assert_allclose(centroid, [-0.1, 0.0, 1.5], atol=0.03)
    onp.testing.assert_allclose(objs.aabb[a, 0], [-0.3, -0.2, 1.5], atol=0.04)
    onp.testing.assert_allclose(objs.aabb[a, 1], [0.1, 0.2, 1.5], atol=0.04)
    onp.testing.assert_allclose(objs.poses[b, 4:7], [0.8, -0.1, 2.5], atol=0.05)
    # Majority label: "chair" tracklet and "stool" tracklet have equal pixel counts
    # up to quantisation; the merged feature is the mean of the unit features.
    assert objs.labels[b] == "table"
    assert objs.labels[a] in ("chair", "stool")
    assert onp.linalg.norm(objs.features, axis=1) == pytest.approx([1.0, 1.0])
    assert objs.features[a, 0] > 0.8 and objs.features[a, 2] > 0.1
    onp.testing.assert_allclose(objs.features[b], [0, 1, 0, 0], atol=1e-12)
    # Points belong to their objects and lie on the planes.
    assert onp.allclose(objs.object_points(a)[:, 2], 1.5)
    assert onp.allclose(objs.object_points(b)[:, 2], 2.5)
    assert objs.num_frames.tolist() == [4, 4]


def test_rotation_of_poses_is_proper_and_follows_principal_axes():
    rng = onp.random.default_rng(0)
    pts = rng.uniform(-1, 1, (500, 3)) * onp.array([2.0, 0.5, 0.1])
    rz = onp.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    centroid, rot, ext = principal_pose(pts @ rz.T + 5.0)
    assert onp.linalg.det(rot) == pytest.approx(1.0)
    onp.testing.assert_allclose(rot.T @ rot, onp.eye(3), atol=1e-12)
    # Longest axis is the rotated x axis (= room y).
    assert abs(rot[:, 0] @ onp.array([0, 1, 0])) > 0.99
    assert ext[0] > ext[1] > ext[2]
    onp.testing.assert_allclose(centroid, 5.0 + (pts @ rz.T).mean(0), atol=1e-12)


def test_masks_at_other_resolution_are_resampled_and_outliers_cut():
    recon, im = _scene(split_track=False)
    big = onp.repeat(onp.repeat(onp.asarray(im.masks), 2, axis=1), 2, axis=2)
    im2 = InstanceMasks(
        frame_ids=im.frame_ids,
        masks=jnp.asarray(big),
        features=im.features,
        track_ids=im.track_ids,
        first_frame=im.first_frame,
        scores=im.scores,
        labels=im.labels,
    )
    depth = onp.asarray(recon.depth).copy()
    ra, ca = _box_pixels(-0.3, 0.1, -0.2, 0.2, 1.5, 0.0)
    depth[0, ra.start, ca.start] = 40.0  # one wild depth outlier on object A
    recon2 = RoomReconstruction(**{**recon.__dict__, "depth": jnp.asarray(depth)})
    objs = lift_objects(recon2, im2, ObjectConfig(voxel_size=0.02, min_points=5))
    assert objs.count == 2
    assert objs.aabb[0, 1, 2] < 1.6  # the outlier at z = 40 was cut


def test_no_shared_frames_is_an_error():
    recon, im = _scene(split_track=False)
    im2 = InstanceMasks(**{**im.__dict__, "frame_ids": jnp.arange(50, 54, dtype=jnp.int32)})
    with pytest.raises(LexisgError, match="masks.frame_ids"):
        lift_objects(recon, im2)


def test_non_finite_reconstruction_is_an_error():
    recon, im = _scene(split_track=False)
    depth = onp.asarray(recon.depth).copy()
    depth[1, 3, 3] = onp.nan
    bad = RoomReconstruction(**{**recon.__dict__, "depth": jnp.asarray(depth)})
    with pytest.raises(LexisgError, match="depth"):
        lift_objects(bad, im)
