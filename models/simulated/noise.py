"""The noise levels of the simulated front end (:class:`SimulatedNoise`; the model is
described in :mod:`models.simulated`) and its seeded random streams."""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from lexisg_jax.errors import field_error


#: What the simulated front end takes from ground truth, in one sentence (for reports).
GROUND_TRUTH_USE = (
    "The simulated front end takes depth, camera poses and instance masks from the ground truth to simulate "
    "reconstruction (with errors driven by each batch's own content), pair poses and segmentation with "
    "model-like noise, and the rendered door/corridor pixel fractions for its door/corridor detector; its image "
    "features come from the pixels, and room ids, headings and poses never enter a cue, loop-closure or merge "
    "decision."
)

_PROBS = (
    "depth_outlier_prob", "failure_prob", "pair_failure_prob", "cue_miss_prob",
    "cue_false_positive_prob", "seg_miss_prob", "seg_label_noise",
)


@dataclass(frozen=True)
class SimulatedNoise:
    """Every noise level of the simulated front end (see the module docstring)."""

    seed: int = 0
    # reconstructor
    scale_log_std: float = 0.1
    rotation_drift: float = 0.5
    """Degrees of rotation error (std per axis) per metre from the anchor."""
    translation_drift: float = 0.01
    """Metres of translation error (std per axis) per metre from the anchor."""
    depth_log_std: float = 0.02
    depth_outlier_prob: float = 0.01
    depth_outlier_log_std: float = 0.5
    failure_prob: float = 0.02
    visit_gap: float = 10.0
    """A gap in a batch's frame ids over this many times its median gap starts a new visit."""
    min_covisibility: float = 0.1
    visit_rotation_std: float = 1.0
    """Degrees (per axis): extra error of a visit registered on shared content."""
    visit_translation_std: float = 0.03
    point_stride: int = 4
    """Room points are taken from every ``point_stride``-th pixel in each direction."""
    # pair model
    pair_scale_log_std: float = 0.05
    pair_rotation_std: float = 1.0
    """Degrees, per axis."""
    pair_translation_std: float = 0.03
    """Metres, per axis."""
    pair_failure_prob: float = 0.05
    pair_max_angle: float = 120.0
    # cue encoder
    feature_dim: int = 128
    image_weight: float = 1.0
    """Weight of the (unit-norm) projected image statistics."""
    cue_weight: float = 0.7
    feature_noise: float = 0.25
    cue_miss_prob: float = 0.05
    cue_false_positive_prob: float = 0.03
    # segmenter
    seg_miss_prob: float = 0.1
    seg_label_noise: float = 0.1
    seg_min_pixels: int = 20
    seg_feature_noise: float = 0.2

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "seed":
                continue
            if not np.isfinite(v) or v < 0:
                raise field_error(f"SimulatedNoise.{f.name}", None, f"{v} must be finite and >= 0")
        for name in _PROBS:
            if getattr(self, name) > 1:
                raise field_error(f"SimulatedNoise.{name}", None, f"{getattr(self, name)} > 1")
        if self.point_stride < 1 or self.feature_dim < 2:
            raise field_error("SimulatedNoise", None, "point_stride >= 1 and feature_dim >= 2 required")

    @staticmethod
    def zero(seed: int = 0, **changes: Any) -> "SimulatedNoise":
        """No noise, no failures, no misses (the ground truth itself), with ``changes``."""
        base = dict(
            scale_log_std=0.0, rotation_drift=0.0, translation_drift=0.0, depth_log_std=0.0,
            depth_outlier_prob=0.0, failure_prob=0.0, pair_scale_log_std=0.0, pair_rotation_std=0.0,
            pair_translation_std=0.0, pair_failure_prob=0.0, visit_rotation_std=0.0, visit_translation_std=0.0,
            min_covisibility=0.0, pair_max_angle=180.0, feature_noise=0.0,
            cue_miss_prob=0.0, cue_false_positive_prob=0.0, seg_miss_prob=0.0, seg_label_noise=0.0,
            seg_feature_noise=0.0,
        )
        base.update(changes)
        return SimulatedNoise(seed=seed, **base)  # type: ignore[arg-type]


def _rng(seed: int, tag: str, ids: Iterable[int]) -> np.random.Generator:
    h = hashlib.sha256(f"{tag}:{','.join(str(int(i)) for i in ids)}".encode()).digest()
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int.from_bytes(h[:8], "little")])
