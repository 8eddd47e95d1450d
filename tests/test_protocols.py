"""Front-end protocol dataclasses: shape checks, NaN handling, pytree behaviour."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import (
    CueEncoder,
    InstanceMasks,
    ObjectSegmenter,
    PairEstimate,
    Reconstructor,
    RoomReconstruction,
    check_frame_ids,
    check_images,
)
from lexisg_jax.sim3 import Sim3

F, H, W, P = 3, 4, 5, 10


def _rec(**overrides):
    fields = dict(
        frame_ids=jnp.arange(F) + 7,
        poses=Sim3.identity((F,)),
        depth=jnp.ones((F, H, W)),
        intrinsics=jnp.tile(jnp.eye(3), (F, 1, 1)),
        confidence=jnp.ones((F, H, W)),
        points=jnp.zeros((P, 3)),
        point_colors=jnp.zeros((P, 3)),
        point_frame=jnp.arange(P, dtype=jnp.int32) % F,
        point_confidence=jnp.ones(P),
    )
    fields.update(overrides)
    return RoomReconstruction(**fields)


def _masks(**overrides):
    fields = dict(
        frame_ids=jnp.arange(2),
        masks=jnp.zeros((2, 4, 4), jnp.int32).at[0, 1, 1].set(2).at[1, 0, 0].set(1),
        features=jnp.ones((2, 8)),
        track_ids=jnp.array([5, 6]),
        first_frame=jnp.array([1, 0]),
        scores=jnp.array([0.9, 0.8]),
        labels=("chair", "table"),
    )
    fields.update(overrides)
    return InstanceMasks(**fields)


def test_valid_reconstruction_passes_and_survives_jit_and_vmap():
    rec = _rec()
    assert rec.is_finite() and rec.num_frames == F
    out = jax.jit(lambda r: r)(rec)
    np.testing.assert_array_equal(out.frame_ids, rec.frame_ids)
    stacked = jax.vmap(lambda s: _rec(depth=s * jnp.ones((F, H, W))))(jnp.arange(2.0))
    assert stacked.depth.shape == (2, F, H, W)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(depth=jnp.ones((F, H, W + 1))), r"RoomReconstruction\.confidence.*W = 6"),
        (dict(intrinsics=jnp.ones((F, 3, 4))), r"RoomReconstruction\.intrinsics.*expected 3"),
        (dict(point_frame=jnp.full(P, F)), r"RoomReconstruction\.point_frame\[0\]"),
        (dict(frame_ids=jnp.array([3, 4, 3])), r"frame_ids\[2\]: 3 repeats"),
        (dict(frame_ids=jnp.array([0.0, 1.0, 2.0])), r"frame_ids: dtype float"),
        (dict(poses=Sim3.exp(jnp.full((F, 7), 0.1))), r"poses\[0\]: the first pose"),
        (dict(points=jnp.zeros((P, 2))), r"RoomReconstruction\.points"),
    ],
)
def test_bad_reconstruction_fields_raise_naming_the_field(overrides, match):
    with pytest.raises(LexisgError, match=match):
        _rec(**overrides)


def test_nan_reconstruction_is_representable_and_reported():
    rec = _rec(depth=jnp.ones((F, H, W)).at[1, 2, 3].set(jnp.nan))
    assert not rec.is_finite()
    with pytest.raises(LexisgError, match=r"RoomReconstruction\.depth\[1, 2, 3\]: not finite"):
        rec.check_finite()
    nan_pose = _rec(poses=Sim3(jnp.full((F, 8), jnp.nan)))  # failed model: NaN poses allowed
    with pytest.raises(LexisgError, match=r"poses\[0, 0\]"):
        nan_pose.check_finite()


def test_reanchored_moves_the_room_frame_to_the_first_camera():
    key = jax.random.PRNGKey(3)
    world = Sim3.sample_uniform(key, (F,))
    pts_cam = jax.random.normal(key, (P, 3))
    pts_world = jax.tree.map(lambda x: x[1], world).apply(pts_cam)
    rec = RoomReconstruction.reanchored(
        jnp.arange(F), world, jnp.ones((F, H, W)), jnp.tile(jnp.eye(3), (F, 1, 1)),
        jnp.ones((F, H, W)), pts_world, jnp.zeros((P, 3)), jnp.ones(P, jnp.int32),
        jnp.ones(P),
    )
    np.testing.assert_allclose(rec.poses.wxyz_xyz_logs[0], [1, 0, 0, 0, 0, 0, 0, 0])
    # Frame 1's camera sees the same points: T_r1^-1 p_room == p_cam.
    back = jax.tree.map(lambda x: x[1], rec.poses).inverse().apply(rec.points)
    np.testing.assert_allclose(back, pts_cam, atol=1e-9)


def test_pair_estimate_checks_shapes_and_finiteness_of_valid_pairs():
    ok = PairEstimate(
        T_pq=Sim3(jnp.full((3, 8), jnp.nan).at[:2].set(Sim3.identity((2,)).wxyz_xyz_logs)),
        confidence=jnp.ones(3),
        valid=jnp.array([True, True, False]),
    )
    assert ok.is_finite()  # the NaN pair is marked invalid
    bad = PairEstimate(T_pq=ok.T_pq, confidence=ok.confidence, valid=jnp.ones(3, bool))
    with pytest.raises(LexisgError, match=r"PairEstimate\.T_pq\[2\]: not finite"):
        bad.check_finite()
    with pytest.raises(LexisgError, match=r"PairEstimate\.valid"):
        PairEstimate(T_pq=ok.T_pq, confidence=ok.confidence, valid=jnp.ones(4, bool))
    with pytest.raises(LexisgError, match=r"PairEstimate\.valid: dtype"):
        PairEstimate(T_pq=ok.T_pq, confidence=ok.confidence, valid=jnp.ones(3))


def test_instance_masks_checks_ids_labels_and_frames():
    m = _masks()
    assert m.num_instances == 2 and m.is_finite()
    assert jax.jit(lambda x: x)(m).labels == ("chair", "table")
    with pytest.raises(LexisgError, match=r"InstanceMasks\.masks\[0, 1, 1\]: 3 outside"):
        _masks(masks=jnp.zeros((2, 4, 4), jnp.int32).at[0, 1, 1].set(3))
    with pytest.raises(LexisgError, match=r"InstanceMasks\.labels: 1 labels for K = 2"):
        _masks(labels=("chair",))
    with pytest.raises(LexisgError, match=r"InstanceMasks\.first_frame\[1\]"):
        _masks(first_frame=jnp.array([0, 2]))
    with pytest.raises(LexisgError, match=r"InstanceMasks\.track_ids\[1\]: repeats"):
        _masks(track_ids=jnp.array([4, 4]))
    with pytest.raises(LexisgError, match=r"InstanceMasks\.features\[1, 0\]: not finite"):
        _masks(features=jnp.ones((2, 8)).at[1, 0].set(jnp.inf)).check_finite()


def test_images_and_frame_ids_helpers():
    u8 = jnp.full((2, 3, 3, 3), 255, jnp.uint8)
    out = check_images(u8)
    assert out.dtype == jnp.float32 and float(out.max()) == 1.0
    with pytest.raises(LexisgError, match="empty batch"):
        check_images(jnp.zeros((0, 3, 3, 3)))
    with pytest.raises(LexisgError, match=r"images\[0, 1, 2, 0\]"):
        check_images(jnp.zeros((1, 3, 3, 3)).at[0, 1, 2, 0].set(1.5))
    with pytest.raises(LexisgError, match=r"expected \(F, H, W, 3\)"):
        check_images(jnp.zeros((2, 3, 3)))
    with pytest.raises(LexisgError, match=r"frame_ids\[1\]: -1 is negative"):
        check_frame_ids(np.array([0, -1]), 2)


def test_protocols_are_runtime_checkable():
    class Fake:
        def reconstruct(self, images, frame_ids):
            raise NotImplementedError

        def relative_pose(self, images_p, images_q):
            raise NotImplementedError

    class Enc:
        def encode_images(self, images):
            raise NotImplementedError

        def encode_text(self, prompts):
            raise NotImplementedError

    assert isinstance(Fake(), Reconstructor)
    assert not isinstance(Fake(), CueEncoder)
    assert isinstance(Enc(), CueEncoder)
    assert not isinstance(Enc(), ObjectSegmenter)
