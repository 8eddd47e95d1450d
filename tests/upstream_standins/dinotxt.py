"""Stand-ins for dino.txt (DINOv3's ``DINOTxt`` and tokenizer, DINOv2's ``DinoTxt``).

DINOv3's ``encode_image_with_patch_tokens`` returns upstream's 3-tuple
``(features (B, 2048), patch_tokens (B, N, 1024), backbone_patch_tokens (B, N, 1024))``:
``patch_tokens`` are the vision head's (aligned with the text's second half),
``backbone_patch_tokens`` the raw backbone's (here a different, known map).
"""

from __future__ import annotations

import torch


class Tokenizer:
    """``tokenize(texts, context_length=77) -> LongTensor (P, 77)``."""

    def tokenize(self, texts, context_length: int = 77):
        if isinstance(texts, str):
            texts = [texts]
        out = torch.zeros(len(texts), context_length, dtype=torch.long)
        for i, t in enumerate(texts):
            codes = [ord(c) % 997 for c in t][:context_length]
            out[i, : len(codes)] = torch.tensor(codes)
        return out


def text_vector(tokens, dim):
    gen = torch.Generator().manual_seed(int(tokens.sum()) % (2**31))
    return torch.randn(dim, generator=gen, dtype=torch.float64)


class DINOTxt(torch.nn.Module):
    """DINOv3 dino.txt: image embedding = [CLS half (0.25) | mean of the head's patch tokens]."""

    patch_size = 16

    def __init__(self):
        super().__init__()
        self.logit_scale = torch.nn.Parameter(torch.ones(1))
        self.seen = []

    def _tokens(self, image):
        b, _, h, w = image.shape
        n = (h // self.patch_size) * (w // self.patch_size)
        pooled = torch.nn.functional.avg_pool2d(image.double(), self.patch_size).flatten(2).transpose(1, 2)
        head = torch.cat([pooled, torch.zeros(b, n, 1024 - 3, dtype=torch.float64)], -1)
        backbone = torch.full((b, n, 1024), -1.0, dtype=torch.float64)
        cls = torch.full((b, 1024), 0.25, dtype=torch.float64)
        return cls, head, backbone

    def encode_image_with_patch_tokens(self, image: torch.Tensor, normalize: bool = False):
        cls, head, backbone = self._tokens(image)
        feats = torch.cat([cls, head.mean(1)], -1)
        return (torch.nn.functional.normalize(feats, dim=-1) if normalize else feats), head, backbone

    def encode_image(self, image: torch.Tensor, normalize: bool = False) -> torch.Tensor:
        self.seen.append(image)
        feats = self.encode_image_with_patch_tokens(image)[0]
        return torch.nn.functional.normalize(feats, dim=-1) if normalize else feats

    def encode_text(self, text: torch.Tensor, normalize: bool = False) -> torch.Tensor:
        feats = torch.stack([text_vector(t, 2048) for t in text])
        return torch.nn.functional.normalize(feats, dim=-1) if normalize else feats


class DinoV2DinoTxt(torch.nn.Module):
    """DINOv2's dino.txt: ``get_visual_class_and_patch_tokens``, 14 px patches, no
    ``encode_image_with_patch_tokens``."""

    patch_size = 14

    def get_visual_class_and_patch_tokens(self, image):
        b, _, h, w = image.shape
        n = (h // 14) * (w // 14)
        return torch.zeros(b, 1024), torch.zeros(b, n, 1024)

    def encode_image(self, image, normalize=False):
        return torch.zeros(image.shape[0], 2048)

    def encode_text(self, text, normalize=False):
        return torch.zeros(text.shape[0], 2048)
