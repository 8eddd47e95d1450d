"""Recognize Anything -> GroundingDINO -> SAM2 as an :class:`~lexisg_jax.protocols.ObjectSegmenter`.

Pipeline (paper III.F) over one room batch:

1. **Tags**: RAM++ (``ram`` package, ``model.generate_tag(image)`` -> ``"a | b | c"``)
   on each detection frame (frame 0, then every ``detect_every`` frames).
2. **Boxes**: GroundingDINO ``predict(model, image, caption, box_threshold,
   text_threshold, device)`` with the caption ``"a . b . c ."``; its boxes are
   normalised ``(cx, cy, w, h)`` and become pixel ``(x0, y0, x1, y1)``.
3. **Tracks**: each new box seeds an object of SAM2's video predictor
   (``init_state`` on a folder of ``<index>.jpg`` frames, ``add_new_points_or_box``,
   ``propagate_in_video``; mask logits > 0 are the object). A box at a later
   detection frame starts a new object only when its IoU with every tracked
   object's mask box there is below ``novelty_iou``. Objects seeded after frame 0
   are also propagated backwards, so they cover the frames before their seed.
4. **Tracklets**: the per-frame id map (each pixel to the object with the largest
   logit), labels (GroundingDINO phrases), scores, and per-object features from an
   optional crop encoder (e.g. :class:`~models.adapters.openclip.OpenClipEncoder`).

Packages: ``ram`` (git install of recognize-anything), ``groundingdino-py``,
``sam2`` (all Apache-2.0); each imported only in :meth:`GroundedSam2Segmenter.from_local`.
Both RAM++ and GroundingDINO build a BERT tokenizer: ``bert-base-uncased`` must be in
the local Hugging Face cache (``from_local`` sets ``HF_HUB_OFFLINE=1`` before importing them).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as onp
from jax import numpy as jnp

from lexisg_jax.protocols import InstanceMasks, check_frame_ids, check_images
from models.adapters._common import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    cxcywh_norm_to_xyxy_pixels,
    normalize_images,
    optional_import,
    resolve_device,
)
from models.adapters._setup import (
    coerce_options,
    guarded_torch_load,
    hydra_on_config_module,
    offline_hubs,
    parse_bool,
    require_compiled_extension,
    share_gpu_with_torch,
)
from models.bridge import import_torch
from models.errors import ModelSetupError, UpstreamOutputError
from models.weights import require_weights

__all__ = ["GroundedSam2Segmenter", "Detection", "box_iou", "parse_tags", "caption_from_tags"]


@dataclass(frozen=True)
class Detection:
    """One seeded object: its SAM2 id, seed frame (batch index), pixel box, label, score."""

    track_id: int
    frame: int
    box_xyxy: Tuple[float, float, float, float]
    label: str
    score: float


def parse_tags(tags: str, exclude: Sequence[str] = ()) -> List[str]:
    """RAM's ``"a | b | c"`` -> ``["a", "b", "c"]`` (stripped, unique, ``exclude`` dropped)."""
    out: List[str] = []
    skip = {e.strip().lower() for e in exclude}
    for t in tags.split("|"):
        t = t.strip()
        if t and t.lower() not in skip and t not in out:
            out.append(t)
    return out


def caption_from_tags(tags: Sequence[str]) -> str:
    """GroundingDINO's caption format: ``"a . b . c ."``."""
    return " . ".join(tags) + " ."


def box_iou(a: onp.ndarray, b: onp.ndarray) -> onp.ndarray:
    """IoU of pixel boxes ``(N, 4)`` x ``(M, 4)`` -> ``(N, M)``."""
    a = onp.asarray(a, float).reshape(-1, 4)
    b = onp.asarray(b, float).reshape(-1, 4)
    lt = onp.maximum(a[:, None, :2], b[None, :, :2])
    rb = onp.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = onp.clip(rb - lt, 0, None).prod(-1)
    area_a = onp.clip(a[:, 2:] - a[:, :2], 0, None).prod(-1)
    area_b = onp.clip(b[:, 2:] - b[:, :2], 0, None).prod(-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return onp.where(union > 0, inter / onp.where(union > 0, union, 1.0), 0.0)


def _mask_box(mask: onp.ndarray) -> Optional[onp.ndarray]:
    ys, xs = onp.nonzero(mask)
    if ys.size == 0:
        return None
    return onp.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)


