"""Typed protocols through which front-end models feed the back end (paper III.C-III.F).

Three roles, each a :class:`typing.Protocol` (``runtime_checkable``, so
``isinstance(model, Reconstructor)`` checks that the methods exist):

* :class:`Reconstructor` -- a feed-forward reconstruction model (MapAnything, VGGT,
  or the simulated front end). ``reconstruct`` turns one room batch into a
  :class:`RoomReconstruction`; ``relative_pose`` estimates the relative Sim(3) of
  image pairs as a :class:`PairEstimate` (used for transition edges, eq. 2).
* :class:`CueEncoder` -- an image/text embedding model (dino.txt, OpenCLIP) whose
  image and text embeddings live in one space (compared by cosine similarity).
* :class:`ObjectSegmenter` -- open-vocabulary detection + tracking that returns
  :class:`InstanceMasks` for a room batch.

Arrays that cross these protocols are JAX arrays (torch models convert with DLPack,
``jax.dlpack.from_dlpack``). Nothing in this module imports torch.

Images
------
A batch of images is a JAX array ``(F, H, W, 3)``, RGB, either ``uint8`` in
``[0, 255]`` or floating point in ``[0, 1]``; :func:`check_images` validates one and
returns it as floating point in ``[0, 1]``. ``frame_ids`` are the stream indices of
the images, ``(F,)`` integers, non-negative and unique.

Conventions
-----------
OpenCV camera axes (x right, y down, z forward). A pose ``T_rc`` is
camera-to-room: ``T_rc.apply(p_cam)`` is the point in the room frame. The room frame
of a :class:`RoomReconstruction` is the camera frame of the batch's first image, so
``poses[0]`` is the identity (see :meth:`RoomReconstruction.reanchored` for a model
that anchors elsewhere). ``depth`` is z-depth in camera units; a room point is
``poses[f].apply(depth * K^-1 [u, v, 1])``.

Validation
----------
Every result dataclass checks, when it is constructed from concrete arrays outside
``jit``, the shapes of all fields against each other, dtypes, integer ranges
(frame indices, instance ids) and that ``poses[0]`` is the identity; a violation
raises :class:`~lexisg_jax.errors.LexisgError` naming the field and index. Leading
batch axes shared by every field are allowed (results stacked by ``jax.vmap``), and
under tracing (``jit``/``vmap``/``grad``) or pytree utilities with non-array leaves no
check runs.

Non-finite values are **not** refused by the constructor: a model that fails on a
batch returns NaN, and the mapper's failure handling must be able to see that
result. Each dataclass offers ``is_finite()`` (a bool, no exception) and
``check_finite()`` (raises naming the first bad field and index); consumers in this
library call ``check_finite()`` (or mask with ``valid``) at their edges.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Mapping, Optional, Protocol, Sequence, Tuple, runtime_checkable

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from .errors import LexisgError, field_error
from .sim3 import Sim3

__all__ = [
    "CueEncoder",
    "InstanceMasks",
    "ObjectSegmenter",
    "PairEstimate",
    "Reconstructor",
    "RoomReconstruction",
    "check_frame_ids",
    "check_images",
]

#: Tolerance on ``poses[0] == identity`` (rotation, translation, log-scale entries).
IDENTITY_TOLERANCE = 1e-3

Dim = object  # an int (exact size) or a str (symbol bound across fields)


# --- validation helpers -------------------------------------------------------


def _is_concrete(x: object) -> bool:
    """True for a concrete array (numpy or a non-traced JAX array)."""
    if isinstance(x, jax.core.Tracer):
        return False
    return isinstance(x, (onp.ndarray, jax.Array))


def _leaf_arrays(obj: object, names: Sequence[str]) -> Optional[Dict[str, object]]:
    """The named fields as arrays (``Sim3`` -> its parameters), or None to skip checks."""
    out: Dict[str, object] = {}
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, Sim3):
            value = value.wxyz_xyz_logs
        if not _is_concrete(value):
            return None
        out[name] = value
    return out


def _check_shapes(
    cls_name: str,
    arrays: Mapping[str, object],
    specs: Mapping[str, Tuple[Dim, ...]],
) -> Tuple[Tuple[int, ...], Dict[str, int]]:
    """Check every array against its trailing-shape spec; return (batch axes, sizes)."""
    batch: Optional[Tuple[int, ...]] = None
    sizes: Dict[str, int] = {}
    where: Dict[str, str] = {}
    for name, spec in specs.items():
        shape = tuple(arrays[name].shape)  # type: ignore[attr-defined]
        nb = len(shape) - len(spec)
        if nb < 0 or (batch is not None and shape[:nb] != batch):
            want = ("..." if batch is None else str(batch)[1:-1].rstrip(","),)
            want_str = ", ".join([w for w in want if w] + [str(s) for s in spec])
            raise field_error(
                f"{cls_name}.{name}", None, f"shape {shape}, expected ({want_str})"
            )
        if batch is None:
            batch = shape[:nb]
        for axis, (dim, size) in enumerate(zip(spec, shape[nb:])):
            if isinstance(dim, int):
                if size != dim:
                    raise field_error(
                        f"{cls_name}.{name}",
                        None,
                        f"shape {shape}: axis {nb + axis} has size {size}, expected {dim}",
                    )
            else:
                sym = str(dim)
                if sym in sizes and sizes[sym] != size:
                    raise field_error(
                        f"{cls_name}.{name}",
                        None,
                        f"shape {shape}: axis {nb + axis} has size {size}, but {sym} = "
                        f"{sizes[sym]} from {cls_name}.{where[sym]}",
                    )
                sizes.setdefault(sym, size)
                where.setdefault(sym, name)
    return batch or (), sizes


def _check_dtype(cls_name: str, name: str, array: object, kind: str) -> None:
    """``kind``: 'f' floating, 'i' integer, 'b' bool."""
    dtype = onp.dtype(array.dtype)  # type: ignore[attr-defined]
    ok = {
        "f": onp.issubdtype(dtype, onp.floating),
        "i": onp.issubdtype(dtype, onp.integer),
        "b": dtype == onp.bool_,
    }[kind]
    if not ok:
        want = {"f": "floating point", "i": "integer", "b": "bool"}[kind]
        raise field_error(f"{cls_name}.{name}", None, f"dtype {dtype}, expected {want}")


def _first_bad(mask: onp.ndarray) -> Tuple[int, ...]:
    """Index (tuple) of the first True entry of ``mask``."""
    return tuple(int(i) for i in onp.argwhere(mask)[0])


def _fmt_index(index: Tuple[int, ...]) -> str:
    return ", ".join(str(i) for i in index)


def _check_range(
    cls_name: str, name: str, array: object, low: int, high: int, what: str
) -> None:
    """Every entry in ``[low, high)``."""
    values = onp.asarray(array)
    bad = (values < low) | (values >= high)
    if bad.any():
        idx = _first_bad(bad)
        raise field_error(
            f"{cls_name}.{name}",
            _fmt_index(idx),
            f"{values[idx]} outside [{low}, {high}) ({what})",
        )


def _finite_problem(
    cls_name: str, obj: object, names: Sequence[str]
) -> Optional[LexisgError]:
    """The error for the first non-finite entry among ``names``, or None."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, Sim3):
            value = value.wxyz_xyz_logs
        array = onp.asarray(value)
        if not onp.issubdtype(array.dtype, onp.floating):
            continue
        bad = ~onp.isfinite(array)
        if bad.any():
            return field_error(
                f"{cls_name}.{name}", _fmt_index(_first_bad(bad)), "not finite"
            )
    return None


