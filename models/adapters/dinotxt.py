"""dino.txt (DINOv3 ViT-L/16 + text tower) as a :class:`~lexisg_jax.protocols.CueEncoder`.

Upstream: facebookresearch/dinov3, hub entry ``dinov3_vitl16_dinotxt_tet1280d20h24l``
(returns ``(model, tokenizer)``), under the gated DINOv3 License. Loaded with
``torch.hub.load(<local dinov3 clone>, ..., source="local")`` and local weight files
(vision head + text encoder, ViT-L/16 backbone, BPE vocabulary); nothing is fetched.

Embeddings
----------
- image: ``encode_image`` -> 2048-d = ``[CLS part (1024) | mean-patch part (1024)]``;
- text: ``encode_text`` -> 2048-d, compared with the image embedding by cosine;
- patches (:meth:`DinoTxtEncoder.encode_patches`): the vision head's patch tokens
  ``(1024)``, the middle element of the 3-tuple ``(features, patch_tokens,
  backbone_patch_tokens)`` that ``encode_image_with_patch_tokens`` returns, compared
  with the **second half** of the text embedding
  (:meth:`DinoTxtEncoder.encode_text_patch_space`), as upstream's segmentation
  notebook does.

DINOv2's dino.txt (``dinov2_vitl14_reg4_dinotxt_tet1280d20h24l``) is refused with a
one-line error: its hub entry takes no weight-file arguments (it downloads), and its
model has another API (``get_visual_class_and_patch_tokens``, 14 px patches).

Text embeddings are averaged over prompt templates (each normalised, then the mean
normalised again). Images are resized on the short side to ``image_size`` and
centre-cropped to a square (upstream's eval transform keeps 224 / 256 of the side;
here the crop is the full short side), then ImageNet-normalised.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import jax
from jax import numpy as jnp

from models.adapters._common import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    check_templates,
    images_to_torch,
    normalize_images,
    resize_cover_crop,
    resolve_device,
    text_over_templates,
    to_jax,
)
from models.adapters._setup import coerce_options, offline_hubs, parse_bool, share_gpu_with_torch
from models.bridge import import_torch
from models.errors import ImageSizeError, ModelSetupError, UpstreamOutputError
from models.weights import require_weights

__all__ = ["DinoTxtEncoder", "HUB_ENTRY", "PATCH_SIZE", "HALF"]

HUB_ENTRY = "dinov3_vitl16_dinotxt_tet1280d20h24l"
_DINOV2_REFUSAL = (
    "DINOv2's dino.txt (dinov2_vitl14_reg4_dinotxt_tet1280d20h24l) is not supported: its hub entry "
    "downloads its weights (no local-file arguments) and its model has another API "
    "(get_visual_class_and_patch_tokens, 14 px patches); use DINOv3's " + HUB_ENTRY
)
PATCH_SIZE = 16
#: Width of each half of the 2048-d embedding.
HALF = 1024


class DinoTxtEncoder:
    """dino.txt behind the ``CueEncoder`` protocol.

    Parameters
    ----------
    model:
        An object with ``encode_image``, ``encode_image_with_patch_tokens`` and
        ``encode_text`` (upstream ``DINOTxt`` or a stand-in).
    tokenizer:
        An object with ``tokenize(list[str]) -> LongTensor`` (upstream's tokenizer).
    templates:
        Prompt templates containing ``{}``; embeddings are averaged over them.
    image_size:
        Square side fed to the model, a multiple of 16.
    """

    def __init__(
        self,
        model: Any,
        tokenizer: Any,
        *,
        device: Any = "cpu",
        dtype: Any = jnp.float32,
        templates: Sequence[str] = ("{}",),
        image_size: int = 224,
    ) -> None:
        if hasattr(model, "get_visual_class_and_patch_tokens") and not hasattr(
            model, "encode_image_with_patch_tokens"
        ):
            raise ModelSetupError(f"model: {_DINOV2_REFUSAL}")
        for method in ("encode_image", "encode_image_with_patch_tokens", "encode_text"):
            if not hasattr(model, method):
                raise ModelSetupError(f"model: has no {method}(); pass a dino.txt model")
        if not hasattr(tokenizer, "tokenize"):
            raise ModelSetupError("tokenizer: has no tokenize(); pass dino.txt's tokenizer")
        if image_size % PATCH_SIZE or image_size <= 0:
            raise ImageSizeError(
                f"image_size: {image_size} is not a positive multiple of {PATCH_SIZE}; use e.g. 224"
            )
        self.model = model
        self.tokenizer = tokenizer
        self.device = resolve_device(device)
        self.dtype = dtype
        self.templates = check_templates(templates)
        self.image_size = int(image_size)

    @classmethod
    def from_local(
        cls,
        dinov3_repo: str | Path,
        weights: str | Path,
        backbone_weights: str | Path,
        bpe_vocab: str | Path,
        *,
        device: Any = "cuda",
        verify_checksum: Any = True,
        hub_entry: str = HUB_ENTRY,
        **kwargs: Any,
    ) -> "DinoTxtEncoder":
        """Build from a local dinov3 clone and local weight files (DINOv3 License).

        ``hub_entry`` must be DINOv3's dino.txt entry; DINOv2's is refused (see the
        module notes). ``kwargs`` go to the constructor (strings from a command line
        are converted: ``image_size=448``).
        """
        if hub_entry.startswith("dinov2_"):
            raise ModelSetupError(f"hub_entry: {_DINOV2_REFUSAL}")
        if hub_entry != HUB_ENTRY:
            raise ModelSetupError(f"hub_entry: {hub_entry!r} is not dino.txt's entry; use {HUB_ENTRY}")
        offline_hubs()
        share_gpu_with_torch()
        torch = import_torch()
        kwargs = coerce_options(kwargs, ints=("image_size",))
        verify = parse_bool(verify_checksum, "verify_checksum")
        head = require_weights(weights, "dinotxt-vitl16", verify_hash=verify)
        backbone = require_weights(backbone_weights, "dinov3-vitl16-backbone", verify_hash=verify)
        if not Path(bpe_vocab).is_file():
            raise ModelSetupError(
                f"bpe_vocab: no file at {bpe_vocab}; download bpe_simple_vocab_16e6.txt.gz "
                "(linked from the dinov3 README, MIT)"
            )
        if not (Path(dinov3_repo) / "hubconf.py").is_file():
            raise ModelSetupError(
                f"dinov3_repo: no hubconf.py in {dinov3_repo}; clone "
                "https://github.com/facebookresearch/dinov3 and pass its folder"
            )
        dev = resolve_device(device)
        model, tokenizer = torch.hub.load(
            str(dinov3_repo),
            HUB_ENTRY,
            source="local",
            weights=str(head),
            backbone_weights=str(backbone),
            bpe_path_or_url=str(bpe_vocab),
        )
        return cls(model.to(dev).eval(), tokenizer, device=dev, **kwargs)

    def _images(self, images: Any) -> Any:
        imgs = images_to_torch(images, self.device)
        imgs = resize_cover_crop(imgs, (self.image_size, self.image_size))
        return normalize_images(imgs, IMAGENET_MEAN, IMAGENET_STD)

    def encode_images(self, images: Any) -> jax.Array:
        """``(F, H, W, 3)`` -> ``(F, 2048)`` = ``[CLS part | mean-patch part]`` (not normalised)."""
        torch = import_torch()
        with torch.no_grad():
            feats = self.model.encode_image(self._images(images))
        if feats.ndim != 2 or feats.shape[1] != 2 * HALF:
            raise UpstreamOutputError(
                f"dino.txt encode_image: shape {tuple(feats.shape)}, expected (F, {2 * HALF})"
            )
        return to_jax(feats.float(), self.dtype, "image_features")

    def encode_patches(self, images: Any) -> jax.Array:
        """Patch features ``(F, h, w, 1024)``, ``h = w = image_size / 16``."""
        torch = import_torch()
        with torch.no_grad():
            out = self.model.encode_image_with_patch_tokens(self._images(images))
        if not isinstance(out, tuple) or len(out) != 3:
            raise UpstreamOutputError(
                "dino.txt encode_image_with_patch_tokens: expected the 3-tuple (features, patch_tokens, "
                f"backbone_patch_tokens), got {type(out).__name__} of length {len(out) if hasattr(out, '__len__') else '?'}"
            )
        patches = out[1]  # the vision head's tokens (the backbone's, out[2], are not text-aligned)
        n = self.image_size // PATCH_SIZE
        if patches.ndim != 3 or patches.shape[1] != n * n or patches.shape[2] != HALF:
            raise UpstreamOutputError(
                f"dino.txt patch tokens: shape {tuple(patches.shape)}, expected (F, {n * n}, {HALF})"
            )
        return to_jax(patches.float(), self.dtype, "patch_features").reshape(-1, n, n, HALF)

    def _encode_filled(self, texts: list[str]) -> Any:
        tokens = self.tokenizer.tokenize(texts)
        feats = self.model.encode_text(tokens.to(self.device))
        if isinstance(feats, tuple):  # some versions also return token features
            feats = feats[0]
        if feats.ndim != 2 or feats.shape[1] != 2 * HALF:
            raise UpstreamOutputError(
                f"dino.txt encode_text: shape {tuple(feats.shape)}, expected (P, {2 * HALF})"
            )
        return feats

    def encode_text(self, prompts: Sequence[str]) -> jax.Array:
        """``P`` prompts -> ``(P, 2048)`` unit vectors, averaged over the templates."""
        mean = text_over_templates(self._encode_filled, self.templates, prompts)
        return to_jax(mean, self.dtype, "text_features")

    def encode_text_patch_space(self, prompts: Sequence[str]) -> jax.Array:
        """``P`` prompts -> ``(P, 1024)``: the second half of the text embedding (patch space)."""
        mean = text_over_templates(lambda t: self._encode_filled(t)[:, HALF:], self.templates, prompts)
        return to_jax(mean, self.dtype, "text_patch_features")
