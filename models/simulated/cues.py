"""The simulated cue encoder: image features from pixel statistics, prompts as
concept vectors, a door / corridor detector with misses and false alarms."""

from __future__ import annotations

import re
from typing import Any, Dict, Optional, Sequence

import cv2
import numpy as np
from jax import numpy as jnp

from lexisg_jax.errors import field_error
from lexisg_jax.synthetic.groundtruth import CLASS_NAMES

from .frames import _images_np, _SimulatedModel
from .noise import _rng


_SYNONYMS = {
    "door": ("door", "doors", "doorway", "doorways", "door frame", "door frames", "doorframe", "entrance", "open door"),
    "corridor": ("corridor", "corridors", "hallway", "hallways", "hall", "passage", "passageway"),
    "sofa": ("couch", "couches", "sofas"),
    "shelf": ("shelves", "bookshelf", "bookshelves", "bookcase"),
    "plant": ("potted plant", "plants", "houseplant"),
    "tv": ("television", "monitor", "screen", "tvs"),
    "cabinet": ("cupboard", "wardrobe", "cabinets", "nightstand", "dresser"),
    "table": ("tables", "coffee table", "dining table"),
}
_CONCEPT: Dict[str, str] = {}
for _c, _words in _SYNONYMS.items():
    for _w in _words:
        _CONCEPT[_w] = _c
for _name in CLASS_NAMES:
    _CONCEPT.setdefault(_name, _name)
    _CONCEPT.setdefault(_name.replace("_", " "), _name)
    _CONCEPT.setdefault(_name + "s", _name)


def prompt_concept(prompt: str) -> str:
    """The concept a prompt names (lower case, articles and 'a photo of' removed)."""
    t = re.sub(r"[^a-z ]+", " ", prompt.lower()).strip()
    t = re.sub(r"^(a |an )?(photo|picture|image) of ", "", t)
    t = re.sub(r"^(a|an|the) ", "", t)
    t = re.sub(r"\s+", " ", t).strip()
    return _CONCEPT.get(t, t)


def concept_vector(concept: str, dim: int, seed: int) -> np.ndarray:
    """Fixed random unit vector of a concept (hash of the concept and the seed)."""
    rng = _rng(seed, "concept:" + concept, ())
    v = rng.normal(size=dim)
    return v / np.linalg.norm(v)


#: Length of :func:`image_statistics`.
N_STATISTICS = 36 + 96 + 24 + 8 + 8


