"""The reconstructor's results: a room batch's reconstruction and a pair's relative pose."""

from __future__ import annotations

from typing import Optional

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError, field_error
from ..sim3 import Sim3
from .checks import (
    IDENTITY_TOLERANCE, _check_dtype, _check_range, _check_shapes, _finite_problem, _first_bad,
    _fmt_index, _leaf_arrays, check_frame_ids,
)


@jdc.pytree_dataclass
class RoomReconstruction:
    """One room batch reconstructed by a feed-forward model (paper III.C).

    ``F`` frames of ``H x W`` pixels, ``P`` room points. The room frame is the camera
    frame of frame 0 (``poses[0]`` is the identity). Non-finite values are allowed
    (a failed reconstruction); see :meth:`is_finite` / :meth:`check_finite`.
    """

    frame_ids: jax.Array
    """``(F,)`` int, stream indices of the frames (non-negative, unique)."""
    poses: Sim3
    """``(F,)`` camera-to-room poses ``T_r,f``; ``poses[0]`` is the identity."""
    depth: jax.Array
    """``(F, H, W)`` z-depth in camera units (0 or NaN where unknown)."""
    intrinsics: jax.Array
    """``(F, 3, 3)`` pinhole matrices ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, pixels."""
    confidence: jax.Array
    """``(F, H, W)`` per-pixel confidence, larger is better (model-specific scale)."""
    points: jax.Array
    """``(P, 3)`` room point cloud in the room frame."""
    point_colors: jax.Array
    """``(P, 3)`` RGB in ``[0, 1]``."""
    point_frame: jax.Array
    """``(P,)`` int, the batch index (``0..F-1``, not the stream id) each point came from."""
    point_confidence: jax.Array
    """``(P,)`` confidence of each point (same scale as ``confidence``)."""

    _SPECS = {
        "frame_ids": ("F",),
        "poses": ("F", 8),
        "depth": ("F", "H", "W"),
        "intrinsics": ("F", 3, 3),
        "confidence": ("F", "H", "W"),
        "points": ("P", 3),
        "point_colors": ("P", 3),
        "point_frame": ("P",),
        "point_confidence": ("P",),
    }
    _KINDS = {
        "frame_ids": "i",
        "poses": "f",
        "depth": "f",
        "intrinsics": "f",
        "confidence": "f",
        "points": "f",
        "point_colors": "f",
        "point_frame": "i",
        "point_confidence": "f",
    }

    def __post_init__(self) -> None:
        arrays = _leaf_arrays(self, list(self._SPECS))
        if arrays is None:
            return
        batch, sizes = _check_shapes("RoomReconstruction", arrays, self._SPECS)
        for name, kind in self._KINDS.items():
            _check_dtype("RoomReconstruction", name, arrays[name], kind)
        if sizes["F"] == 0:
            raise field_error("RoomReconstruction.frame_ids", None, "empty batch (F = 0)")
        if not batch:
            check_frame_ids(arrays["frame_ids"], sizes["F"], "RoomReconstruction.frame_ids")
        _check_range(
            "RoomReconstruction",
            "point_frame",
            arrays["point_frame"],
            0,
            sizes["F"],
            "a batch frame index",
        )
        first = onp.asarray(arrays["poses"])[..., 0, :]
        ident = onp.array([1.0, 0, 0, 0, 0, 0, 0, 0])
        # q and -q are the same rotation.
        err = onp.minimum(
            onp.abs(first - ident).max(-1),
            onp.abs(first - ident * onp.array([-1.0, 1, 1, 1, 1, 1, 1, 1])).max(-1),
        )
        bad = onp.isfinite(first).all(-1) & (err > IDENTITY_TOLERANCE)
        if bad.any():
            where = _first_bad(onp.atleast_1d(bad)) + (0,) if batch else (0,)
            raise field_error(
                "RoomReconstruction.poses",
                _fmt_index(where),
                f"the first pose must be the identity (room frame = first camera), "
                f"got parameters {onp.round(first[bad][0], 6).tolist()}; "
                "use RoomReconstruction.reanchored",
            )

    @property
    def num_frames(self) -> int:
        return int(self.depth.shape[-3])

    def is_finite(self) -> bool:
        """True when every floating field is finite (NaN/inf mark a failed model call)."""
        return _finite_problem("RoomReconstruction", self, list(self._SPECS)) is None

    def check_finite(self) -> "RoomReconstruction":
        """Raise :class:`LexisgError` naming the first non-finite entry; else return self."""
        problem = _finite_problem("RoomReconstruction", self, list(self._SPECS))
        if problem is not None:
            raise problem
        return self

    @staticmethod
    def reanchored(
        frame_ids: jax.Array,
        poses: Sim3,
        depth: jax.Array,
        intrinsics: jax.Array,
        confidence: jax.Array,
        points: jax.Array,
        point_colors: jax.Array,
        point_frame: jax.Array,
        point_confidence: jax.Array,
    ) -> "RoomReconstruction":
        """Build a reconstruction from poses/points in any world frame.

        Poses and points are re-expressed in the camera frame of frame 0
        (``T_0^-1 T_f``, ``T_0^-1 p``); depth is in camera units and unchanged.
        """
        inv0 = jax.tree.map(lambda x: x[0], poses).inverse()
        new_poses = inv0 @ poses
        # Exact identity for frame 0 (removes round-off).
        new_params = new_poses.wxyz_xyz_logs.at[0].set(
            jnp.array([1.0, 0, 0, 0, 0, 0, 0, 0], new_poses.wxyz_xyz_logs.dtype)
        )
        return RoomReconstruction(
            frame_ids=frame_ids,
            poses=Sim3(wxyz_xyz_logs=new_params),
            depth=depth,
            intrinsics=intrinsics,
            confidence=confidence,
            points=inv0.apply(points),
            point_colors=point_colors,
            point_frame=point_frame,
            point_confidence=point_confidence,
        )