def check_frame_ids(frame_ids: object, count: int, field: str = "frame_ids") -> jax.Array:
    """Validate stream frame indices ``(count,)``: integers, non-negative, unique.

    Returns them as an ``int32`` JAX array.
    """
    ids = onp.asarray(frame_ids)
    if ids.ndim != 1 or ids.shape[0] != count:
        raise field_error(field, None, f"shape {ids.shape}, expected ({count},)")
    if ids.size and not onp.issubdtype(ids.dtype, onp.integer):
        raise field_error(field, None, f"dtype {ids.dtype}, expected integer")
    if (ids < 0).any():
        idx = int(onp.argmax(ids < 0))
        raise field_error(field, idx, f"{ids[idx]} is negative")
    _, first, counts = onp.unique(ids, return_index=True, return_counts=True)
    if (counts > 1).any():
        value = ids[first[counts > 1][0]]
        dup = onp.flatnonzero(ids == value)
        raise field_error(field, int(dup[1]), f"{value} repeats {field}[{dup[0]}]")
    return jnp.asarray(ids, dtype=jnp.int32)


def check_images(images: object, field: str = "images") -> jax.Array:
    """Validate an image batch ``(F, H, W, 3)`` and return it as floats in ``[0, 1]``.

    ``uint8`` input is divided by 255 (``float32``); floating input must be finite
    and in ``[0, 1]`` and keeps its dtype. ``F`` must be at least 1.
    """
    if not hasattr(images, "shape"):
        raise field_error(field, None, f"expected an array, got {type(images).__name__}")
    shape = tuple(images.shape)  # type: ignore[attr-defined]
    if len(shape) != 4 or shape[-1] != 3:
        raise field_error(field, None, f"shape {shape}, expected (F, H, W, 3)")
    if shape[0] == 0:
        raise field_error(field, None, "empty batch (F = 0)")
    if shape[1] == 0 or shape[2] == 0:
        raise field_error(field, None, f"shape {shape}: zero-sized image")
    dtype = onp.dtype(images.dtype)  # type: ignore[attr-defined]
    if dtype == onp.uint8:
        return jnp.asarray(images).astype(jnp.float32) / 255.0
    if not onp.issubdtype(dtype, onp.floating):
        raise field_error(field, None, f"dtype {dtype}, expected uint8 or floating point")
    arr = jnp.asarray(images)
    if _is_concrete(images):
        host = onp.asarray(arr)
        bad = ~onp.isfinite(host) | (host < 0.0) | (host > 1.0)
        if bad.any():
            idx = _first_bad(bad)
            raise field_error(
                field, _fmt_index(idx), f"{host[idx]} is not a finite value in [0, 1]"
            )
    return arr


