"""Conversion math and shared plumbing for the front-end adapters.

The first half is pure JAX (no torch): each upstream model's camera and box
conventions turned into the project's (OpenCV camera axes; ``Sim3`` camera-to-room
poses in the frame of the batch's first image; wxyz quaternions; pixel boxes). The
second half is torch-side plumbing that every adapter shares: lazy imports with a
clear error, device resolution, image batches to torch, resizing and normalising.

Facts used (checked against the upstream code)
-----------------------------------------------
- MapAnything ``infer`` returns per view ``cam_quats`` (B, 4) in **xyzw** order and
  ``cam_trans`` (B, 3), the camera-to-world pose (OpenCV axes); ``pts3d``,
  ``pts3d_cam``, ``depth_z``, ``camera_poses`` are already multiplied by
  ``metric_scaling_factor``, which is returned for information.
- VGGT ``pose_enc`` (B, S, 9) is ``[t (3), quat xyzw (4), fov_h, fov_w]`` of the
  **camera-from-world** extrinsic ``[R | t]``; the intrinsics have
  ``fy = (H / 2) / tan(fov_h / 2)``, ``fx = (W / 2) / tan(fov_w / 2)`` and the
  principal point at ``(W / 2, H / 2)``.
- GroundingDINO boxes are ``(cx, cy, w, h)`` normalised by the image width / height.
- Pixel coordinates are integer pixel indices ``(u, v) = (column, row)``, as in
  VGGT's and MapAnything's unprojection.
"""

from __future__ import annotations

import importlib
import warnings
from functools import partial
from typing import Any, Sequence, Tuple

import jax
import numpy as onp
from jax import numpy as jnp
from jaxlie import SO3

from lexisg_jax.protocols import check_images
from lexisg_jax.sim3 import Sim3
from models.errors import ImageSizeError, MissingPackageError, ModelSetupError

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "CLIP_MEAN",
    "CLIP_STD",
    "MAPANYTHING_BUCKETS_518",
    "xyzw_to_wxyz",
    "sim3_from_quat_xyzw",
    "sim3_from_rotation_matrix",
    "relative_to_first",
    "mapanything_poses_to_room",
    "camera_from_world_to_camera_to_world",
    "vggt_extrinsics_to_room",
    "vggt_pose_encoding_to_extrinsics",
    "fov_to_intrinsics",
    "vggt_pose_encoding_to_intrinsics",
    "rescale_reconstruction",
    "unproject_depth",
    "aspect_bucket",
    "vggt_target_size",
    "cxcywh_norm_to_xyxy_pixels",
    "optional_import",
    "resolve_device",
    "images_to_torch",
    "resize_cover_crop",
    "normalize_images",
    "check_image_size",
    "room_point_cloud",
    "assemble_reconstruction",
    "check_templates",
    "text_over_templates",
    "failed_reconstruction",
    "require_keys",
    "to_jax",
]

#: ImageNet statistics (DINOv2 / dino.txt / GroundingDINO / RAM normalisation).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: OpenAI CLIP statistics (OpenCLIP ViT-H-14 laion2b uses these).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

#: MapAnything's fixed (width, height) buckets for the 518 resolution set, patch 14
#: (``mapanything.utils.image.RESOLUTION_MAPPINGS[518]``).
MAPANYTHING_BUCKETS_518: Tuple[Tuple[int, int], ...] = (
    (518, 518),
    (518, 392),
    (518, 336),
    (518, 294),
    (518, 252),
    (518, 168),
    (392, 518),
    (336, 518),
    (294, 518),
    (252, 518),
)


# --- poses ---------------------------------------------------------------------


def xyzw_to_wxyz(quat_xyzw: jax.Array) -> jax.Array:
    """Reorder scalar-last quaternions ``(*, 4)`` to scalar-first (wxyz)."""
    q = jnp.asarray(quat_xyzw)
    return jnp.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def sim3_from_quat_xyzw(quat_xyzw: jax.Array, translation: jax.Array) -> Sim3:
    """A scale-1 ``Sim3`` from xyzw quaternions ``(*, 4)`` (normalised here) and ``(*, 3)``."""
    wxyz = xyzw_to_wxyz(quat_xyzw)
    wxyz = wxyz / jnp.linalg.norm(wxyz, axis=-1, keepdims=True)
    t = jnp.asarray(translation, dtype=wxyz.dtype)
    return Sim3.from_rotation_translation_log_scale(SO3(wxyz=wxyz), t, 0.0)