class GroundedSam2Segmenter:
    """RAM++ tags, GroundingDINO boxes and SAM2 video tracking behind ``ObjectSegmenter``.

    Parameters
    ----------
    tagger:
        An object with RAM's ``generate_tag(images (B, 3, S, S)) -> (tags, ...)``.
    detector:
        The GroundingDINO model passed to ``predict``.
    predict:
        A callable with GroundingDINO's ``predict(model, image, caption,
        box_threshold, text_threshold, device=...)`` signature.
    tracker:
        An object with SAM2's video-predictor methods (``init_state``,
        ``reset_state``, ``add_new_points_or_box``, ``propagate_in_video``).
    feature_encoder:
        Optional object with ``encode_crops(image (H, W, 3), boxes (N, 4)) -> (N, D)``;
        without it the features are ``(K, 0)``.
    detect_every:
        Run tagging and detection every this many frames (None: frame 0 only).
    """

    def __init__(
        self,
        tagger: Any,
        detector: Any,
        predict: Callable[..., Tuple[Any, Any, List[str]]],
        tracker: Any,
        *,
        feature_encoder: Any = None,
        device: Any = "cpu",
        box_threshold: float = 0.35,
        text_threshold: float = 0.25,
        novelty_iou: float = 0.5,
        duplicate_iou: float = 0.8,
        detect_every: Optional[int] = None,
        exclude_tags: Sequence[str] = (),
        tag_image_size: int = 384,
        detector_short_side: int = 800,
        detector_max_side: int = 1333,
    ) -> None:
        if not hasattr(tagger, "generate_tag"):
            raise ModelSetupError("tagger: has no generate_tag(); pass a RAM / RAM++ model")
        for m in ("init_state", "reset_state", "add_new_points_or_box", "propagate_in_video"):
            if not hasattr(tracker, m):
                raise ModelSetupError(f"tracker: has no {m}(); pass a SAM2 video predictor")
        if feature_encoder is not None and not hasattr(feature_encoder, "encode_crops"):
            raise ModelSetupError("feature_encoder: has no encode_crops(image, boxes)")
        if detect_every is not None and detect_every < 1:
            raise ModelSetupError(f"detect_every: {detect_every} must be >= 1 or None")
        self.tagger = tagger
        self.detector = detector
        self.predict = predict
        self.tracker = tracker
        self.feature_encoder = feature_encoder
        self.device = resolve_device(device)
        self.box_threshold = box_threshold
        self.text_threshold = text_threshold
        self.novelty_iou = novelty_iou
        self.duplicate_iou = duplicate_iou
        self.detect_every = detect_every
        self.exclude_tags = tuple(exclude_tags)
        self.tag_image_size = tag_image_size
        self.detector_short_side = detector_short_side
        self.detector_max_side = detector_max_side
        #: The detections seeded by the last :meth:`segment` call.
        self.last_detections: List[Detection] = []

    @classmethod
    def from_local(
        cls,
        *,
        ram_checkpoint: str | Path,
        groundingdino_config: str | Path,
        groundingdino_checkpoint: str | Path,
        sam2_config: str = "configs/sam2.1/sam2.1_hiera_l.yaml",
        sam2_checkpoint: str | Path,
        device: Any = "cuda",
        verify_checksum: Any = True,
        trust_checkpoints: Any = False,
        **kwargs: Any,
    ) -> "GroundedSam2Segmenter":
        """Build the three upstream models from local checkpoints (checked against the manifest).

        ``sam2_config`` is the config name inside the ``sam2`` package. The global
        Hydra instance is reset onto ``sam2``'s own configs first: a MapAnything built
        earlier in the process leaves it on map-anything's, where SAM2 finds no config.
        RAM++ and GroundingDINO call ``torch.load`` without ``weights_only``; a file
        torch refuses to load as weights only is a one-line error unless
        ``trust_checkpoints=True`` (then ``weights_only=False``). On CUDA,
        GroundingDINO's compiled ``groundingdino._C`` must be present.
        """
        offline_hubs()
        share_gpu_with_torch()
        torch = import_torch()
        kwargs = coerce_options(
            kwargs, ints=("detect_every", "tag_image_size", "detector_short_side", "detector_max_side"),
            floats=("box_threshold", "text_threshold", "novelty_iou", "duplicate_iou"),
        )
        verify, trust = parse_bool(verify_checksum, "verify_checksum"), parse_bool(trust_checkpoints, "trust_checkpoints")
        ram_path = require_weights(ram_checkpoint, "ram-plus-swin-large-14m", verify_hash=verify)
        gd_path = require_weights(groundingdino_checkpoint, "groundingdino-swint-ogc", verify_hash=verify)
        sam_path = require_weights(sam2_checkpoint, "sam2.1-hiera-large", verify_hash=verify)
        if not Path(groundingdino_config).is_file():
            raise ModelSetupError(
                f"groundingdino_config: no file at {groundingdino_config}; use "
                "groundingdino/config/GroundingDINO_SwinT_OGC.py from the groundingdino package"
            )
        ram_models = optional_import(
            "ram.models", "pip install git+https://github.com/xinyu1205/recognize-anything", "Recognize Anything"
        )
        gd_inf = optional_import("groundingdino.util.inference", "pip install groundingdino-py", "GroundingDINO")
        sam_build = optional_import("sam2.build_sam", "pip install sam2", "SAM2")
        dev = resolve_device(device)
        require_compiled_extension(
            "groundingdino._C", dev, "GroundingDINO",
            "reinstall groundingdino with CUDA_HOME set so it compiles, or pass device=cpu",
        )
        try:
            with guarded_torch_load(torch, "ram_checkpoint", ram_path, trust=trust):
                tagger = ram_models.ram_plus(pretrained=str(ram_path), image_size=384, vit="swin_l")
            with guarded_torch_load(torch, "groundingdino_checkpoint", gd_path, trust=trust):
                detector = gd_inf.load_model(str(groundingdino_config), str(gd_path), device=str(dev))
        except OSError as exc:
            raise ModelSetupError(
                f"RAM++ / GroundingDINO could not build their BERT tokenizer ({exc}); put "
                "bert-base-uncased (Apache-2.0) in the Hugging Face cache on a connected machine"
            ) from exc
        hydra_on_config_module("sam2")
        tracker = sam_build.build_sam2_video_predictor(sam2_config, str(sam_path), device=dev)
        return cls(tagger.eval().to(dev), detector, gd_inf.predict, tracker, device=dev, **kwargs)

    # --- steps -------------------------------------------------------------------------

    def _tags(self, image: Any) -> List[str]:
        torch = import_torch()
        s = self.tag_image_size
        x = torch.nn.functional.interpolate(
            image[None], size=(s, s), mode="bilinear", align_corners=False, antialias=True
        )
        with torch.no_grad():
            out = self.tagger.generate_tag(normalize_images(x, IMAGENET_MEAN, IMAGENET_STD))
        tags = out[0] if isinstance(out, tuple) else out
        if not isinstance(tags, (list, tuple)) or not tags or not isinstance(tags[0], str):
            raise UpstreamOutputError(
                f"RAM generate_tag: expected (list of 'a | b' strings, ...), got {type(out).__name__}"
            )
        return parse_tags(tags[0], self.exclude_tags)

    def _detect(self, image: Any, tags: List[str]) -> Tuple[onp.ndarray, onp.ndarray, List[str]]:
        torch = import_torch()
        h, w = image.shape[-2:]
        s = self.detector_short_side / min(h, w)
        s = min(s, self.detector_max_side / max(h, w))
        x = torch.nn.functional.interpolate(
            image[None], size=(int(round(h * s)), int(round(w * s))), mode="bilinear",
            align_corners=False, antialias=True,
        )[0]
        x = normalize_images(x[None], IMAGENET_MEAN, IMAGENET_STD)[0]
        boxes, logits, phrases = self.predict(
            self.detector, x, caption_from_tags(tags), self.box_threshold, self.text_threshold,
            device=self.device.type,
        )
        boxes = onp.asarray(boxes.detach().cpu().double() if hasattr(boxes, "detach") else boxes, float)
        scores = onp.asarray(logits.detach().cpu().double() if hasattr(logits, "detach") else logits, float)
        boxes = boxes.reshape(-1, 4)
        if scores.shape != (boxes.shape[0],) or len(phrases) != boxes.shape[0]:
            raise UpstreamOutputError(
                f"GroundingDINO predict: {boxes.shape[0]} boxes, {scores.shape} scores, "
                f"{len(phrases)} phrases; expected one of each per box"
            )
        xyxy = onp.asarray(cxcywh_norm_to_xyxy_pixels(jnp.asarray(boxes), w, h), float)
        return xyxy, scores, list(phrases)

    def _write_frames(self, images: onp.ndarray, folder: str) -> None:
        import cv2

        for i, img in enumerate(images):
            bgr = cv2.cvtColor(onp.round(img * 255.0).astype(onp.uint8), cv2.COLOR_RGB2BGR)
            cv2.imwrite(os.path.join(folder, f"{i:05d}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])

    def _propagate(
        self, state: Any, objects: List[Detection], f: int, hw: Tuple[int, int], boxes_at: Sequence[int]
    ) -> Tuple[onp.ndarray, onp.ndarray, Dict[int, Dict[int, onp.ndarray]]]:
        """Run SAM2 over the batch; return (best logit (F,H,W), best id (F,H,W), mask boxes)."""
        torch = import_torch()
        h, w = hw
        best = onp.full((f, h, w), -onp.inf, onp.float32)
        ids = onp.zeros((f, h, w), onp.int32)
        mask_boxes: Dict[int, Dict[int, onp.ndarray]] = {t: {} for t in boxes_at}
        seed = {o.track_id: o.frame for o in objects}
        self.tracker.reset_state(state)
        for o in objects:
            self.tracker.add_new_points_or_box(
                inference_state=state, frame_idx=o.frame, obj_id=o.track_id,
                box=onp.asarray(o.box_xyxy, onp.float32),
            )
        passes = [(False, min(seed.values()))]
        if max(seed.values()) > 0:
            passes.append((True, max(seed.values())))
        with torch.no_grad():
            for reverse, start in passes:
                for t, obj_ids, logits in self.tracker.propagate_in_video(
                    state, start_frame_idx=start, reverse=reverse
                ):
                    lg = logits.detach().float().cpu().numpy().reshape(len(obj_ids), h, w)
                    for k, oid in enumerate(obj_ids):
                        oid = int(oid)
                        # Forward covers frames from the seed on, reverse those before it.
                        if (t < seed[oid]) != reverse:
                            continue
                        better = lg[k] > best[t]
                        best[t][better] = lg[k][better]
                        ids[t][better] = oid
                        if t in mask_boxes:
                            mb = _mask_box(lg[k] > 0)
                            if mb is not None:
                                mask_boxes[t][oid] = mb
        return best, ids, mask_boxes

    def segment(self, images: Any, frame_ids: Any) -> InstanceMasks:
        """Detect, segment and track the objects of one room batch."""
        torch = import_torch()
        imgs01 = check_images(images)
        f, h, w, _ = imgs01.shape
        ids = check_frame_ids(frame_ids, f)
        host = onp.array(imgs01, onp.float32)  # writable: torch.from_numpy shares it
        pixels = torch.from_numpy(host).permute(0, 3, 1, 2).contiguous().to(self.device)
        detect = list(range(0, f, self.detect_every)) if self.detect_every else [0]
        objects: List[Detection] = []
        best = onp.zeros((f, h, w), onp.float32)
        id_map = onp.zeros((f, h, w), onp.int32)
        with tempfile.TemporaryDirectory(prefix="lexisg_sam2_") as folder:
            self._write_frames(host, folder)
            state = self.tracker.init_state(video_path=folder)
            mask_boxes: Dict[int, Dict[int, onp.ndarray]] = {}
            for d in detect:
                tags = self._tags(pixels[d])
                if not tags:
                    continue
                xyxy, scores, phrases = self._detect(pixels[d], tags)
                tracked = onp.array(list(mask_boxes.get(d, {}).values())).reshape(-1, 4)
                added = False
                kept: List[onp.ndarray] = []
                for i in onp.argsort(-scores, kind="stable"):
                    box = xyxy[i]
                    if not (box[2] > box[0] and box[3] > box[1]):
                        continue
                    if tracked.size and box_iou(box, tracked).max() >= self.novelty_iou:
                        continue
                    if kept and box_iou(box, onp.array(kept)).max() >= self.duplicate_iou:
                        continue
                    kept.append(box)
                    objects.append(
                        Detection(len(objects) + 1, d, tuple(float(v) for v in box), phrases[i], float(scores[i]))
                    )
                    added = True
                if added:
                    later = [t for t in detect if t > d]
                    best, id_map, mask_boxes = self._propagate(state, objects, f, (h, w), later)
        self.last_detections = list(objects)
        masks = onp.where(best > 0, id_map, 0).astype(onp.int32)
        k = len(objects)
        if self.feature_encoder is not None and k:
            rows: List[Any] = [None] * k
            for d in sorted({o.frame for o in objects}):
                members = [i for i, o in enumerate(objects) if o.frame == d]
                feats = onp.asarray(
                    self.feature_encoder.encode_crops(host[d], onp.array([objects[i].box_xyxy for i in members]))
                )
                for j, i in enumerate(members):
                    rows[i] = feats[j]
            features = jnp.asarray(onp.stack(rows), jnp.float32)
        else:
            features = jnp.zeros((k, 0), jnp.float32)
        return InstanceMasks(
            frame_ids=ids,
            masks=jnp.asarray(masks),
            features=features,
            track_ids=jnp.asarray([o.track_id for o in objects], jnp.int32).reshape(k),
            first_frame=jnp.asarray([o.frame for o in objects], jnp.int32).reshape(k),
            scores=jnp.asarray([o.score for o in objects], jnp.float32).reshape(k),
            labels=tuple(o.label for o in objects),
        )
