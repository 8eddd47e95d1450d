"""OpenCLIP as a :class:`~lexisg_jax.protocols.CueEncoder` and object-feature encoder.

Upstream: ``open_clip_torch`` on PyPI (imports as ``open_clip``). Default model
``ViT-H-14`` with the ``laion2b_s32b_b79k`` weights (MIT; 1024-d), the space in which
the OpenLex3D benchmark scores. ``open_clip.create_model_and_transforms(name,
pretrained=<local file>)`` loads a local checkpoint, so nothing is downloaded.

Images are resized on the short side (bicubic) to the model's input size,
centre-cropped to a square and normalised with the CLIP statistics, as upstream's
eval transform does. :meth:`OpenClipEncoder.encode_crops` embeds object boxes (the
segmenter's per-instance features).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import jax
import numpy as onp
from jax import numpy as jnp

from models.adapters._common import (
    CLIP_MEAN,
    CLIP_STD,
    check_templates,
    images_to_torch,
    normalize_images,
    optional_import,
    resolve_device,
    text_over_templates,
    to_jax,
)
from models.adapters._setup import offline_hubs, parse_bool, share_gpu_with_torch
from models.bridge import import_torch
from models.errors import ImageSizeError, ModelSetupError, UpstreamOutputError
from models.weights import require_weights

__all__ = ["OpenClipEncoder"]

_INSTALL = "pip install open_clip_torch (it needs torchvision built for your torch)"


def _resize_short_crop(images: Any, size: int) -> Any:
    """``(N, 3, H, W)`` -> short side ``size`` (bicubic, antialiased), centre crop ``size``."""
    torch = import_torch()
    h, w = images.shape[-2:]
    s = size / min(h, w)
    nh, nw = max(size, int(round(h * s))), max(size, int(round(w * s)))
    out = torch.nn.functional.interpolate(
        images, size=(nh, nw), mode="bicubic", align_corners=False, antialias=True
    )
    top, left = (nh - size) // 2, (nw - size) // 2
    return out[..., top : top + size, left : left + size].clamp(0.0, 1.0)


class OpenClipEncoder:
    """OpenCLIP behind the ``CueEncoder`` protocol.

    Parameters
    ----------
    model:
        An object with ``encode_image(x)`` and ``encode_text(tokens)`` (an
        ``open_clip`` model or a stand-in).
    tokenizer:
        A callable ``list[str] -> LongTensor`` (``open_clip.get_tokenizer(name)``).
    image_size:
        The model's square input side (224 for ViT-H-14).
    templates:
        Prompt templates containing ``{}``; text embeddings are averaged over them.
    """

    def __init__(
        self,
        model: Any,
        tokenizer: Any,
        *,
        device: Any = "cpu",
        dtype: Any = jnp.float32,
        image_size: int = 224,
        templates: Sequence[str] = ("{}",),
    ) -> None:
        for method in ("encode_image", "encode_text"):
            if not hasattr(model, method):
                raise ModelSetupError(f"model: has no {method}(); pass an open_clip model")
        if not callable(tokenizer):
            raise ModelSetupError("tokenizer: not callable; pass open_clip.get_tokenizer(name)")
        self.model = model
        self.tokenizer = tokenizer
        self.device = resolve_device(device)
        self.dtype = dtype
        self.image_size = int(image_size)
        self.templates = check_templates(templates)

    @classmethod
    def from_local(
        cls,
        checkpoint: str | Path,
        *,
        model_name: str = "ViT-H-14",
        weights: str = "openclip-vit-h-14-laion2b",
        device: Any = "cuda",
        verify_checksum: Any = True,
        **kwargs: Any,
    ) -> "OpenClipEncoder":
        """``open_clip.create_model_and_transforms(model_name, pretrained=<local file>)``."""
        offline_hubs()
        share_gpu_with_torch()
        ckpt = require_weights(checkpoint, weights, verify_hash=parse_bool(verify_checksum, "verify_checksum"))
        open_clip = optional_import("open_clip", _INSTALL, "OpenCLIP")
        dev = resolve_device(device)
        model, _, preprocess = open_clip.create_model_and_transforms(
            model_name, pretrained=str(ckpt), device=dev
        )
        size = getattr(getattr(model, "visual", None), "image_size", 224)
        size = size[0] if isinstance(size, (tuple, list)) else size
        return cls(
            model.eval(), open_clip.get_tokenizer(model_name), device=dev, image_size=int(size), **kwargs
        )

    @classmethod
    def untrained(cls, model_name: str, *, device: Any = "cpu", **kwargs: Any) -> "OpenClipEncoder":
        """A randomly initialised network built from open_clip's config (``pretrained=None``)."""
        open_clip = optional_import("open_clip", _INSTALL, "OpenCLIP")
        model = open_clip.create_model(model_name, pretrained=None)
        size = model.visual.image_size
        size = size[0] if isinstance(size, (tuple, list)) else size
        return cls(model.eval(), open_clip.get_tokenizer(model_name), device=device, image_size=int(size), **kwargs)

    def _embed(self, pixels: Any) -> jax.Array:
        """Square ``(N, 3, S, S)`` pixels in [0, 1] at the model size -> ``(N, D)``."""
        torch = import_torch()
        x = normalize_images(pixels, CLIP_MEAN, CLIP_STD)
        with torch.no_grad():
            feats = self.model.encode_image(x)
        if feats.ndim != 2 or feats.shape[0] != pixels.shape[0]:
            raise UpstreamOutputError(
                f"open_clip encode_image: shape {tuple(feats.shape)}, expected ({pixels.shape[0]}, D)"
            )
        return to_jax(feats.float(), self.dtype, "image_features")

    def encode_images(self, images: Any) -> jax.Array:
        """``(F, H, W, 3)`` -> ``(F, D)`` image embeddings (not normalised)."""
        pixels = images_to_torch(images, self.device)
        return self._embed(_resize_short_crop(pixels, self.image_size))

    def encode_crops(self, image: Any, boxes_xyxy: Any, *, pad: float = 0.1) -> jax.Array:
        """Embed ``N`` pixel boxes ``(x0, y0, x1, y1)`` of one ``(H, W, 3)`` image -> ``(N, D)``.

        Each box is grown by ``pad`` of its size on every side and clipped to the image.
        """
        torch = import_torch()
        boxes = onp.asarray(boxes_xyxy, dtype=onp.float64).reshape(-1, 4)
        img = images_to_torch(jnp.asarray(image)[None], self.device, "image")[0]
        h, w = img.shape[-2:]
        if boxes.shape[0] == 0:
            return jnp.zeros((0, 0), self.dtype)
        crops = []
        for i, (x0, y0, x1, y1) in enumerate(boxes):
            bw, bh = x1 - x0, y1 - y0
            if not (bw > 0 and bh > 0):
                raise ImageSizeError(f"boxes_xyxy[{i}]: empty box {boxes[i].tolist()}; drop it first")
            c0 = int(onp.clip(onp.floor(x0 - pad * bw), 0, w - 1))
            r0 = int(onp.clip(onp.floor(y0 - pad * bh), 0, h - 1))
            c1 = int(onp.clip(onp.ceil(x1 + pad * bw), c0 + 1, w))
            r1 = int(onp.clip(onp.ceil(y1 + pad * bh), r0 + 1, h))
            crop = img[:, r0:r1, c0:c1][None]
            crops.append(_resize_short_crop(crop, self.image_size))
        return self._embed(torch.cat(crops, 0))

    def encode_text(self, prompts: Sequence[str]) -> jax.Array:
        """``P`` prompts -> ``(P, D)`` unit vectors, averaged over the templates."""
        mean = text_over_templates(
            lambda texts: self.model.encode_text(self.tokenizer(texts).to(self.device)),
            self.templates,
            prompts,
        )
        return to_jax(mean, self.dtype, "text_features")