def sim3_from_rotation_matrix(rotation: jax.Array, translation: jax.Array) -> Sim3:
    """A scale-1 ``Sim3`` from rotation matrices ``(*, 3, 3)`` and translations ``(*, 3)``."""
    rotation = jnp.asarray(rotation)
    return Sim3.from_rotation_translation_log_scale(
        SO3.from_matrix(rotation), jnp.asarray(translation, rotation.dtype), 0.0
    )


@jax.jit
def relative_to_first(poses: Sim3) -> Sim3:
    """Camera-to-world poses ``(F,)`` re-expressed in the frame of camera 0.

    Returns ``T_0^-1 T_f``; entry 0 is set to the exact identity (no round-off).
    """
    first = jax.tree.map(lambda x: x[0], poses)
    rel = first.inverse() @ poses
    params = rel.wxyz_xyz_logs
    ident = jnp.zeros((8,), params.dtype).at[0].set(1.0)
    return Sim3(wxyz_xyz_logs=params.at[0].set(ident))


@jax.jit
def mapanything_poses_to_room(cam_quats_xyzw: jax.Array, cam_trans: jax.Array) -> Sim3:
    """MapAnything camera-to-world poses (xyzw quaternions) -> ``Sim3`` relative to view 0."""
    return relative_to_first(sim3_from_quat_xyzw(cam_quats_xyzw, cam_trans))


def camera_from_world_to_camera_to_world(extrinsics: jax.Array) -> Tuple[jax.Array, jax.Array]:
    """Invert OpenCV extrinsics ``[R | t]`` ``(*, 3, 4)`` (camera-from-world).

    Returns ``(R^T, -R^T t)``: the camera-to-world rotation and camera centre.
    """
    ext = jnp.asarray(extrinsics)
    rot = ext[..., :3, :3]
    t = ext[..., :3, 3]
    rot_t = jnp.swapaxes(rot, -1, -2)
    return rot_t, -jnp.einsum("...ij,...j->...i", rot_t, t)


@jax.jit
def vggt_extrinsics_to_room(extrinsics: jax.Array) -> Sim3:
    """VGGT camera-from-world extrinsics ``(F, 3, 4)`` -> camera-to-room ``Sim3`` (view 0)."""
    rot_wc, t_wc = camera_from_world_to_camera_to_world(extrinsics)
    return relative_to_first(sim3_from_rotation_matrix(rot_wc, t_wc))


@jax.jit
def vggt_pose_encoding_to_extrinsics(pose_enc: jax.Array) -> jax.Array:
    """``[t, quat xyzw, fov_h, fov_w]`` ``(*, 9)`` -> camera-from-world ``[R | t]`` ``(*, 3, 4)``."""
    enc = jnp.asarray(pose_enc)
    wxyz = xyzw_to_wxyz(enc[..., 3:7])
    wxyz = wxyz / jnp.linalg.norm(wxyz, axis=-1, keepdims=True)
    rot = SO3(wxyz=wxyz).as_matrix()
    return jnp.concatenate([rot, enc[..., :3, None]], axis=-1)


@partial(jax.jit, static_argnames=("height", "width"))
def fov_to_intrinsics(fov_h: jax.Array, fov_w: jax.Array, height: int, width: int) -> jax.Array:
    """Pinhole matrices ``(*, 3, 3)`` from field of view (radians), principal point at the centre."""
    fov_h = jnp.asarray(fov_h)
    fy = (height / 2.0) / jnp.tan(fov_h / 2.0)
    fx = (width / 2.0) / jnp.tan(jnp.asarray(fov_w, fov_h.dtype) / 2.0)
    zero = jnp.zeros_like(fx)
    one = jnp.ones_like(fx)
    rows = [
        jnp.stack([fx, zero, zero + width / 2.0], axis=-1),
        jnp.stack([zero, fy, zero + height / 2.0], axis=-1),
        jnp.stack([zero, zero, one], axis=-1),
    ]
    return jnp.stack(rows, axis=-2)


