"""VGGT as a :class:`~lexisg_jax.protocols.Reconstructor`.

Upstream: facebookresearch/vggt (package ``vggt``, installed from git). Weights:
``facebook/VGGT-1B`` (non-commercial) or the separately licensed commercial
checkpoint; loaded from a local ``model.pt`` with ``VGGT()`` + ``load_state_dict``.

Conventions converted
---------------------
The forward pass returns ``pose_enc`` ``(B, S, 9)`` = ``[t, quat xyzw, fov_h,
fov_w]`` of **camera-from-world** extrinsics (the opposite of MapAnything's
cam2world). They are inverted to camera-to-world and re-expressed relative to the
first frame; intrinsics come from the field of view with the principal point at
the image centre; depth is ``depth[..., 0]``, confidence ``depth_conf``. Points are
the depth map unprojected with those intrinsics and poses (VGGT's authors find
depth + camera more accurate than its point head). VGGT is not metric: lengths are
in the model's normalised unit unless ``metric_scale`` is given.

Images: width 518, height scaled and rounded to a multiple of 14, centre-cropped to
at most 518 (upstream ``load_and_preprocess_images(mode="crop")``), values in [0, 1].
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Optional, Tuple

import jax
from jax import numpy as jnp

from lexisg_jax.protocols import PairEstimate, RoomReconstruction, check_frame_ids
from lexisg_jax.sim3 import Sim3
from models.adapters._common import (
    check_image_size,
    failed_reconstruction,
    images_to_torch,
    optional_import,
    require_keys,
    rescale_reconstruction,
    resolve_device,
    assemble_reconstruction,
    to_jax,
    unproject_depth,
    vggt_extrinsics_to_room,
    vggt_pose_encoding_to_extrinsics,
    vggt_pose_encoding_to_intrinsics,
    vggt_target_size,
)
from models.adapters._setup import coerce_options, parse_bool, share_gpu_with_torch
from models.bridge import import_torch
from models.errors import ImageSizeError, ModelSetupError, UpstreamOutputError
from models.weights import entry, require_weights

__all__ = ["VGGTReconstructor", "REQUIRED_KEYS"]

#: Output keys of ``VGGT.forward`` this adapter reads.
REQUIRED_KEYS = ("pose_enc", "depth", "depth_conf")
_INSTALL = "pip install git+https://github.com/facebookresearch/vggt"


def _resize_like_upstream(images: Any, mode: str, size: int = 518, patch: int = 14) -> Any:
    """Resize ``(F, 3, H, W)`` as VGGT's preprocessing does (no square padding)."""
    torch = import_torch()
    h, w = images.shape[-2:]
    tw, th = vggt_target_size(w, h, mode, size, patch)
    if mode == "crop":
        full_h = max(patch, int(round(h * (size / w) / patch) * patch))
        out = torch.nn.functional.interpolate(
            images, size=(full_h, tw), mode="bicubic", align_corners=False, antialias=True
        )
        top = (full_h - th) // 2
        return out[..., top : top + th, :].clamp(0.0, 1.0)
    out = torch.nn.functional.interpolate(
        images, size=(th, tw), mode="bicubic", align_corners=False, antialias=True
    )
    return out.clamp(0.0, 1.0)


