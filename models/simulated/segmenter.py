"""The simulated segmenter: ground-truth object masks with misses, wrong labels and
the tracker's own ids (``ObjectSegmenter`` protocol)."""

from __future__ import annotations

from typing import Any, List, Tuple

import numpy as np
from jax import numpy as jnp

from lexisg_jax.errors import field_error
from lexisg_jax.protocols import InstanceMasks
from lexisg_jax.synthetic.groundtruth import CLASS_NAMES, STRUCTURE_CLASSES

from .cues import concept_vector, prompt_concept
from .frames import _frame_ids_np, _images_np, _SimulatedModel
from .noise import _rng


_OBJECT_CLASSES = tuple(c for c in CLASS_NAMES if c not in STRUCTURE_CLASSES)


class SimulatedSegmenter(_SimulatedModel):
    """Simulated open-vocabulary detection + tracking (``ObjectSegmenter`` protocol)."""

    name = "simulated-segmenter"

    def track_id(self, instance_id: int) -> int:
        """The tracker's id of an object: its own numbering (first seen, first
        numbered, from 1), not the ground-truth instance id."""
        table = self.__dict__.setdefault("_tracks", {})
        if int(instance_id) not in table:
            table[int(instance_id)] = len(table) + 1
        return table[int(instance_id)]

    def instance_of(self, track_id: int) -> int:
        """Ground-truth instance of a track id (for tests and evaluation only)."""
        return {v: k for k, v in self.__dict__.get("_tracks", {}).items()}[int(track_id)]

    def label_of(self, instance_id: int) -> str:
        """The (possibly wrong, fixed per object) label this segmenter gives an object."""
        info = self.source.instances[int(instance_id)]
        rng = _rng(self.noise.seed, "label", (instance_id,))
        if rng.random() < self.noise.seg_label_noise:
            others = [c for c in _OBJECT_CLASSES if c != info.label]
            return others[int(rng.integers(len(others)))]
        return info.label

    def segment(self, images: Any, frame_ids: Any) -> InstanceMasks:
        imgs = _images_np(images, "images")
        ids = _frame_ids_np(frame_ids, imgs.shape[0], self.source)
        nz = self.noise
        gt = np.stack([np.asarray(self.source.instance(int(i))) for i in ids])
        if gt.shape[1:] != imgs.shape[1:3]:
            raise field_error("images", None, f"size {imgs.shape[2]}x{imgs.shape[1]} differs from the source's")
        objects = {k for k, v in self.source.instances.items() if v.is_object}
        masks = np.zeros(gt.shape, np.int32)
        rows: List[Tuple[int, int]] = []  # (instance id, first batch frame)
        for f, i in enumerate(ids):
            present, counts = np.unique(gt[f], return_counts=True)
            for inst, cnt in zip(present, counts):
                inst = int(inst)
                if inst == 0 or inst not in objects or cnt < nz.seg_min_pixels:
                    continue
                if _rng(nz.seed, "miss", (inst, i)).random() < nz.seg_miss_prob:
                    continue
                k = next((r for r, (j, _) in enumerate(rows) if j == inst), None)
                if k is None:
                    rows.append((inst, f))
                    k = len(rows) - 1
                masks[f][gt[f] == inst] = k + 1
        D = nz.feature_dim
        labels = tuple(self.label_of(inst) for inst, _ in rows)
        feats = np.zeros((len(rows), D))
        scores = np.zeros(len(rows))
        for k, (inst, _) in enumerate(rows):
            rng = _rng(nz.seed, "segfeat", (inst,))
            v = concept_vector(prompt_concept(labels[k]), D, nz.seed)
            v = v + nz.seg_feature_noise * rng.normal(size=D) / np.sqrt(D)
            feats[k] = v / np.linalg.norm(v)
            scores[k] = float(rng.uniform(0.6, 1.0)) if nz.seg_feature_noise > 0 else 1.0
        return InstanceMasks(
            frame_ids=jnp.asarray(ids, dtype=jnp.int32),
            masks=jnp.asarray(masks),
            features=jnp.asarray(feats),
            track_ids=jnp.asarray(np.array([self.track_id(r[0]) for r in rows], np.int32)),
            first_frame=jnp.asarray(np.array([r[1] for r in rows], np.int32)),
            scores=jnp.asarray(scores),
            labels=labels,
        )