@partial(jax.jit, static_argnames=("image_hw",))
def vggt_pose_encoding_to_intrinsics(pose_enc: jax.Array, image_hw: Tuple[int, int]) -> jax.Array:
    """VGGT pose encoding ``(*, 9)`` -> intrinsics ``(*, 3, 3)`` for images of ``(H, W)``."""
    enc = jnp.asarray(pose_enc)
    return fov_to_intrinsics(enc[..., 7], enc[..., 8], image_hw[0], image_hw[1])


@jax.jit
def rescale_reconstruction(
    poses: Sim3, depth: jax.Array, points: jax.Array, factor: jax.Array | float
) -> Tuple[Sim3, jax.Array, jax.Array]:
    """Change the length unit of a reconstruction by ``factor`` (e.g. to metres).

    Camera centres, depth and points are multiplied by ``factor``; rotations and the
    poses' own scale are unchanged (the conjugation ``S T S^-1`` by the scaling ``S``).
    """
    params = poses.wxyz_xyz_logs
    factor = jnp.asarray(factor, params.dtype)
    new = params.at[..., 4:7].multiply(factor)
    return Sim3(wxyz_xyz_logs=new), depth * factor, points * factor


@jax.jit
def unproject_depth(depth: jax.Array, intrinsics: jax.Array) -> jax.Array:
    """Camera-frame points ``(F, H, W, 3)`` = ``depth * K^-1 [u, v, 1]`` at integer pixels."""
    depth = jnp.asarray(depth)
    k = jnp.asarray(intrinsics, depth.dtype)
    h, w = depth.shape[-2:]
    v, u = jnp.meshgrid(jnp.arange(h, dtype=depth.dtype), jnp.arange(w, dtype=depth.dtype), indexing="ij")
    fx, fy = k[..., 0, 0, None, None], k[..., 1, 1, None, None]
    cx, cy = k[..., 0, 2, None, None], k[..., 1, 2, None, None]
    skew = k[..., 0, 1, None, None]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return jnp.stack([x * depth, y * depth, depth], axis=-1)


# --- image sizes and boxes -------------------------------------------------------


def aspect_bucket(
    width: int, height: int, buckets: Sequence[Tuple[int, int]] = MAPANYTHING_BUCKETS_518
) -> Tuple[int, int]:
    """The ``(W, H)`` bucket whose aspect ratio is nearest ``width / height``."""
    if width <= 0 or height <= 0:
        raise ImageSizeError(f"images: size {width}x{height} is empty; pass real images")
    aspect = width / height
    return min(buckets, key=lambda wh: abs(wh[0] / wh[1] - aspect))


def vggt_target_size(width: int, height: int, mode: str = "crop", size: int = 518, patch: int = 14) -> Tuple[int, int]:
    """VGGT's preprocessing size ``(W, H)``.

    ``crop``: width ``size``, height scaled and rounded to a multiple of ``patch``,
    then centre-cropped to at most ``size``. ``pad``: the long side becomes ``size``,
    the other is rounded to a multiple of ``patch`` (the padding to a square is not
    applied here: the model accepts any multiple of ``patch``).
    """
    if width <= 0 or height <= 0:
        raise ImageSizeError(f"images: size {width}x{height} is empty; pass real images")
    if mode == "crop":
        new_h = int(round(height * (size / width) / patch) * patch)
        return size, max(patch, min(new_h, size))
    if mode == "pad":
        if width >= height:
            return size, max(patch, int(round(height * (size / width) / patch) * patch))
        return max(patch, int(round(width * (size / height) / patch) * patch)), size
    raise ModelSetupError(f"mode: {mode!r} is not 'crop' or 'pad'")


@jax.jit
def cxcywh_norm_to_xyxy_pixels(boxes: jax.Array, width: float, height: float) -> jax.Array:
    """GroundingDINO boxes ``(N, 4)`` normalised ``(cx, cy, w, h)`` -> pixel ``(x0, y0, x1, y1)``."""
    b = jnp.asarray(boxes)
    scale = jnp.asarray([width, height, width, height], b.dtype)
    cx, cy, bw, bh = jnp.moveaxis(b * scale, -1, 0)
    return jnp.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=-1)


def check_image_size(
    name: str, width: int, height: int, expected: Tuple[int, int], hint: str
) -> None:
    """Raise :class:`ImageSizeError` when ``(width, height)`` is not ``expected``."""
    if (width, height) != tuple(expected):
        raise ImageSizeError(
            f"{name}: size {width}x{height} (W x H) is not accepted; resize to "
            f"{expected[0]}x{expected[1]} or {hint}"
        )