class VGGTReconstructor:
    """VGGT behind the ``Reconstructor`` protocol.

    Parameters
    ----------
    model:
        A callable with VGGT's forward: ``model(images (S, 3, H, W) or (B, S, 3, H, W))``
        returning ``pose_enc``, ``depth``, ``depth_conf`` (the upstream model or a
        stand-in).
    device, dtype, resize, point_stride:
        As for :class:`~models.adapters.mapanything.MapAnythingReconstructor`.
    mode:
        ``"crop"`` or ``"pad"`` (upstream preprocessing modes).
    amp_dtype:
        ``torch.bfloat16`` / ``torch.float16`` autocast on CUDA (upstream's demo uses
        bf16 on Ampere and newer), or None for float32.
    metric_scale:
        Multiply all lengths by this factor (e.g. a known scale to metres).
    confidence_threshold:
        Drop pixels with ``depth_conf`` below it from the point cloud.
    size, patch:
        Target width (long side in ``pad`` mode) and patch size: 518 and 14 upstream.
    """

    def __init__(
        self,
        model: Any,
        *,
        device: Any = "cpu",
        dtype: Any = jnp.float32,
        resize: bool = True,
        mode: str = "crop",
        point_stride: int = 1,
        amp_dtype: Any = None,
        metric_scale: Optional[float] = None,
        confidence_threshold: float = 0.0,
        size: int = 518,
        patch: int = 14,
    ) -> None:
        if not callable(model):
            raise ModelSetupError("model: not callable; pass a VGGT model")
        self.model = model
        self.device = resolve_device(device)
        self.dtype = dtype
        self.resize = resize
        self.mode = mode
        self.point_stride = int(point_stride)
        self.amp_dtype = amp_dtype
        self.metric_scale = metric_scale
        self.confidence_threshold = confidence_threshold
        self.size, self.patch = int(size), int(patch)
        if self.size % self.patch:
            raise ImageSizeError(f"size: {size} is not a multiple of the patch size {patch}")
        vggt_target_size(518, 392, mode)  # validates mode

    @classmethod
    def from_local(
        cls,
        checkpoint: str | Path,
        *,
        weights: str = "vggt-1b",
        device: Any = "cuda",
        verify_checksum: Any = True,
        **kwargs: Any,
    ) -> "VGGTReconstructor":
        """``VGGT()`` with the state dict of a local ``model.pt`` (checked against the manifest).

        ``kwargs`` go to the constructor; command-line strings are converted.
        """
        share_gpu_with_torch()
        torch = import_torch()
        kwargs = coerce_options(kwargs, bools=("resize",), ints=("point_stride", "size", "patch"),
                                floats=("confidence_threshold",))
        ckpt = require_weights(checkpoint, weights, verify_hash=parse_bool(verify_checksum, "verify_checksum"))
        if entry(weights).adapter != __name__:
            raise ModelSetupError(f"weights: {weights!r} is not a VGGT checkpoint")
        dev = resolve_device(device)
        vggt_mod = optional_import("vggt.models.vggt", _INSTALL, "VGGT")
        model = vggt_mod.VGGT()
        state = torch.load(str(ckpt), map_location="cpu", weights_only=True)
        model.load_state_dict(state)
        model = model.to(dev).eval()
        if "amp_dtype" not in kwargs and dev.type == "cuda":
            major = torch.cuda.get_device_capability(dev)[0]
            kwargs["amp_dtype"] = torch.bfloat16 if major >= 8 else torch.float16
        return cls(model, device=dev, **kwargs)

    def _prepare(self, images: Any, field: str) -> Any:
        imgs = images_to_torch(images, self.device, field)
        h, w = imgs.shape[-2:]
        target = vggt_target_size(w, h, self.mode, self.size, self.patch)
        if not self.resize:
            check_image_size(field, w, h, target, "construct the reconstructor with resize=True")
            return imgs
        return _resize_like_upstream(imgs, self.mode, self.size, self.patch)

    def _forward(self, batch: Any) -> Optional[dict]:
        torch = import_torch()
        autocast = (
            torch.autocast(self.device.type, dtype=self.amp_dtype)
            if self.amp_dtype is not None
            else torch.autocast(self.device.type, enabled=False)
        )
        try:
            with torch.no_grad(), autocast:
                preds = self.model(batch)
        except torch.OutOfMemoryError as exc:
            warnings.warn(f"VGGT ran out of memory ({exc}); returning NaN results")
            return None
        require_keys(preds, REQUIRED_KEYS, "VGGT.forward()")
        return preds

    def _geometry(self, preds: dict, b: int, s: int, hw: Tuple[int, int]) -> Tuple[Any, Any, Any]:
        """torch ``pose_enc (B, S, 9)``, ``depth (B, S, H, W)``, ``depth_conf (B, S, H, W)``."""
        h, w = hw
        enc, depth, conf = preds["pose_enc"], preds["depth"], preds["depth_conf"]
        want = {"pose_enc": (enc, b * s * 9), "depth": (depth, b * s * h * w), "depth_conf": (conf, b * s * h * w)}
        for key, (t, n) in want.items():
            if t.numel() != n:
                raise UpstreamOutputError(
                    f"VGGT.forward: {key} has shape {tuple(t.shape)}, expected {n} values "
                    f"for batch {b}, sequence {s}, image {h}x{w}"
                )
        return enc.reshape(b, s, 9), depth.reshape(b, s, h, w), conf.reshape(b, s, h, w)

    def _jax(self, tensor: Any, key: str) -> jax.Array:
        return to_jax(tensor, self.dtype, f"outputs.{key}")

    def reconstruct(self, images: Any, frame_ids: Any) -> RoomReconstruction:
        """One room batch -> :class:`RoomReconstruction` (poses relative to ``images[0]``)."""
        imgs = self._prepare(images, "images")
        f, _, h, w = imgs.shape
        ids = check_frame_ids(frame_ids, f)
        preds = self._forward(imgs)
        if preds is None:
            return failed_reconstruction(ids, h, w, self.dtype)
        enc_t, depth_t, conf_t = (x[0] for x in self._geometry(preds, 1, f, (h, w)))
        enc, depth, conf = self._jax(enc_t, "pose_enc"), self._jax(depth_t, "depth"), self._jax(conf_t, "depth_conf")
        poses, intr, pts_cam = _room_geometry(enc, depth)
        if self.metric_scale is not None:
            poses, depth, pts_cam = rescale_reconstruction(poses, depth, pts_cam, self.metric_scale)
        colors = self._jax(imgs.permute(0, 2, 3, 1).contiguous(), "images")
        valid = to_jax((depth_t > 0) & (conf_t >= self.confidence_threshold), bool, "outputs.valid")
        return assemble_reconstruction(
            ids, poses, depth, intr, conf, pts_cam, colors, valid, self.point_stride
        )

    def relative_pose(self, images_p: Any, images_q: Any) -> PairEstimate:
        """``T_pq`` of ``M`` pairs in one forward pass (batch ``M``, sequence 2)."""
        torch = import_torch()
        if tuple(images_p.shape) != tuple(images_q.shape):
            raise ImageSizeError(
                f"images_q: shape {tuple(images_q.shape)} differs from images_p "
                f"{tuple(images_p.shape)}; resize both to one size"
            )
        p = self._prepare(images_p, "images_p")
        q = self._prepare(images_q, "images_q")
        m, _, h, w = p.shape
        preds = self._forward(torch.stack([p, q], dim=1))
        if preds is None:
            return PairEstimate(
                T_pq=Sim3(wxyz_xyz_logs=jnp.full((m, 8), jnp.nan, self.dtype)),
                confidence=jnp.zeros((m,), self.dtype),
                valid=jnp.zeros((m,), bool),
            )
        enc_t, _, conf_t = self._geometry(preds, m, 2, (h, w))
        t_pq = _second_relative(self._jax(enc_t, "pose_enc"))
        if self.metric_scale is not None:
            t_pq = Sim3(wxyz_xyz_logs=t_pq.wxyz_xyz_logs.at[:, 4:7].multiply(self.metric_scale))
        valid = jnp.isfinite(t_pq.wxyz_xyz_logs).all(-1)
        return PairEstimate(T_pq=t_pq, confidence=self._jax(conf_t.mean(dim=(1, 2, 3)), "depth_conf"), valid=valid)


@jax.jit
def _room_geometry(enc: jax.Array, depth: jax.Array) -> Tuple[Sim3, jax.Array, jax.Array]:
    """Pose encodings ``(F, 9)`` and depth ``(F, H, W)`` -> room poses, intrinsics, camera points."""
    poses = vggt_extrinsics_to_room(vggt_pose_encoding_to_extrinsics(enc))
    intr = vggt_pose_encoding_to_intrinsics(enc, tuple(depth.shape[-2:]))
    return poses, intr, unproject_depth(depth, intr)


@jax.jit
def _second_relative(enc: jax.Array) -> Sim3:
    """Pose of frame 1 in frame 0's frame for each batch element of ``(M, 2, 9)``."""
    rel = jax.vmap(lambda e: vggt_extrinsics_to_room(vggt_pose_encoding_to_extrinsics(e)))(enc)
    return jax.tree.map(lambda x: x[:, 1], rel)