# --- result dataclasses -------------------------------------------------------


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


# Class-level spec tables are not dataclass fields (no annotation); make that explicit
# for readers and for dataclasses.fields().
assert all(
    f.name not in ("_SPECS", "_KINDS")
    for cls in (RoomReconstruction, PairEstimate, InstanceMasks)
    for f in dataclasses.fields(cls)
)


# --- protocols ----------------------------------------------------------------


@runtime_checkable
class Reconstructor(Protocol):
    """A feed-forward multi-view reconstruction model (MapAnything, VGGT, simulated)."""

    def reconstruct(self, images: jax.Array, frame_ids: jax.Array) -> RoomReconstruction:
        """Reconstruct one room batch.

        Parameters
        ----------
        images
            ``(F, H, W, 3)`` RGB, ``uint8`` or float in ``[0, 1]`` (see
            :func:`check_images`); ``F >= 1``.
        frame_ids
            ``(F,)`` stream indices of the images (non-negative, unique).

        Returns
        -------
        RoomReconstruction
            Poses in the camera frame of ``images[0]`` (``poses[0]`` = identity),
            depth and confidence at the model's output resolution (``H, W`` of the
            result may differ from the input's), intrinsics for that resolution, and
            the room point cloud. A failed call returns non-finite values rather than
            raising, so the mapper can handle it.
        """
        ...

    def relative_pose(self, images_p: jax.Array, images_q: jax.Array) -> PairEstimate:
        """Relative pose of ``M`` image pairs, one model call per pair (or batched).

        Parameters
        ----------
        images_p, images_q
            ``(M, H, W, 3)`` each (same dtype rules as ``reconstruct``), ``M >= 1``;
            pair ``m`` is ``(images_p[m], images_q[m])``.

        Returns
        -------
        PairEstimate
            ``T_pq[m]``: pose of camera ``q`` in camera ``p``'s frame, with a
            confidence and a validity flag per pair.
        """
        ...


@runtime_checkable
class CueEncoder(Protocol):
    """Embeds images and text prompts into one space (compared by cosine similarity)."""

    def encode_images(self, images: jax.Array) -> jax.Array:
        """``(F, H, W, 3)`` images -> ``(F, D)`` float features (need not be unit norm)."""
        ...

    def encode_text(self, prompts: Sequence[str]) -> jax.Array:
        """``P`` prompts -> ``(P, D)`` float features in the images' space."""
        ...


@runtime_checkable
class ObjectSegmenter(Protocol):
    """Open-vocabulary detection, segmentation and tracking over a room batch."""

    def segment(self, images: jax.Array, frame_ids: jax.Array) -> InstanceMasks:
        """``(F, H, W, 3)`` images and ``(F,)`` stream ids -> :class:`InstanceMasks`.

        Masks are at the resolution of ``images``.
        """
        ...
