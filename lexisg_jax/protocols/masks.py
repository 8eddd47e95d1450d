"""The object segmenter's result: instance masks, features and scores of a room batch."""

from __future__ import annotations

from typing import Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp

from ..errors import field_error
from .checks import _check_dtype, _check_range, _check_shapes, _finite_problem, _leaf_arrays, check_frame_ids


@jdc.pytree_dataclass
class InstanceMasks:
    """Per-frame instance masks of one room batch (paper III.F).

    ``K`` instances over ``F`` frames. ``masks[f, y, x] == k`` (``1 <= k <= K``) means
    the pixel shows instance ``k - 1`` (row ``k - 1`` of ``features``, ``labels``,
    ``track_ids``, ``first_frame``, ``scores``); ``0`` is background / no instance.
    """

    frame_ids: jax.Array
    """``(F,)`` int, stream indices of the frames."""
    masks: jax.Array
    """``(F, H, W)`` int32 instance ids, ``0`` = none, ``k`` = instance ``k - 1``."""
    features: jax.Array
    """``(K, D)`` per-instance semantic features (e.g. CLIP), not necessarily normalised."""
    track_ids: jax.Array
    """``(K,)`` int, the tracker's id of each instance (unique)."""
    first_frame: jax.Array
    """``(K,)`` int, batch index (``0..F-1``) of the frame where the instance was seeded."""
    scores: jax.Array
    """``(K,)`` detection confidence in ``[0, 1]``."""
    labels: jdc.Static[Tuple[str, ...]] = ()
    """``K`` open-vocabulary labels (static: part of the tree structure)."""

    _SPECS = {
        "frame_ids": ("F",),
        "masks": ("F", "H", "W"),
        "features": ("K", "D"),
        "track_ids": ("K",),
        "first_frame": ("K",),
        "scores": ("K",),
    }
    _KINDS = {
        "frame_ids": "i",
        "masks": "i",
        "features": "f",
        "track_ids": "i",
        "first_frame": "i",
        "scores": "f",
    }

    def __post_init__(self) -> None:
        arrays = _leaf_arrays(self, list(self._SPECS))
        if arrays is None:
            return
        batch, sizes = _check_shapes("InstanceMasks", arrays, self._SPECS)
        for name, kind in self._KINDS.items():
            _check_dtype("InstanceMasks", name, arrays[name], kind)
        if sizes["F"] == 0:
            raise field_error("InstanceMasks.frame_ids", None, "empty batch (F = 0)")
        if not isinstance(self.labels, tuple) or not all(
            isinstance(s, str) for s in self.labels
        ):
            raise field_error("InstanceMasks.labels", None, "expected a tuple of str")
        if len(self.labels) != sizes["K"]:
            raise field_error(
                "InstanceMasks.labels",
                None,
                f"{len(self.labels)} labels for K = {sizes['K']} instances",
            )
        if not batch:
            check_frame_ids(arrays["frame_ids"], sizes["F"], "InstanceMasks.frame_ids")
            ids = onp.asarray(arrays["track_ids"])
            _, first, counts = onp.unique(ids, return_index=True, return_counts=True)
            if (counts > 1).any():
                dup = onp.flatnonzero(ids == ids[first[counts > 1][0]])
                raise field_error(
                    "InstanceMasks.track_ids", int(dup[1]), f"repeats track_ids[{dup[0]}]"
                )
        _check_range(
            "InstanceMasks", "masks", arrays["masks"], 0, sizes["K"] + 1, "an instance id"
        )
        _check_range(
            "InstanceMasks",
            "first_frame",
            arrays["first_frame"],
            0,
            sizes["F"],
            "a batch frame index",
        )

    @property
    def num_instances(self) -> int:
        return int(self.features.shape[-2])

    def is_finite(self) -> bool:
        """True when ``features`` and ``scores`` are finite."""
        return _finite_problem("InstanceMasks", self, ["features", "scores"]) is None

    def check_finite(self) -> "InstanceMasks":
        """Raise :class:`LexisgError` naming the first non-finite entry; else return self."""
        problem = _finite_problem("InstanceMasks", self, ["features", "scores"])
        if problem is not None:
            raise problem
        return self