# --- torch-side plumbing ---------------------------------------------------------


def optional_import(module: str, install: str, what: str) -> Any:
    """Import ``module`` or raise :class:`MissingPackageError` saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        missing = exc.name or module.split(".")[0]
        raise MissingPackageError(
            f"{what}: Python package `{missing}` is not installed (needed for {module}); "
            f"install it with `{install}`"
        ) from exc


def resolve_device(device: Any) -> Any:
    """A ``torch.device``; CUDA asked for where there is none is an error, not a fallback."""
    from models.bridge import import_torch

    torch = import_torch()
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ModelSetupError(
            f"device: {device!r} asked for, but torch sees no CUDA device; pass device='cpu'"
        )
    return dev


def images_to_torch(images: Any, device: Any, field: str = "images") -> Any:
    """Validated ``(F, H, W, 3)`` images -> torch ``(F, 3, H, W)`` float32 in ``[0, 1]``."""
    from models.bridge import BridgeCopyWarning, jax_to_torch

    arr = check_images(images, field).astype(jnp.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BridgeCopyWarning)
        t = jax_to_torch(arr, name=field)
    return t.permute(0, 3, 1, 2).to(device).contiguous()


def resize_cover_crop(images: Any, size_wh: Tuple[int, int]) -> Any:
    """Resize ``(F, 3, H, W)`` to cover ``size_wh`` keeping the aspect, then centre-crop."""
    from models.bridge import import_torch

    torch = import_torch()
    tw, th = size_wh
    h, w = images.shape[-2:]
    if (w, h) == (tw, th):
        return images
    s = max(tw / w, th / h)
    nw, nh = max(tw, int(round(w * s))), max(th, int(round(h * s)))
    out = torch.nn.functional.interpolate(
        images, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True
    )
    top, left = (nh - th) // 2, (nw - tw) // 2
    return out[..., top : top + th, left : left + tw].clamp(0.0, 1.0)


def normalize_images(images: Any, mean: Sequence[float], std: Sequence[float]) -> Any:
    """``(x - mean) / std`` per channel for ``(F, 3, H, W)``."""
    m = images.new_tensor(mean)[None, :, None, None]
    s = images.new_tensor(std)[None, :, None, None]
    return (images - m) / s



# --- assembling protocol results ---------------------------------------------------


def room_point_cloud(
    poses: Sim3,
    points_cam: jax.Array,
    colors: jax.Array,
    confidence: jax.Array,
    valid: jax.Array,
    stride: int = 1,
) -> Tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Room points from per-pixel camera points ``(F, H, W, 3)``.

    Keeps every ``stride``-th pixel in both directions where ``valid`` (and the
    point is finite), maps it to the room with ``poses[f]``, and returns
    ``(points (P, 3), colors (P, 3), point_frame (P,), point_confidence (P,))``.
    Runs eagerly (the number of points depends on the data).
    """
    if stride < 1:
        raise ModelSetupError(f"point_stride: {stride} must be >= 1")
    sl = (slice(None), slice(None, None, stride), slice(None, None, stride))
    pc = points_cam[sl]
    room = onp.asarray(_to_room(poses, pc))
    f = room.shape[0]
    keep = onp.asarray(valid[sl]) & onp.isfinite(onp.asarray(pc)).all(-1)
    frame = onp.broadcast_to(onp.arange(f, dtype=onp.int32)[:, None, None], keep.shape)
    dtype = room.dtype
    return (
        jnp.asarray(room[keep]),
        jnp.asarray(onp.asarray(colors[sl], dtype)[keep]),
        jnp.asarray(frame[keep]),
        jnp.asarray(onp.asarray(confidence[sl], dtype)[keep]),
    )


@jax.jit
def _to_room(poses: Sim3, points_cam: jax.Array) -> jax.Array:
    """``poses[f].apply`` over ``(F, h, w, 3)`` camera points."""
    f, h, w, _ = points_cam.shape
    return jax.vmap(lambda p, x: p.apply(x.reshape(-1, 3)))(poses, points_cam).reshape(f, h, w, 3)


