"""Appearance cues from pixels: a global colour + gradient descriptor per frame.

Where this differs from the paper's dino.txt cues: the paper scores each frame by
the cosine similarity of a DINO image feature to *text* prompts ("doorway",
"corridor", ... against "room", "office", ...), so a transition is recognised by
what the frame shows. A weight-free descriptor has no text space: it cannot tell a
doorway from a wall, only that the view looks different from the frames before it.
So this module gives

* :class:`AppearanceEncoder` -- per-frame descriptors (``encode_images``); its
  ``encode_text`` refuses with a clear error, as there is nothing to embed text into;
* :func:`transition_scores` -- *novelty* in ``[0, 1]``: one minus the best cosine
  similarity of a frame to the ``window`` frames before it; a sustained rise marks
  entering a new space, and it feeds the same hysteresis as the text score;
* :func:`room_descriptor` / :func:`room_similarity` -- a room's mean descriptor and
  their cosine, to propose loop-closure candidates that are then verified
  geometrically (as in the paper).

The descriptor (``D = 88``): a hue x saturation histogram (8 x 4) of the pixels that
have colour, a brightness histogram (8), and gradient-orientation histograms (8 bins,
magnitude-weighted) over a 2 x 3 grid of cells (48), each block square-rooted
(Hellinger) and L2-normalised, then weighted and normalised together. It is cheap
(cv2, a few ms per frame at 320 x 240) and insensitive to small camera motion.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import jax
import numpy as np
from jax import numpy as jnp

from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import check_images

__all__ = ["AppearanceEncoder", "describe", "room_descriptor", "room_similarity", "transition_scores"]

_WEIGHTS = (1.0, 0.5, 1.0)  # colour, brightness, gradient blocks


def _block(h: np.ndarray) -> np.ndarray:
    h = np.sqrt(np.maximum(h.astype(np.float64), 0.0))
    n = np.linalg.norm(h)
    return h / n if n > 0 else h


def describe(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB -> ``(88,)`` unit descriptor."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    coloured = (hsv[..., 1] > 40) & (hsv[..., 2] > 30)
    hs = cv2.calcHist([hsv], [0, 1], coloured.astype(np.uint8), [8, 4], [0, 180, 40, 256]).ravel()
    v = cv2.calcHist([hsv], [2], None, [8], [0, 256]).ravel()
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    mag, ang = cv2.cartToPolar(gx, gy)
    bins = np.minimum((ang % np.pi) / np.pi * 8, 7).astype(int)  # unsigned orientation
    h, w = grey.shape
    cells = []
    for r in range(2):
        for c in range(3):
            sl = (slice(r * h // 2, (r + 1) * h // 2), slice(c * w // 3, (c + 1) * w // 3))
            cells.append(np.bincount(bins[sl].ravel(), mag[sl].ravel(), 8))
    out = np.concatenate([_WEIGHTS[0] * _block(hs), _WEIGHTS[1] * _block(v),
                          _WEIGHTS[2] * _block(np.concatenate(cells))])
    return out / np.linalg.norm(out)


class AppearanceEncoder:
    """Per-frame appearance descriptors; a :class:`~lexisg_jax.protocols.CueEncoder`
    in shape only (there is no text space, see the module docstring)."""

    dim = 88

    def encode_images(self, images: jax.Array) -> jax.Array:
        check_images(images)
        arr = np.asarray(images)
        if arr.dtype != np.uint8:
            arr = np.rint(np.clip(arr, 0, 1) * 255).astype(np.uint8)
        return jnp.asarray(np.stack([describe(im) for im in arr]), jnp.float32)

    def encode_text(self, prompts: Sequence[str]) -> jax.Array:
        raise LexisgError(
            "AppearanceEncoder.encode_text: a pixel descriptor has no text space; "
            "use models.image.cues.transition_scores (novelty) for room cues"
        )


@jax.jit
def transition_scores(features: jax.Array, window: int = 10) -> jax.Array:
    """``(F, D)`` descriptors -> ``(F,)`` novelty ``1 - max cos`` against the previous
    ``window`` frames (0 for the first frame), clipped to ``[0, 1]``."""
    f = features / jnp.maximum(jnp.linalg.norm(features, axis=-1, keepdims=True), 1e-12)
    sim = f @ f.T
    i = jnp.arange(f.shape[0])
    lag = i[:, None] - i[None, :]
    before = (lag >= 1) & (lag <= window)
    best = jnp.max(jnp.where(before, sim, -jnp.inf), axis=1)
    return jnp.where(jnp.isfinite(best), jnp.clip(1.0 - best, 0.0, 1.0), 0.0)


def room_descriptor(features: jax.Array) -> jax.Array:
    """``(F, D)`` descriptors of a room's frames -> ``(D,)`` unit mean."""
    f = features / jnp.maximum(jnp.linalg.norm(features, axis=-1, keepdims=True), 1e-12)
    m = f.mean(0)
    return m / jnp.maximum(jnp.linalg.norm(m), 1e-12)


def room_similarity(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cosine similarity of room descriptors ``(..., D)``."""
    return jnp.sum(a * b, -1) / jnp.maximum(jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(b, axis=-1), 1e-12)
