"""The image-only front-end as the mapper sees it: reconstructor, cue encoder, segmenter.

Registered as the ``image`` entry point of ``lexisg_jax.front_ends`` (this module), and
the default of ``lexisg run`` and ``lexisg demo``. :func:`make_image_frontend` builds

* ``reconstructor``: :class:`~.reconstructor.ImageReconstructor` (COLMAP per room
  batch; its ``relative_pose`` is the two-view pair estimator of :mod:`.pairs`);
* ``cue_encoder``: :class:`NoveltyCueEncoder`, which turns pixel novelty into the
  transition score the mapper's unchanged hysteresis reads;
* ``segmenter``: None. No weight-free open-vocabulary segmenter exists, so the image
  front-end maps rooms and geometry only; objects come from a segmenter the user names,
  or on synthetic data from the simulated one (the command line says which).

How novelty becomes a cue score. The mapper scores a frame by a softmax over its
cosine similarity to the *transition* and *interior* prompt embeddings
(:func:`lexisg_jax.rooms.cues.cue_scores`, temperature ``tau``). This encoder embeds every
transition prompt as the unit vector ``e_0`` and every interior prompt as ``e_1`` (a
pixel descriptor has no text space, see :mod:`.cues`). A frame's feature is
``[w cos(a), w sin(a), sqrt(1 - w^2) d]`` with ``d`` the 88-D appearance descriptor
and the angle ``a`` chosen so that the transition probability is exactly
``sigmoid(sharpness * (novelty - threshold))``: above 0.5 when the frame looks unlike
the frames a few steps back. Novelty is measured against a *lagged* window (frames
``lag + 1 .. lag + window`` before), so it stays high for about ``lag`` frames after
entering a new space, long enough for the hysteresis' persistence, and falls once the
window has filled with the new room. The window is long (40 frames after a lag of 10):
a camera turning on the spot inside a room sees a new direction every frame, and a
short window would call every turn a new room; 40 frames hold a whole turn. On the
rendered walkthroughs of one world (3 fps; not one of the evaluation worlds' seeds)
runs of 4 frames above the threshold inside rooms went from 34 to 9 against lag 6 /
window 12, and the room changes with such a run near them from 7 to 8 of 12. The descriptor part carries the appearance into
the mapper's loop-closure candidates (cosine of frame features against ``tau_s``); the
cue part changes those cosines by at most ``w^2``. Candidates are then verified
geometrically by the mapper, as in the paper.

The encoder keeps the recent descriptors: it is meant for one stream, in order
(``reset()`` starts another).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import Any, Deque, Optional, Sequence, Tuple

import jax
import numpy as np
from jax import numpy as jnp

from lexisg_jax.rooms.cues import DEFAULT_TEMPERATURE, DEFAULT_TRANSITION_PROMPTS
from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import check_images

from .cues import describe
from .reconstructor import ImageFrontendConfig, ImageReconstructor

__all__ = ["ImageFrontEnd", "NoveltyCueEncoder", "lagged_novelty", "make_image_frontend"]

SEGMENTER_NOTE = ("objects: the image front-end has no segmenter (no weight-free open-vocabulary "
                  "segmenter exists); the map holds rooms and geometry only")


def lagged_novelty(history: np.ndarray, descriptor: np.ndarray, lag: int, window: int) -> float:
    """``1 - max cos(descriptor, h)`` over the ``window`` rows of ``history`` that lie
    ``lag + 1 .. lag + window`` rows before the end (the newest row is the frame just
    before). 0 while the history is shorter than ``lag + 1`` rows."""
    n = history.shape[0]
    stop = n - lag
    if stop <= 0:
        return 0.0
    ref = history[max(0, stop - window):stop]
    return float(np.clip(1.0 - np.max(ref @ descriptor), 0.0, 1.0))


class NoveltyCueEncoder:
    """A :class:`~lexisg_jax.protocols.CueEncoder` from pixel appearance (module docstring)."""

    name = "image-novelty"
    simulated = False

    def __init__(self, lag: int = 10, window: int = 40, threshold: float = 0.07, sharpness: float = 60.0,
                 weight: float = 0.25, temperature: float = DEFAULT_TEMPERATURE,
                 transition_prompts: Sequence[str] = DEFAULT_TRANSITION_PROMPTS) -> None:
        if lag < 0 or window < 1:
            raise LexisgError(f"NoveltyCueEncoder: lag {lag} must be >= 0 and window {window} >= 1")
        if not 0.0 < weight < 1.0:
            raise LexisgError(f"NoveltyCueEncoder.weight: {weight} not in (0, 1)")
        self.lag, self.window, self.threshold, self.sharpness = int(lag), int(window), float(threshold), float(sharpness)
        self.weight, self.temperature = float(weight), float(temperature)
        self.transition_prompts = tuple(transition_prompts)
        self._counts: Tuple[int, int] = (len(DEFAULT_TRANSITION_PROMPTS), 7)
        self._history: Deque[np.ndarray] = deque(maxlen=self.lag + self.window)
        self.novelty: list = []
        """Novelty of every frame encoded since the last ``reset()``."""

    @property
    def dim(self) -> int:
        return 2 + 88

    def reset(self) -> None:
        self._history.clear()
        self.novelty = []

    def _angle(self, novelty: float) -> float:
        n_t, n_i = self._counts
        logit = self.sharpness * (novelty - self.threshold) - math.log(n_t / n_i)
        x = float(np.clip(logit * self.temperature / self.weight, -math.sqrt(2) + 1e-9, math.sqrt(2) - 1e-9))
        return math.acos(x / math.sqrt(2)) - math.pi / 4  # cos(a) - sin(a) = x

    def encode_images(self, images: jax.Array) -> jax.Array:
        check_images(images)
        arr = np.asarray(images)
        if arr.dtype != np.uint8:
            arr = np.rint(np.clip(arr, 0, 1) * 255).astype(np.uint8)
        out = np.zeros((arr.shape[0], self.dim))
        w = self.weight
        for k, im in enumerate(arr):
            d = describe(im)
            hist = np.stack(self._history) if self._history else np.zeros((0, d.size))
            nov = lagged_novelty(hist, d, self.lag, self.window)
            self._history.append(d)
            self.novelty.append(nov)
            a = self._angle(nov)
            out[k, :2] = w * math.cos(a), w * math.sin(a)
            out[k, 2:] = math.sqrt(1 - w * w) * d
        return jnp.asarray(out, jnp.float32)

    def encode_text(self, prompts: Sequence[str]) -> jax.Array:
        prompts = list(prompts)
        is_t = np.array([p in self.transition_prompts for p in prompts])
        if not is_t.any() or is_t.all():
            raise LexisgError("NoveltyCueEncoder.encode_text: expects transition prompts "
                              f"({', '.join(self.transition_prompts)}) and interior prompts together")
        self._counts = (int(is_t.sum()), int((~is_t).sum()))
        emb = np.zeros((len(prompts), self.dim))
        emb[is_t, 0] = 1.0
        emb[~is_t, 1] = 1.0
        return jnp.asarray(emb, jnp.float32)


@dataclasses.dataclass(frozen=True)
class ImageFrontEnd:
    """The image-only front-end's models (``segmenter`` None: see the module docstring)."""

    reconstructor: ImageReconstructor
    cue_encoder: NoveltyCueEncoder
    segmenter: Optional[Any] = None
    simulated: bool = False
    segmenter_note: str = SEGMENTER_NOTE


def make_image_frontend(intrinsics: Optional[Sequence[float]] = None, fov_deg: Optional[float] = None,
                        config: Optional[ImageFrontendConfig] = None, **cue_options: Any) -> ImageFrontEnd:
    """The image front-end: intrinsics ``(fx, fy, cx, cy)`` when known, else a horizontal
    field of view (default 60 degrees), refined by bundle adjustment."""
    # A failed batch raises its reason (the mapper records it with the failed room).
    cfg = config or ImageFrontendConfig(on_failure="raise")
    if intrinsics is not None:
        cfg = dataclasses.replace(cfg, intrinsics=tuple(float(v) for v in intrinsics))
    if fov_deg is not None:
        if not 1.0 <= float(fov_deg) <= 179.0:
            raise LexisgError(f"--fov {fov_deg}: outside [1, 179] degrees")
        cfg = dataclasses.replace(cfg, fov_deg=float(fov_deg))
    return ImageFrontEnd(ImageReconstructor(cfg), NoveltyCueEncoder(**cue_options))