def failed_reconstruction(frame_ids: jax.Array, height: int, width: int, dtype: Any) -> Any:
    """A :class:`RoomReconstruction` of NaNs (the protocol's way to report a failed call).

    ``poses[0]`` stays the identity; every other float is NaN and the cloud is empty.
    """
    from lexisg_jax.protocols import RoomReconstruction

    f = int(frame_ids.shape[0])
    params = jnp.full((f, 8), jnp.nan, dtype).at[0].set(jnp.zeros((8,), dtype).at[0].set(1.0))
    nan = jnp.full((f, height, width), jnp.nan, dtype)
    return RoomReconstruction(
        frame_ids=frame_ids,
        poses=Sim3(wxyz_xyz_logs=params),
        depth=nan,
        intrinsics=jnp.full((f, 3, 3), jnp.nan, dtype),
        confidence=nan,
        points=jnp.zeros((0, 3), dtype),
        point_colors=jnp.zeros((0, 3), dtype),
        point_frame=jnp.zeros((0,), jnp.int32),
        point_confidence=jnp.zeros((0,), dtype),
    )


def require_keys(outputs: Any, keys: Sequence[str], where: str) -> None:
    """Raise :class:`UpstreamOutputError` naming the first missing key of ``outputs``."""
    from models.errors import UpstreamOutputError

    if not hasattr(outputs, "keys"):
        raise UpstreamOutputError(f"{where}: expected a dict of outputs, got {type(outputs).__name__}")
    for key in keys:
        if key not in outputs:
            raise UpstreamOutputError(
                f"{where}: output key {key!r} missing (got {sorted(outputs.keys())}); "
                "is the upstream package the version this adapter was written for?"
            )


def to_jax(tensor: Any, dtype: Any, name: str) -> jax.Array:
    """Upstream torch output -> JAX (DLPack, no copy where possible), cast to ``dtype``."""
    from models.bridge import BridgeCopyWarning, import_torch, torch_to_jax

    torch = import_torch()
    want = jnp.dtype(dtype)
    if want == jnp.float64 and not jax.config.jax_enable_x64:
        want = jnp.dtype(jnp.float32)  # float64 cannot exist in JAX without x64
    if tensor.is_floating_point() and str(tensor.dtype).removeprefix("torch.") != want.name:
        # Cast on the torch side (cheap, and keeps JAX from compiling a cast per shape).
        tensor = tensor.to(getattr(torch, want.name))
    with warnings.catch_warnings():
        # CUDA -> CPU-only JAX is an expected copy for model outputs; stay quiet.
        warnings.simplefilter("ignore", BridgeCopyWarning)
        return torch_to_jax(tensor.detach(), name=name)


def assemble_reconstruction(
    frame_ids: jax.Array,
    poses: Sim3,
    depth: jax.Array,
    intrinsics: jax.Array,
    confidence: jax.Array,
    points_cam: jax.Array,
    colors: jax.Array,
    valid: jax.Array,
    stride: int,
) -> Any:
    """A :class:`RoomReconstruction` whose cloud is ``points_cam`` moved by ``poses``."""
    from lexisg_jax.protocols import RoomReconstruction

    points, pcol, pframe, pconf = room_point_cloud(poses, points_cam, colors, confidence, valid, stride)
    return RoomReconstruction(
        frame_ids=frame_ids,
        poses=poses,
        depth=depth,
        intrinsics=intrinsics,
        confidence=confidence,
        points=points,
        point_colors=pcol,
        point_frame=pframe,
        point_confidence=pconf,
    )


def check_templates(templates: Sequence[str]) -> Tuple[str, ...]:
    """Prompt templates, each with one ``{}`` for the prompt."""
    if isinstance(templates, str) or not templates or any("{}" not in t for t in templates):
        raise ModelSetupError("templates: each must contain '{}' (e.g. 'a photo of a {}.')")
    return tuple(templates)


def text_over_templates(encode: Any, templates: Sequence[str], prompts: Sequence[str]) -> Any:
    """Mean over templates of unit text embeddings, renormalised: torch ``(P, D)``.

    ``encode(list[str]) -> (P, D)`` embeds filled-in templates.
    """
    from models.bridge import import_torch

    torch = import_torch()
    if isinstance(prompts, str) or len(prompts) == 0:
        raise ModelSetupError("prompts: expected a non-empty sequence of strings")
    total = None
    with torch.no_grad():
        for template in templates:
            feats = encode([template.format(p) for p in prompts]).float()
            feats = feats / feats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            total = feats if total is None else total + feats
    return total / total.norm(dim=-1, keepdim=True).clamp_min(1e-12)