@jdc.pytree_dataclass
class PairEstimate:
    """Relative poses of ``M`` image pairs (paper III.D, ``T_pq``).

    ``T_pq[m]`` is the pose of camera ``q`` in camera ``p``'s frame (q-camera to
    p-camera), so ``T_r,q = T_r,p @ T_pq``. Its translation must be in the units of
    the room reconstructions it is combined with (eq. 2); with metric models
    (MapAnything) that is metres for both. Its scale part carries any known ratio of
    units (1 for metric models). A pair the model could not estimate has
    ``valid = False`` (its ``T_pq`` may be NaN).
    """

    T_pq: Sim3
    """``(M,)`` relative poses."""
    confidence: jax.Array
    """``(M,)`` model confidence, larger is better (model-specific scale; >= 0)."""
    valid: jax.Array
    """``(M,)`` bool."""

    _SPECS = {"T_pq": ("M", 8), "confidence": ("M",), "valid": ("M",)}
    _KINDS = {"T_pq": "f", "confidence": "f", "valid": "b"}

    def __post_init__(self) -> None:
        arrays = _leaf_arrays(self, list(self._SPECS))
        if arrays is None:
            return
        _check_shapes("PairEstimate", arrays, self._SPECS)
        for name, kind in self._KINDS.items():
            _check_dtype("PairEstimate", name, arrays[name], kind)

    def is_finite(self) -> bool:
        """True when every *valid* pair is finite."""
        return self._problem() is None

    def check_finite(self) -> "PairEstimate":
        """Raise :class:`LexisgError` naming the first non-finite valid pair."""
        problem = self._problem()
        if problem is not None:
            raise problem
        return self

    def _problem(self) -> Optional[LexisgError]:
        valid = onp.asarray(self.valid)
        for name in ("T_pq", "confidence"):
            value = getattr(self, name)
            array = onp.asarray(value.wxyz_xyz_logs if isinstance(value, Sim3) else value)
            if array.ndim > valid.ndim:
                bad = ~onp.isfinite(array).all(axis=tuple(range(valid.ndim, array.ndim)))
            else:
                bad = ~onp.isfinite(array)
            bad &= valid
            if bad.any():
                return field_error(
                    f"PairEstimate.{name}", _fmt_index(_first_bad(bad)), "not finite"
                )
        return None
