"""Adapters against stand-ins with the upstream call signatures and output keys.

Each stand-in returns, for a known synthetic camera motion and depth map, what the
upstream model would (its conventions: MapAnything cam2world + xyzw quaternions in an
arbitrary world frame, VGGT camera-from-world pose encodings, GroundingDINO
normalised cxcywh boxes, ...). The adapters must give back the known motion and
depth in the project's conventions (camera-to-room Sim3 relative to the first
image, OpenCV axes, pixel boxes) to 1e-6. Rotations are built with scipy, an
implementation independent of the adapters' own quaternion code.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as onp
import pytest
from jax import numpy as jnp
from scipy.spatial.transform import Rotation

torch = pytest.importorskip("torch", reason="torch is the models extra: pip install torch==2.13.0")

from lexisg_jax.protocols import (  # noqa: E402
    CueEncoder,
    InstanceMasks,
    ObjectSegmenter,
    PairEstimate,
    Reconstructor,
    RoomReconstruction,
)
from models.adapters import _common as C  # noqa: E402
from models.adapters.dinotxt import DinoTxtEncoder  # noqa: E402
from models.adapters.mapanything import InferOptions, MapAnythingReconstructor  # noqa: E402
from models.adapters.openclip import OpenClipEncoder  # noqa: E402
from models.adapters.segmenter import GroundedSam2Segmenter, box_iou, parse_tags  # noqa: E402
from models.adapters.vggt import VGGTReconstructor  # noqa: E402
from models.errors import (  # noqa: E402
    ImageSizeError,
    MissingPackageError,
    MissingWeightsError,
    ModelSetupError,
    UpstreamOutputError,
)

ROOT = Path(__file__).resolve().parents[1]

import upstream_standins as standins  # noqa: E402
from upstream_standins.dinotxt import DINOTxt, Tokenizer, text_vector as _text_vector  # noqa: E402
from upstream_standins.scene import (  # noqa: E402
    ROOM_POSES,
    WORLD,
    apply as _apply,
    cam_points as _cam_points,
    depth as _depth,
    images as _images,
    intrinsics as _intrinsics,
)

# --- MapAnything --------------------------------------------------------------------


@pytest.fixture
def upstream():
    """The upstream stand-in packages importable (``mapanything``, ``sam2``, ...), as in a
    fresh process (global Hydra uninitialised)."""
    with standins.installed() as site:
        yield site


def FakeSam2():  # noqa: N802
    """The stand-in SAM2 video predictor: each object is its prompt box moving (2, 1) px per frame."""
    from sam2.sam2_video_predictor import SAM2VideoPredictor

    return SAM2VideoPredictor(shift=(2, 1))


def FakeMapAnything(scenes, world=WORLD, scale=1.7, dtype=torch.float64):  # noqa: N802
    """The stand-in ``MapAnything`` (upstream's ``infer``) reporting ``scenes`` at ``scale``.

    ``scenes[b][i]`` is the camera-to-room pose of view ``i`` in batch element ``b``;
    poses are reported in the world frame ``world`` (cam2world, xyzw quaternions),
    every other quaternion with a flipped sign (q and -q are the same rotation).
    """
    model = standins.mapanything_model(scenes, scale=scale, dtype=dtype)
    model.world = world
    return model


def test_mapanything_known_motion_to_room_sim3(upstream):
    f, h, w = 3, 42, 56
    imgs = _images(f, h, w)
    fake = FakeMapAnything([list(ROOM_POSES)])
    rec_model = MapAnythingReconstructor(fake, dtype=jnp.float64, buckets=((56, 42),),
                                         options=InferOptions(minibatch_size=4))
    assert isinstance(rec_model, Reconstructor)
    rec, info = rec_model.reconstruct_with_info(jnp.asarray(imgs), jnp.array([5, 9, 12]))
    assert isinstance(rec, RoomReconstruction)
    onp.testing.assert_allclose(onp.asarray(rec.poses.as_matrix()), ROOM_POSES, atol=1e-6)
    onp.testing.assert_allclose(onp.asarray(rec.poses.scale()), 1.0, atol=1e-12)
    for i in range(f):
        expect_depth = _depth(i, h, w)
        expect_depth[0, :3] = 0.0  # upstream zeroes the dense outputs outside its mask
        onp.testing.assert_allclose(onp.asarray(rec.depth[i]), expect_depth, atol=1e-6)
        onp.testing.assert_allclose(onp.asarray(rec.intrinsics[i]), _intrinsics(h, w), atol=1e-6)
    # Points: pixel (u, v) of frame f back-projected with depth and K, moved by the pose.
    pts = onp.asarray(rec.points)
    frames = onp.asarray(rec.point_frame)
    assert pts.shape[0] == f * (h * w - 3)  # the mask drops 3 pixels per frame
    for i in range(f):
        expect = _apply(ROOM_POSES[i], _cam_points(_depth(i, h, w), _intrinsics(h, w)))
        expect = expect.reshape(-1, 3)[3:]
        onp.testing.assert_allclose(pts[frames == i], expect, atol=1e-6)
        onp.testing.assert_allclose(onp.asarray(rec.point_colors)[frames == i],
                                    imgs[i].reshape(-1, 3)[3:], atol=1e-6)
    assert float(info["metric_scaling_factor"]) == pytest.approx(1.7)
    # What the stand-in received: one (1, 3, H, W) dinov2-normalised image per view.
    call = fake.calls[0]
    assert call["minibatch_size"] == 4 and call["memory_efficient_inference"] is True
    got = torch.cat([v["img"] for v in call["views"]]).double()
    mean = torch.tensor(C.IMAGENET_MEAN, dtype=torch.float64)[None, :, None, None]
    std = torch.tensor(C.IMAGENET_STD, dtype=torch.float64)[None, :, None, None]
    onp.testing.assert_allclose((got * std + mean).permute(0, 2, 3, 1).numpy(), imgs, atol=1e-6)
    assert all(v["data_norm_type"] == ["dinov2"] for v in call["views"])


def test_mapanything_float32_and_metric_off(upstream):
    f, h, w = 3, 42, 56
    fake = FakeMapAnything([list(ROOM_POSES)], dtype=torch.float32, scale=2.0)
    model = MapAnythingReconstructor(fake, buckets=((56, 42),), metric=False)
    rec = model.reconstruct(jnp.asarray(_images(f, h, w), jnp.float32), jnp.arange(3))
    assert rec.depth.dtype == jnp.float32
    expect = ROOM_POSES.copy()
    expect[:, :3, 3] /= 2.0
    onp.testing.assert_allclose(onp.asarray(rec.poses.as_matrix()), expect, atol=2e-5)
    onp.testing.assert_allclose(onp.asarray(rec.depth[1])[1:], _depth(1, h, w)[1:] / 2.0, rtol=1e-5)


def test_mapanything_relative_pose_of_pairs(upstream):
    # Pair m: (camera 0 of scene m, camera m + 1); T_pq = T_p^-1 T_q.
    scenes = [[ROOM_POSES[1], ROOM_POSES[2]], [ROOM_POSES[2], ROOM_POSES[0]]]
    fake = FakeMapAnything(scenes)
    model = MapAnythingReconstructor(fake, dtype=jnp.float64, buckets=((56, 42),))
    imgs = jnp.asarray(_images(2, 42, 56))
    est = model.relative_pose(imgs, imgs[::-1])
    assert isinstance(est, PairEstimate) and bool(est.valid.all())
    for m, (p, q) in enumerate(scenes):
        onp.testing.assert_allclose(onp.asarray(est.T_pq.as_matrix()[m]), onp.linalg.inv(p) @ q, atol=1e-6)
    assert est.confidence.shape == (2,) and bool((est.confidence > 1.0).all())
    assert [v["img"].shape[0] for v in fake.calls[0]["views"]] == [2, 2]


def test_mapanything_aspect_bucket_and_image_size_error(upstream):
    assert C.aspect_bucket(640, 480) == (518, 392)
    assert C.aspect_bucket(1920, 1080) == (518, 294)
    assert C.aspect_bucket(480, 640) == (392, 518)
    assert C.aspect_bucket(500, 500) == (518, 518)
    assert all(w % 14 == 0 and h % 14 == 0 for w, h in C.MAPANYTHING_BUCKETS_518)
    fake = FakeMapAnything([list(ROOM_POSES)])
    strict = MapAnythingReconstructor(fake, resize=False)
    with pytest.raises(ImageSizeError) as err:
        strict.reconstruct(jnp.zeros((3, 48, 64, 3)), jnp.arange(3))
    msg = str(err.value)
    assert "64x48" in msg and "518x392" in msg and "resize=True" in msg and "\n" not in msg
    # With resizing the stand-in sees the bucket size, and the result is at that size.
    rec = MapAnythingReconstructor(fake, dtype=jnp.float64).reconstruct(
        jnp.asarray(_images(3, 48, 64)), jnp.arange(3))
    assert fake.calls[-1]["views"][0]["img"].shape == (1, 3, 392, 518)
    assert rec.depth.shape == (3, 392, 518)
    onp.testing.assert_allclose(onp.asarray(rec.poses.as_matrix()), ROOM_POSES, atol=1e-6)


def test_out_of_memory_gives_a_non_finite_result_not_an_exception():
    class Oom:
        def infer(self, views, **kw):
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")

    model = MapAnythingReconstructor(Oom(), buckets=((56, 42),))
    with pytest.warns(UserWarning, match="out of memory"):
        rec = model.reconstruct(jnp.asarray(_images(3, 42, 56)), jnp.array([3, 4, 5]))
    assert not rec.is_finite() and rec.depth.shape == (3, 42, 56)
    onp.testing.assert_array_equal(onp.asarray(rec.poses.wxyz_xyz_logs[0]), [1, 0, 0, 0, 0, 0, 0, 0])
    with pytest.warns(UserWarning, match="out of memory"):
        est = model.relative_pose(jnp.zeros((2, 42, 56, 3)), jnp.zeros((2, 42, 56, 3)))
    assert not bool(est.valid.any())


def test_mapanything_missing_output_key_is_named(upstream):
    fake = FakeMapAnything([list(ROOM_POSES)])
    infer = fake.infer

    def broken(views, **options):
        out = infer(views, **options)
        for o in out:
            del o["cam_quats"]
        return out

    fake.infer = broken
    model = MapAnythingReconstructor(fake, buckets=((56, 42),))
    with pytest.raises(UpstreamOutputError, match="'cam_quats' missing"):
        model.reconstruct(jnp.asarray(_images(3, 42, 56)), jnp.arange(3))


def test_mapanything_setup_errors_say_what_to_do(tmp_path):
    missing = tmp_path / "model.safetensors"
    with pytest.raises(MissingWeightsError) as err:
        MapAnythingReconstructor.from_local(tmp_path / "train.yaml", missing, device="cpu")
    msg = str(err.value)
    assert "huggingface.co/facebook/map-anything" in msg and "CC-BY-NC" in msg and "\n" not in msg
    with pytest.raises(MissingWeightsError, match="Apache-2.0"):
        MapAnythingReconstructor.from_local(tmp_path / "t.yaml", missing, weights="mapanything-apache")
    missing.write_bytes(b"not really weights")
    (tmp_path / "train.yaml").write_text("model: {}\n")
    if _has("mapanything"):
        pytest.skip("mapanything is installed here; the missing-package path cannot be shown")
    with pytest.raises(MissingPackageError) as err:
        MapAnythingReconstructor.from_local(tmp_path / "train.yaml", missing, device="cpu")
    assert "pip install git+https://github.com/facebookresearch/map-anything" in str(err.value)
    assert "\n" not in str(err.value)


def _dinov2_hub(folder):
    from models.adapters.mapanything import _local_dinov2_hub

    return _local_dinov2_hub(torch, str(folder))


def test_dinov2_hub_load_is_redirected_to_the_local_clone(tmp_path):
    with pytest.raises(ModelSetupError, match="clone https://github.com/facebookresearch/dinov2"):
        with _dinov2_hub(tmp_path):
            pass
    (tmp_path / "hubconf.py").write_text(
        "def dinov2_vitl14(pretrained=True, **kw):\n    return ('local', pretrained)\n"
    )
    with _dinov2_hub(tmp_path):
        got = torch.hub.load("facebookresearch/dinov2", "dinov2_vitl14", pretrained=True)
    assert got == ("local", False)
    assert torch.hub.load.__name__ == "load" and torch.hub.load.__module__ == "torch.hub"


# --- VGGT -----------------------------------------------------------------------------


class FakeVGGT(torch.nn.Module):
    """VGGT's forward: images (S, 3, H, W) or (B, S, 3, H, W) -> dict of predictions."""

    def __init__(self, scenes, world=WORLD, dtype=torch.float64):
        super().__init__()
        self.scenes, self.world, self.dtype = scenes, world, dtype
        self.inputs = []

    def forward(self, images, query_points=None):
        self.inputs.append(images)
        if images.ndim == 4:
            images = images[None]
        b, s, _, h, w = images.shape
        k = _intrinsics(h, w, centred=True)
        enc, depth, conf, wp = [], [], [], []
        for j in range(b):
            for i in range(s):
                cam_from_world = onp.linalg.inv(self.world @ self.scenes[j][i])
                q = Rotation.from_matrix(cam_from_world[:3, :3]).as_quat()  # xyzw
                fov_h = 2 * onp.arctan((h / 2) / k[1, 1])
                fov_w = 2 * onp.arctan((w / 2) / k[0, 0])
                enc.append(onp.concatenate([cam_from_world[:3, 3], q, [fov_h, fov_w]]))
                d = _depth(i + j, h, w)
                depth.append(d[..., None])
                conf.append(1.0 + d)
                wp.append(_apply(self.world @ self.scenes[j][i], _cam_points(d, k)))
        t = lambda x, *shape: torch.tensor(onp.stack(x)).to(self.dtype).reshape(b, s, *shape)  # noqa: E731
        return {"pose_enc": t(enc, 9), "depth": t(depth, h, w, 1), "depth_conf": t(conf, h, w),
                "world_points": t(wp, h, w, 3), "world_points_conf": t(conf, h, w), "images": images}


def test_vggt_camera_from_world_to_room_sim3():
    f, h, w = 3, 42, 56
    fake = FakeVGGT([list(ROOM_POSES)])
    model = VGGTReconstructor(fake, dtype=jnp.float64, point_stride=7, size=56)
    assert isinstance(model, Reconstructor)
    imgs = _images(f, h, w)
    rec = model.reconstruct(jnp.asarray(imgs), jnp.array([0, 4, 8]))
    assert fake.inputs[0].shape == (3, 3, 42, 56)
    onp.testing.assert_allclose(fake.inputs[0].permute(0, 2, 3, 1).double().numpy(), imgs, atol=1e-6)
    onp.testing.assert_allclose(onp.asarray(rec.poses.as_matrix()), ROOM_POSES, atol=1e-6)
    k = _intrinsics(h, w, centred=True)
    onp.testing.assert_allclose(onp.asarray(rec.intrinsics), onp.broadcast_to(k, (3, 3, 3)), atol=1e-6)
    for i in range(f):
        onp.testing.assert_allclose(onp.asarray(rec.depth[i]), _depth(i, h, w), atol=1e-6)
        onp.testing.assert_allclose(onp.asarray(rec.confidence[i]), 1.0 + _depth(i, h, w), atol=1e-6)
        expect = _apply(ROOM_POSES[i], _cam_points(_depth(i, h, w), k))[::7, ::7].reshape(-1, 3)
        onp.testing.assert_allclose(onp.asarray(rec.points)[onp.asarray(rec.point_frame) == i], expect, atol=1e-6)


def test_vggt_pairs_metric_scale_and_sizes():
    scenes = [[ROOM_POSES[0], ROOM_POSES[2]], [ROOM_POSES[1], ROOM_POSES[2]]]
    fake = FakeVGGT(scenes)
    model = VGGTReconstructor(fake, dtype=jnp.float64, metric_scale=3.0, size=56, amp_dtype=torch.bfloat16)
    imgs = jnp.asarray(_images(2, 60, 80))  # resized to 56 x 42
    est = model.relative_pose(imgs, imgs)
    assert fake.inputs[0].shape == (2, 2, 3, 42, 56)
    for m, (p, q) in enumerate(scenes):
        expect = onp.linalg.inv(p) @ q
        expect[:3, 3] *= 3.0
        onp.testing.assert_allclose(onp.asarray(est.T_pq.as_matrix()[m]), expect, atol=1e-6)
    # 640x480 -> width 518, height round(480 * 518 / 640 / 14) * 14 = 392.
    assert C.vggt_target_size(640, 480) == (518, 392)
    assert C.vggt_target_size(480, 640) == (518, 518)  # cropped to 518
    assert C.vggt_target_size(480, 640, "pad") == (392, 518)
    with pytest.raises(ImageSizeError, match="518x392"):
        VGGTReconstructor(fake, resize=False).reconstruct(jnp.zeros((2, 480, 640, 3)), jnp.arange(2))


def test_vggt_missing_weights_and_package(tmp_path):
    with pytest.raises(MissingWeightsError) as err:
        VGGTReconstructor.from_local(tmp_path / "model.pt", device="cpu")
    assert "facebook/VGGT-1B" in str(err.value) and "non-commercial" in str(err.value)
    (tmp_path / "model.pt").write_bytes(b"x")
    if _has("vggt"):
        pytest.skip("vggt is installed here")
    with pytest.raises(MissingPackageError, match="facebookresearch/vggt"):
        VGGTReconstructor.from_local(tmp_path / "model.pt", device="cpu")


def test_pose_conversions_are_inverse_conventions():
    # MapAnything cam2world and VGGT camera-from-world of the same motion agree.
    cw = onp.stack([WORLD @ p for p in ROOM_POSES])
    q = Rotation.from_matrix(cw[:, :3, :3]).as_quat()
    a = C.mapanything_poses_to_room(jnp.asarray(q), jnp.asarray(cw[:, :3, 3]))
    b = C.vggt_extrinsics_to_room(jnp.asarray(onp.linalg.inv(cw)[:, :3, :]))
    onp.testing.assert_allclose(onp.asarray(a.as_matrix()), onp.asarray(b.as_matrix()), atol=1e-9)
    onp.testing.assert_allclose(onp.asarray(a.as_matrix()), ROOM_POSES, atol=1e-9)
    # Using the camera-from-world extrinsics as if they were cam2world is wrong.
    c = C.vggt_extrinsics_to_room(jnp.asarray(cw[:, :3, :]))
    assert onp.abs(onp.asarray(c.as_matrix()) - ROOM_POSES).max() > 1e-2


def test_rescale_conjugates_by_the_scaling():
    poses = C.sim3_from_rotation_matrix(jnp.asarray(ROOM_POSES[:, :3, :3]), jnp.asarray(ROOM_POSES[:, :3, 3]))
    pts = jnp.ones((3, 5, 3))
    p2, d2, x2 = C.rescale_reconstruction(poses, jnp.ones((3, 4, 4)), pts, 2.5)
    s = onp.diag([2.5, 2.5, 2.5, 1.0])
    expect = s @ ROOM_POSES @ onp.linalg.inv(s)
    onp.testing.assert_allclose(onp.asarray(p2.as_matrix()), expect, atol=1e-12)
    assert float(d2[0, 0, 0]) == 2.5 and float(x2[0, 0, 0]) == 2.5


# --- cue encoders ----------------------------------------------------------------------


class FakeTokenizer(Tokenizer):
    """dino.txt's ``tokenize``; open_clip's tokenizer is called directly."""

    def __call__(self, texts, context_length=77):
        return self.tokenize(texts, context_length)


def test_dinotxt_image_text_and_patch_space():
    FakeDinoTxt = DINOTxt  # noqa: N806  (the upstream stand-in, 3-tuple patch tokens)
    enc = DinoTxtEncoder(FakeDinoTxt(), FakeTokenizer(), dtype=jnp.float64, image_size=32,
                         templates=("a photo of a {}.", "{}"))
    assert isinstance(enc, CueEncoder)
    imgs = _images(2, 32, 32)
    feats = onp.asarray(enc.encode_images(jnp.asarray(imgs)))
    assert feats.shape == (2, 2048)
    norm = (imgs - onp.array(C.IMAGENET_MEAN)) / onp.array(C.IMAGENET_STD)
    onp.testing.assert_allclose(feats[:, :1024], 0.25, atol=1e-12)
    onp.testing.assert_allclose(feats[:, 1024:1027], norm.mean(axis=(1, 2)), atol=1e-6)
    patches = onp.asarray(enc.encode_patches(jnp.asarray(imgs)))
    assert patches.shape == (2, 2, 2, 1024)
    onp.testing.assert_allclose(patches[1, 0, 1, :3], norm[1, :16, 16:, :].mean(axis=(0, 1)), atol=1e-6)
    # Text: per-template unit vectors averaged, renormalised; patch space = second half.
    tok = FakeTokenizer()
    raw = [torch.stack([_text_vector(t, 2048) for t in tok.tokenize([tpl.format(p) for p in ["sofa", "sink"]])])
           for tpl in ("a photo of a {}.", "{}")]

    def avg(parts):
        parts = [x / x.norm(dim=-1, keepdim=True) for x in parts]
        m = sum(parts) / len(parts)
        return (m / m.norm(dim=-1, keepdim=True)).numpy()

    onp.testing.assert_allclose(onp.asarray(enc.encode_text(["sofa", "sink"])), avg(raw), atol=1e-6)
    onp.testing.assert_allclose(onp.asarray(enc.encode_text_patch_space(["sofa", "sink"])),
                                avg([r[:, 1024:] for r in raw]), atol=1e-6)
    with pytest.raises(ImageSizeError, match="multiple of 16"):
        DinoTxtEncoder(FakeDinoTxt(), FakeTokenizer(), image_size=30)


class FakeClip:
    """open_clip's ``encode_image`` / ``encode_text``: image feature = channel means."""

    def __init__(self):
        self.images = []

    def encode_image(self, x, normalize=False):
        self.images.append(x)
        return torch.cat([x.double().mean(dim=(2, 3)), torch.ones(x.shape[0], 1, dtype=torch.float64)], -1)

    def encode_text(self, tokens, normalize=False):
        return torch.stack([_text_vector(t, 4) for t in tokens])


def test_openclip_images_crops_and_text():
    clip = FakeClip()
    enc = OpenClipEncoder(clip, FakeTokenizer(), dtype=jnp.float64, image_size=16)
    assert isinstance(enc, CueEncoder)
    imgs = onp.zeros((1, 32, 48, 3))
    imgs[0, 8:24, 16:32] = [0.9, 0.5, 0.1]  # a coloured square
    feats = onp.asarray(enc.encode_crops(imgs[0], onp.array([[16.0, 8.0, 32.0, 24.0]]), pad=0.0))
    expect = (onp.array([0.9, 0.5, 0.1]) - onp.array(C.CLIP_MEAN)) / onp.array(C.CLIP_STD)
    onp.testing.assert_allclose(feats[0, :3], expect, atol=1e-5)
    assert clip.images[-1].shape == (1, 3, 16, 16)
    full = onp.asarray(enc.encode_images(jnp.asarray(imgs)))
    assert full.shape == (1, 4) and clip.images[-1].shape == (1, 3, 16, 16)
    t = onp.asarray(enc.encode_text(["chair"]))
    onp.testing.assert_allclose(onp.linalg.norm(t, axis=-1), 1.0, atol=1e-9)


def test_openclip_untrained_network_end_to_end():
    if not _has("open_clip"):
        pytest.skip("open_clip_torch is not installed (it needs a torchvision built for torch 2.13)")
    enc = OpenClipEncoder.untrained("RN50", device="cpu")
    out = enc.encode_images(jnp.asarray(_images(1, 64, 64)))
    assert out.shape == (1, 1024) and bool(jnp.isfinite(out).all())


# --- segmenter ---------------------------------------------------------------------


class FakeRam:
    def __init__(self, tags):
        self.tags, self.inputs = tags, []

    def generate_tag(self, image):
        self.inputs.append(image)
        return [self.tags], ["(chinese tags)"]


class FakeDetector:
    """GroundingDINO ``predict``: boxes normalised cxcywh for the caption's objects."""

    def __init__(self, per_call):
        self.per_call, self.calls = per_call, []

    def __call__(self, model, image, caption, box_threshold, text_threshold, device="cuda", remove_combined=False):
        self.calls.append((tuple(image.shape), caption, box_threshold, text_threshold))
        boxes, scores, phrases = self.per_call[len(self.calls) - 1]
        return torch.tensor(boxes, dtype=torch.float64), torch.tensor(scores), list(phrases)


class FakeCropEncoder:
    def __init__(self):
        self.calls = []

    def encode_crops(self, image, boxes):
        self.calls.append((image.shape, onp.asarray(boxes)))
        return onp.asarray(boxes, onp.float32)[:, :2] / 100.0


def test_segmenter_boxes_masks_and_tracklets(upstream):
    f, h, w = 4, 60, 80
    imgs = jnp.asarray(_images(f, h, w))
    # Frame 0: a chair and a table; frame 2: the chair again (tracked) and a new lamp.
    det = FakeDetector([
        ([[0.25, 0.25, 0.2, 0.2], [0.7, 0.6, 0.3, 0.2]], [0.9, 0.6], ["chair", "table"]),
        ([[0.25 + 4 / 80, 0.25 + 2 / 60, 0.2, 0.2], [0.5, 0.9, 0.1, 0.1]], [0.8, 0.7], ["chair", "lamp"]),
    ])
    sam, crops = FakeSam2(), FakeCropEncoder()
    seg = GroundedSam2Segmenter(FakeRam("chair | table | room | chair"), object(), det, sam,
                                feature_encoder=crops, detect_every=2, exclude_tags=("room",))
    assert isinstance(seg, ObjectSegmenter)
    out = seg.segment(imgs, jnp.array([10, 11, 12, 13]))
    assert isinstance(out, InstanceMasks)
    assert det.calls[0][1] == "chair . table ." and det.calls[0][0] == (3, 800, 1067)
    assert out.labels == ("chair", "table", "lamp")
    onp.testing.assert_array_equal(onp.asarray(out.first_frame), [0, 0, 2])
    onp.testing.assert_array_equal(onp.asarray(out.track_ids), [1, 2, 3])
    onp.testing.assert_allclose(onp.asarray(out.scores), [0.9, 0.6, 0.7], atol=1e-6)
    # Boxes handed to SAM2 are pixel xyxy of the normalised cxcywh boxes.
    onp.testing.assert_allclose(sam.prompts[1][1], [12.0, 9.0, 28.0, 21.0], atol=1e-6)
    onp.testing.assert_allclose(sam.prompts[3][1], [36.0, 51.0, 44.0, 57.0], atol=1e-6)
    assert sam.passes[-2:] == [(0, False), (2, True)]
    # Masks: each object's moving box, larger id winning overlaps (larger logit).
    masks = onp.asarray(out.masks)
    for t in range(f):
        expect = onp.zeros((h, w), onp.int32)
        for oid in (1, 2, 3):
            x0, y0, x1, y1 = sam.box_at(oid, t).round().astype(int)
            expect[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = oid
        onp.testing.assert_array_equal(masks[t], expect)
    onp.testing.assert_allclose(onp.asarray(out.features),
                                onp.array([[0.12, 0.09], [0.44, 0.30], [0.36, 0.51]]), atol=1e-6)


def test_segmenter_no_tags_gives_empty_instances(upstream):
    seg = GroundedSam2Segmenter(FakeRam(""), object(), FakeDetector([]), FakeSam2())
    out = seg.segment(jnp.asarray(_images(2, 20, 30)), jnp.array([0, 1]))
    assert out.num_instances == 0 and int(out.masks.max()) == 0


def test_box_helpers():
    boxes = C.cxcywh_norm_to_xyxy_pixels(jnp.array([[0.5, 0.5, 1.0, 1.0], [0.1, 0.2, 0.1, 0.2]]), 640, 480)
    onp.testing.assert_allclose(onp.asarray(boxes), [[0, 0, 640, 480], [32, 48, 96, 144]], atol=1e-9)
    assert box_iou(onp.array([[0, 0, 2, 2]]), onp.array([[1, 1, 3, 3], [5, 5, 6, 6]])).tolist() == [[1 / 7, 0.0]]
    assert parse_tags(" sofa | lamp|sofa | Room ", exclude=("room",)) == ["sofa", "lamp"]


def test_segmenter_missing_weights_names_file_and_licence(tmp_path):
    with pytest.raises(MissingWeightsError) as err:
        GroundedSam2Segmenter.from_local(
            ram_checkpoint=tmp_path / "ram.pth", groundingdino_config=tmp_path / "cfg.py",
            groundingdino_checkpoint=tmp_path / "gd.pth", sam2_config="configs/sam2.1/sam2.1_hiera_l.yaml",
            sam2_checkpoint=tmp_path / "sam.pt", device="cpu")
    assert "ram_plus_swin_large_14m.pth" in str(err.value) and "Apache-2.0" in str(err.value)


# --- packaging ----------------------------------------------------------------------


def _has(module):
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_importing_models_does_not_import_torch():
    code = (
        "import sys, models, models.bridge, models.weights, models.adapters.mapanything, "
        "models.adapters.vggt, models.adapters.dinotxt, models.adapters.openclip, "
        "models.adapters.segmenter; print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_front_end_names_resolve_to_classes_of_their_protocol():
    import importlib

    from lexisg_jax import protocols
    from models.adapters import FRONT_ENDS, load_front_end

    for name, (role, target) in FRONT_ENDS.items():
        module, cls = target.split(":")
        klass = getattr(importlib.import_module(module), cls)
        assert hasattr(klass, "from_local"), name
        proto = getattr(protocols, role)
        methods = [m for m, v in vars(proto).items() if callable(v) and not m.startswith("_")]
        assert methods and all(callable(getattr(klass, m, None)) for m in methods), name
    with pytest.raises(ModelSetupError, match="unknown name 'sam3'"):
        load_front_end("sam3")
    with pytest.raises(MissingWeightsError, match="VGGT-1B"):
        load_front_end("vggt", "/nonexistent/model.pt", device="cpu")