def image_statistics(image: np.ndarray) -> np.ndarray:
    """Colour and gradient statistics of one RGB image, ``(172,)``, roughly centred.

    Layout-bound: the mean colour of a 4 x 3 grid (36) and magnitude-weighted
    gradient-orientation histograms (8 bins) of the same grid (96). Global (the
    same from any viewpoint that sees the same surfaces): a hue histogram (12 bins)
    weighted by saturation and one weighted by brightness (12), a brightness
    histogram (8) and a gradient-orientation histogram (8). Computed on a 32 x 24
    thumbnail, so any resolution works; the global part weighs three times the
    layout part, so views of one place from different headings stay alike."""
    img = np.asarray(image)
    img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    th = cv2.resize(img, (32, 24), interpolation=cv2.INTER_AREA)
    cells = th.reshape(3, 8, 4, 8, 3)
    colour = (cells.mean(axis=(1, 3)).reshape(-1) - 0.45) * 2.0
    gray = th @ np.array([0.299, 0.587, 0.114], np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx**2 + gy**2)
    ori = ((np.arctan2(gy, gx) % np.pi) / np.pi * 8).astype(int) % 8
    hist = np.zeros((3, 4, 8), np.float32)
    np.add.at(hist, ((np.arange(24) // 8)[:, None].repeat(32, 1), (np.arange(32) // 8)[None, :].repeat(24, 0), ori), mag)
    glob_ori = hist.sum(axis=(0, 1))
    hist = hist / (hist.sum(axis=2, keepdims=True) + 1e-6) - 1.0 / 8
    glob_ori = glob_ori / (glob_ori.sum() + 1e-6) - 1.0 / 8
    hsv = cv2.cvtColor(np.clip(th, 0, 1), cv2.COLOR_RGB2HSV)
    hbin = (hsv[..., 0].reshape(-1) / 30.0).astype(int) % 12
    hue_s = np.bincount(hbin, weights=hsv[..., 1].reshape(-1), minlength=12).astype(np.float32)
    hue_v = np.bincount(hbin, weights=hsv[..., 2].reshape(-1), minlength=12).astype(np.float32)
    hue_s = hue_s / (hue_s.sum() + 1e-6) - 1.0 / 12
    hue_v = hue_v / (hue_v.sum() + 1e-6) - 1.0 / 12
    val = np.bincount(np.minimum((gray.reshape(-1) * 8).astype(int), 7), minlength=8).astype(np.float32)
    val = val / val.sum() - 1.0 / 8
    layout = np.concatenate([colour, 3.0 * hist.reshape(-1)])
    glob = np.concatenate([hue_s, hue_v, val, glob_ori]) * 8.0
    return np.concatenate([layout / max(float(np.linalg.norm(layout)), 1e-6),
                           3.0 * glob / max(float(np.linalg.norm(glob)), 1e-6)])


class SimulatedCueEncoder(_SimulatedModel):
    """Simulated image/text embedding (``CueEncoder`` protocol).

    Image features come from the pixels: a fixed random projection (seeded by
    ``SimulatedNoise.seed``) of :func:`image_statistics`, plus the door / corridor
    concept vectors when the simulated detector fires, plus noise. The detector
    reads only what the frame's instance render shows (the door and corridor pixel
    fractions), with calibrated misses and false alarms; never the room id, the
    heading or the pose."""

    name = "simulated-cue-encoder"

    def _v(self, concept: str) -> np.ndarray:
        return concept_vector(concept, self.noise.feature_dim, self.noise.seed)

    def _projection(self) -> np.ndarray:
        P = getattr(self, "_P", None)
        if P is None:
            rng = _rng(self.noise.seed, "projection", ())
            P = rng.normal(size=(self.noise.feature_dim, N_STATISTICS)) / np.sqrt(N_STATISTICS)
            self._P = P
        return P

    def encode_text(self, prompts: Sequence[str]) -> Any:
        if isinstance(prompts, str) or len(prompts) == 0:
            raise field_error("prompts", None, "expected a non-empty sequence of strings")
        return jnp.asarray(np.stack([self._v(prompt_concept(str(p))) for p in prompts]))

    def encode_images(self, images: Any) -> Any:
        imgs = _images_np(images, "images")
        ids = [self._index.lookup(im, f"images[{k}]") for k, im in enumerate(imgs)]
        return jnp.asarray(self.encode_frames(ids, imgs))

    def encode_frames(self, frame_ids: Sequence[int], images: Optional[np.ndarray] = None) -> np.ndarray:
        """Features ``(F, D)`` of frames given by id (their images: ``images`` or the source's)."""
        nz = self.noise
        D = nz.feature_dim
        P = self._projection()
        th = self.source.thresholds if hasattr(self.source, "thresholds") else None
        door_t = th.door if th is not None else 0.05
        corr_t = th.corridor if th is not None else 0.3
        out = np.zeros((len(frame_ids), D))
        for k, i in enumerate(frame_ids):
            rng = _rng(nz.seed, "cue", (i,))
            img = images[k] if images is not None else self.source.rgb(int(i))
            g = P @ image_statistics(img)
            f = nz.image_weight * g / max(float(np.linalg.norm(g)), 1e-12)
            info = self.source.frame_info(int(i))  # only the rendered door / corridor fractions are read
            for cue, frac, thr in (("door", info.door_fraction, door_t), ("corridor", info.corridor_fraction, corr_t)):
                u = rng.random()
                present = frac >= thr
                on = (u >= nz.cue_miss_prob) if present else (u < nz.cue_false_positive_prob)
                if on:
                    f = f + nz.cue_weight * self._v(cue)
            f = f + nz.feature_noise * rng.normal(size=D) / np.sqrt(D)
            out[k] = f / np.linalg.norm(f)
        return out
