"""MapAnything as a :class:`~lexisg_jax.protocols.Reconstructor`.

Upstream: facebookresearch/map-anything (package ``mapanything``, code Apache-2.0;
weights ``facebook/map-anything`` CC-BY-NC-4.0 or ``facebook/map-anything-apache``
Apache-2.0). Built from local files only (:meth:`MapAnythingReconstructor.from_local`)
through upstream's ``initialize_mapanything_local``, as its offline script does:
``configs/train.yaml`` of a mapanything checkout with the overrides
:data:`LOCAL_OVERRIDES` (the config's ``model_str`` is ``???`` without
``model=mapanything``), ``model_str="mapanything"``, the checkpoint's ``config.json``
and ``model.safetensors``, loaded strictly (upstream defaults to ``strict=False``,
which would keep random weights for keys the file lacks). The DINOv2 encoder's
``torch.hub.load`` code fetch is redirected to a local clone of
facebookresearch/dinov2 (or a pre-filled hub cache), with DINOv2's own weight download
switched off (the checkpoint holds them). Upstream leaves the global Hydra instance
initialised on its configs; the SAM2 segmenter re-initialises it on its own.

Conventions converted
---------------------
``infer`` returns per view ``cam_quats`` (xyzw) and ``cam_trans``: camera-to-world
poses, OpenCV axes, in the world frame of the model (view 0 when no poses are
input). They become ``Sim3`` camera-to-room poses relative to view 0
(``T_0^-1 T_f``), so the result holds whatever world frame the model used. Depth is
``depth_z``; points are ``pts3d_cam`` mapped by those poses. All geometry comes
back metric: upstream has already multiplied it by ``metric_scaling_factor`` (shape
``(B, 1)`` from its scale head), which :meth:`reconstruct_with_info` reports as a
scalar (``metric=False`` divides it out again).

Images are resized (cover, then centre crop) to the 518 aspect bucket nearest their
aspect ratio, patch 14; ``resize=False`` makes a size that is not a bucket an error.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import jax
from jax import numpy as jnp

from lexisg_jax.protocols import PairEstimate, RoomReconstruction, check_frame_ids
from lexisg_jax.sim3 import Sim3
from models.adapters._common import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    MAPANYTHING_BUCKETS_518,
    aspect_bucket,
    check_image_size,
    failed_reconstruction,
    images_to_torch,
    mapanything_poses_to_room,
    normalize_images,
    optional_import,
    require_keys,
    rescale_reconstruction,
    resize_cover_crop,
    resolve_device,
    assemble_reconstruction,
    to_jax,
)
from models.adapters._setup import (
    coerce_options,
    merge_overrides,
    offline_hubs,
    parse_bool,
    parse_overrides,
    share_gpu_with_torch,
    state_dict_summary,
)
from models.bridge import import_torch
from models.errors import ImageSizeError, ModelSetupError, UpstreamOutputError
from models.weights import entry, require_weights

__all__ = [
    "InferOptions",
    "LOCAL_OVERRIDES",
    "MapAnythingReconstructor",
    "REQUIRED_KEYS",
    "merge_overrides",
    "parse_overrides",
]

#: Output keys of ``MapAnything.infer`` this adapter reads (per view).
REQUIRED_KEYS = ("cam_quats", "cam_trans", "pts3d_cam", "depth_z", "intrinsics", "conf")
_INSTALL = "pip install git+https://github.com/facebookresearch/map-anything"
#: Hydra overrides of upstream's offline loading script (``scripts/demo_local_weight.py``).
#: Without ``model=mapanything`` the config's ``model_str`` is ``???`` and composing
#: the model raises ``MissingMandatoryValue``.
LOCAL_OVERRIDES = (
    "machine=aws",
    "model=mapanything",
    "model/task=images_only",
    "model.encoder.uses_torch_hub=false",
)
@dataclass(frozen=True)
class InferOptions:
    """Keyword arguments passed to ``MapAnything.infer`` (upstream names and defaults).

    ``memory_efficient_inference`` and ``minibatch_size`` trade speed for memory
    (upstream: 16 views ~17 GB, ~8.5 GB memory-efficient).
    """

    memory_efficient_inference: bool = True
    minibatch_size: Optional[int] = None
    use_amp: bool = True
    amp_dtype: str = "bf16"
    apply_mask: bool = True
    mask_edges: bool = True
    apply_confidence_mask: bool = False
    confidence_percentile: float = 10.0


_INFER_FIELDS = tuple(f.name for f in fields(InferOptions))
_BOOL_OPTIONS = ("resize", "metric", "memory_efficient_inference", "use_amp", "apply_mask", "mask_edges",
                 "apply_confidence_mask")
_INT_OPTIONS = ("point_stride", "minibatch_size")
_FLOAT_OPTIONS = ("confidence_percentile",)


@contextlib.contextmanager
def _local_dinov2_hub(torch: Any, dinov2_repo: Optional[str]) -> Iterator[None]:
    """Send ``torch.hub.load("facebookresearch/dinov2", ...)`` to a local clone.

    Without ``dinov2_repo`` the hub cache (``torch.hub.get_dir()``) must hold
    ``facebookresearch_dinov2_main``. DINOv2's own pretrained download is disabled:
    the MapAnything checkpoint carries the encoder weights.
    """
    repo = dinov2_repo or os.path.join(torch.hub.get_dir(), "facebookresearch_dinov2_main")
    if not os.path.isfile(os.path.join(repo, "hubconf.py")):
        raise ModelSetupError(
            f"dinov2_repo: no hubconf.py in {repo}; MapAnything's encoder loads DINOv2 code "
            "through torch.hub: clone https://github.com/facebookresearch/dinov2 (Apache-2.0) "
            "and pass dinov2_repo=<that folder>"
        )
    original = torch.hub.load

    def load(repo_or_dir: str, model: str, *args: Any, **kwargs: Any) -> Any:
        if repo_or_dir.rstrip("/").split(":")[0] == "facebookresearch/dinov2":
            kwargs.pop("source", None)
            kwargs.pop("force_reload", None)
            kwargs.pop("trust_repo", None)
            kwargs["pretrained"] = False
            return original(repo, model, *args, source="local", **kwargs)
        return original(repo_or_dir, model, *args, **kwargs)

    torch.hub.load = load
    try:
        yield
    finally:
        torch.hub.load = original


class MapAnythingReconstructor:
    """MapAnything behind the ``Reconstructor`` protocol.

    Parameters
    ----------
    model:
        An object with MapAnything's ``infer(views, **options)`` (the upstream model,
        or a stand-in with the same signature and outputs).
    device:
        Where the images are sent (the model's device).
    dtype:
        Floating dtype of the returned arrays (``jnp.float32`` or ``jnp.float64``).
    resize:
        Resize images to the nearest aspect bucket; if False, other sizes are refused.
    point_stride:
        Keep every ``point_stride``-th pixel (both directions) in the point cloud.
    metric:
        Keep upstream's metric scaling (default). False divides it out, giving the
        network's normalised scale.
    options:
        :class:`InferOptions` for ``infer``.
    """

    def __init__(
        self,
        model: Any,
        *,
        device: Any = "cpu",
        dtype: Any = jnp.float32,
        resize: bool = True,
        point_stride: int = 1,
        metric: bool = True,
        options: InferOptions = InferOptions(),
        buckets: Sequence[Tuple[int, int]] = MAPANYTHING_BUCKETS_518,
    ) -> None:
        if not hasattr(model, "infer"):
            raise ModelSetupError("model: has no infer(views, ...) method; pass a MapAnything model")
        self.model = model
        self.device = resolve_device(device)
        self.dtype = dtype
        self.resize = resize
        self.point_stride = int(point_stride)
        self.metric = metric
        self.options = options
        self.buckets = tuple(buckets)

    @classmethod
    def from_local(
        cls,
        hydra_config: str | Path,
        checkpoint: str | Path,
        *,
        config_json: str | Path | None = None,
        weights: str = "mapanything",
        dinov2_repo: str | Path | None = None,
        device: Any = "cuda",
        verify_checksum: Any = True,
        config_overrides: Any = None,
        model_str: str = "mapanything",
        strict: Any = True,
        **kwargs: Any,
    ) -> "MapAnythingReconstructor":
        """Build from local files, never from a hub, as upstream's offline script does.

        Parameters
        ----------
        hydra_config:
            ``configs/train.yaml`` of a mapanything checkout.
        checkpoint:
            ``model.safetensors`` of ``weights`` (``"mapanything"``, CC-BY-NC-4.0, or
            ``"mapanything-apache"``, Apache-2.0); checked against the manifest.
        config_json:
            The checkpoint's ``config.json``; by default the one beside ``checkpoint``.
        config_overrides:
            Hydra overrides (a list, or one string ``"KEY=VALUE,KEY=VALUE"`` as a
            command line gives it), applied over :data:`LOCAL_OVERRIDES`; an override
            of the same key replaces the default one.
        model_str:
            The model factory name (upstream's offline default ``"mapanything"``).
        strict:
            Load the state dict strictly (default): a checkpoint that does not fit the
            model built from the config is a one-line error naming the file, instead
            of upstream's ``strict=False`` silently keeping random weights.
        dinov2_repo:
            A local clone of facebookresearch/dinov2 for the encoder's code.
        **kwargs:
            The constructor's options and :class:`InferOptions` fields, as values or
            as command-line strings (``metric=false``, ``minibatch_size=4``).
        """
        offline_hubs()
        share_gpu_with_torch()
        torch = import_torch()
        opts = coerce_options(kwargs, bools=_BOOL_OPTIONS, ints=_INT_OPTIONS, floats=_FLOAT_OPTIONS)
        infer = {k: opts.pop(k) for k in list(opts) if k in _INFER_FIELDS}
        if infer:
            opts["options"] = replace(opts.get("options", InferOptions()), **infer)
        ckpt = require_weights(checkpoint, weights, verify_hash=parse_bool(verify_checksum, "verify_checksum"))
        if entry(weights).adapter != __name__:
            raise ModelSetupError(f"weights: {weights!r} is not a MapAnything checkpoint")
        if not Path(hydra_config).is_file():
            raise ModelSetupError(
                f"hydra_config: no file at {hydra_config}; pass a config of the mapanything "
                "repository, e.g. <map-anything>/configs/train.yaml"
            )
        dev = resolve_device(device)
        hf_loading = optional_import("mapanything.utils.hf_utils.hf_helpers", _INSTALL, "MapAnything")
        cfg_json = Path(config_json) if config_json else ckpt.with_name("config.json")
        local = {
            "path": str(Path(hydra_config).resolve()),
            "checkpoint_path": str(ckpt),
            "model_str": str(model_str),
            "config_overrides": merge_overrides(LOCAL_OVERRIDES, parse_overrides(config_overrides)),
            "strict": parse_bool(strict, "strict"),
        }
        if cfg_json.is_file():
            local["config_json_path"] = str(cfg_json)
        elif config_json is not None:
            raise ModelSetupError(f"config_json: no file at {config_json}; {entry(weights).download_hint()}")
        with _local_dinov2_hub(torch, str(dinov2_repo) if dinov2_repo else None):
            try:
                model = hf_loading.initialize_mapanything_local(local, dev)
            except Exception as exc:
                if type(exc).__module__.split(".")[0] in ("hydra", "omegaconf"):
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    raise ModelSetupError(
                        f"hydra_config: {hydra_config} with overrides {local['config_overrides']} does not "
                        f"compose ({type(exc).__name__}: {first}); check config_overrides"
                    ) from None
                if not isinstance(exc, RuntimeError) or "state_dict" not in str(exc):
                    raise
                raise ModelSetupError(
                    f"checkpoint: {ckpt} does not fit the model built from {hydra_config} "
                    f"({state_dict_summary(str(exc))}); is it the {weights!r} checkpoint and are "
                    "config_overrides right? (strict=false loads it anyway, leaving those weights random)"
                ) from None
        return cls(model, device=dev, **opts)

    # --- protocol ------------------------------------------------------------------

    def _prepare(self, images: Any, field: str) -> Tuple[Any, Any]:
        """Images -> (resized [0, 1] torch (F, 3, h, w), dinov2-normalised copy)."""
        imgs = images_to_torch(images, self.device, field)
        h, w = imgs.shape[-2:]
        target = aspect_bucket(w, h, self.buckets)
        if not self.resize:
            check_image_size(
                field, w, h, target, "construct the reconstructor with resize=True"
            )
        imgs = resize_cover_crop(imgs, target)
        return imgs, normalize_images(imgs, IMAGENET_MEAN, IMAGENET_STD)

    def _infer(self, views: List[Dict[str, Any]]) -> Optional[List[Dict[str, Any]]]:
        torch = import_torch()
        try:
            with torch.no_grad():
                preds = self.model.infer(views, **asdict(self.options))
        except torch.OutOfMemoryError as exc:
            warnings.warn(f"MapAnything ran out of memory ({exc}); returning NaN results")
            return None
        if not isinstance(preds, (list, tuple)) or len(preds) != len(views):
            raise UpstreamOutputError(
                f"MapAnything.infer: expected a list of {len(views)} view outputs, got "
                f"{type(preds).__name__} of length {len(preds) if hasattr(preds, '__len__') else '?'}"
            )
        for i, p in enumerate(preds):
            require_keys(p, REQUIRED_KEYS, f"MapAnything.infer()[{i}]")
        return list(preds)

    def _stack(self, preds: List[Dict[str, Any]], key: str) -> Any:
        """Per-view outputs ``(B, ...)`` stacked to torch ``(B, V, ...)``."""
        torch = import_torch()
        return torch.stack([p[key] for p in preds], dim=1)

    def _jax(self, tensor: Any, key: str) -> jax.Array:
        return to_jax(tensor, self.dtype, f"outputs.{key}")

    def _metric_factor(self, preds: List[Dict[str, Any]], batch: int) -> jax.Array:
        """View 0's ``metric_scaling_factor`` flattened to ``(B,)``.

        Upstream's scale head emits ``(B, 1)`` (its docstring says ``(B,)``); the
        factor is one per batch element, shared by the views.
        """
        raw = preds[0]["metric_scaling_factor"]
        if raw.numel() != batch:
            raise UpstreamOutputError(
                f"MapAnything.infer: metric_scaling_factor has shape {tuple(raw.shape)}, "
                f"expected ({batch}, 1) or ({batch},)"
            )
        return self._jax(raw.reshape(batch), "metric_scaling_factor")

    def reconstruct_with_info(
        self, images: Any, frame_ids: Any
    ) -> Tuple[RoomReconstruction, Dict[str, jax.Array]]:
        """:meth:`reconstruct`, plus ``metric_scaling_factor`` ``()`` and ``mask`` ``(F, H, W)``."""
        torch = import_torch()
        imgs, normed = self._prepare(images, "images")
        f, _, h, w = imgs.shape
        ids = check_frame_ids(frame_ids, f)
        views = [{"img": normed[i : i + 1], "data_norm_type": ["dinov2"]} for i in range(f)]
        preds = self._infer(views)
        if preds is None:
            return failed_reconstruction(ids, h, w, self.dtype), {}
        out = {key: self._stack(preds, key)[0] for key in REQUIRED_KEYS}  # (F, ...)
        depth_t = out["depth_z"].reshape(out["depth_z"].shape[:3])
        if tuple(depth_t.shape) != (f, h, w):
            raise UpstreamOutputError(
                f"MapAnything.infer: depth_z has shape {tuple(out['depth_z'].shape)}, "
                f"expected (1, {h}, {w}, 1) per view"
            )
        if "mask" in preds[0]:
            mask_t = self._stack(preds, "mask")[0].reshape(f, h, w).bool()
        else:
            mask_t = torch.ones((f, h, w), dtype=torch.bool, device=depth_t.device)
        poses = mapanything_poses_to_room(
            self._jax(out["cam_quats"], "cam_quats"), self._jax(out["cam_trans"], "cam_trans")
        )
        depth = self._jax(depth_t, "depth_z")
        pts_cam = self._jax(out["pts3d_cam"], "pts3d_cam")
        conf = self._jax(out["conf"], "conf")
        mask = to_jax(mask_t, bool, "outputs.mask")
        info: Dict[str, jax.Array] = {"mask": mask}
        if "metric_scaling_factor" in preds[0]:
            factor = self._metric_factor(preds, 1)[0]  # ()
            info["metric_scaling_factor"] = factor
            if not self.metric:
                poses, depth, pts_cam = rescale_reconstruction(poses, depth, pts_cam, 1.0 / factor)
        elif not self.metric:
            raise UpstreamOutputError("MapAnything.infer: no metric_scaling_factor to divide out")
        colors = self._jax(imgs.permute(0, 2, 3, 1).contiguous(), "images")
        valid = to_jax(mask_t & (depth_t > 0), bool, "outputs.valid")
        rec = assemble_reconstruction(
            ids, poses, depth, self._jax(out["intrinsics"], "intrinsics"), conf, pts_cam, colors,
            valid, self.point_stride,
        )
        return rec, info

    def reconstruct(self, images: Any, frame_ids: Any) -> RoomReconstruction:
        """One room batch -> :class:`RoomReconstruction` (poses relative to ``images[0]``)."""
        return self.reconstruct_with_info(images, frame_ids)[0]

    def relative_pose(self, images_p: Any, images_q: Any) -> PairEstimate:
        """``T_pq`` of ``M`` pairs in one ``infer`` call (two views, batch ``M``).

        Confidence is the mean upstream confidence over both images' valid pixels.
        """
        if tuple(images_p.shape) != tuple(images_q.shape):
            raise ImageSizeError(
                f"images_q: shape {tuple(images_q.shape)} differs from images_p "
                f"{tuple(images_p.shape)}; resize both to one size"
            )
        _, norm_p = self._prepare(images_p, "images_p")
        _, norm_q = self._prepare(images_q, "images_q")
        views = [
            {"img": norm_p, "data_norm_type": ["dinov2"]},
            {"img": norm_q, "data_norm_type": ["dinov2"]},
        ]
        torch = import_torch()
        preds = self._infer(views)
        m = int(norm_p.shape[0])
        if preds is None:
            nan = jnp.full((m, 8), jnp.nan, self.dtype)
            return PairEstimate(
                T_pq=Sim3(wxyz_xyz_logs=nan),
                confidence=jnp.zeros((m,), self.dtype),
                valid=jnp.zeros((m,), bool),
            )
        quats = self._jax(self._stack(preds, "cam_quats"), "cam_quats")  # (M, 2, 4)
        trans = self._jax(self._stack(preds, "cam_trans"), "cam_trans")
        conf_t = self._stack(preds, "conf")  # (M, 2, H, W)
        if "mask" in preds[0]:
            mask_t = self._stack(preds, "mask").reshape(conf_t.shape).bool()
        else:
            mask_t = conf_t == conf_t
        counts = mask_t.sum(dim=(1, 2, 3))
        mean_conf = torch.where(mask_t, conf_t, 0.0).sum(dim=(1, 2, 3)) / counts.clamp_min(1)
        t_pq = _second_relative(quats, trans)
        if not self.metric and "metric_scaling_factor" in preds[0]:
            factor = self._metric_factor(preds, m)  # (M,)
            t_pq = Sim3(wxyz_xyz_logs=t_pq.wxyz_xyz_logs.at[:, 4:7].divide(factor[:, None]))
        valid = jnp.isfinite(t_pq.wxyz_xyz_logs).all(-1) & to_jax(counts > 0, bool, "counts")
        return PairEstimate(T_pq=t_pq, confidence=self._jax(mean_conf, "conf"), valid=valid)


@jax.jit
def _second_relative(quats: jax.Array, trans: jax.Array) -> Sim3:
    """Pose of view 1 in view 0's frame for each batch element ``(M, 2, ...)``."""
    rel = jax.vmap(mapanything_poses_to_room)(quats, trans)
    return jax.tree.map(lambda x: x[:, 1], rel)
