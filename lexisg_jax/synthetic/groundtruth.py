"""Ground-truth records shared by the synthetic world, the dataset format and the
simulated front end: oriented boxes, object instances, per-frame labels, and the
:class:`GroundTruthSource` protocol that an in-memory sequence and an on-disk
dataset both satisfy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Mapping, Protocol, Sequence, Tuple, runtime_checkable

import numpy as np

from .camera import PinholeCamera

__all__ = [
    "CLASS_NAMES",
    "FrameInfo",
    "GroundTruthSource",
    "InstanceInfo",
    "OrientedBox",
    "STRUCTURE_CLASSES",
    "class_id",
]

#: Semantic classes; the index is the class id (0 = void, no surface hit).
CLASS_NAMES: Tuple[str, ...] = (
    "void",
    "floor",
    "wall",
    "ceiling",
    "door_frame",
    "table",
    "chair",
    "bed",
    "sofa",
    "cabinet",
    "shelf",
    "plant",
    "toilet",
    "sink",
    "desk",
    "tv",
    "lamp",
    "book",
    "cup",
    "box",
    "picture",
    "window",
    "rug",
)
#: Classes that are building structure rather than objects.
STRUCTURE_CLASSES: Tuple[str, ...] = ("void", "floor", "wall", "ceiling", "door_frame")


def class_id(name: str) -> int:
    """Index of ``name`` in :data:`CLASS_NAMES`."""
    return CLASS_NAMES.index(name)


@dataclass(frozen=True)
class OrientedBox:
    """A box ``{center, extents, rotation}``: full side lengths, box-to-world rotation."""

    center: Tuple[float, float, float]
    extents: Tuple[float, float, float]
    rotation: Tuple[Tuple[float, float, float], ...]

    def contains(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Boolean ``(N,)``: which ``(N, 3)`` world points lie inside (closed)."""
        p = np.atleast_2d(np.asarray(points, dtype=float)) - np.asarray(self.center)
        local = p @ np.asarray(self.rotation)  # R^T p, row-wise
        return np.all(np.abs(local) <= np.asarray(self.extents) / 2 + tol, axis=-1)

    def to_json(self) -> Dict[str, List]:
        return {
            "center": [float(v) for v in self.center],
            "extents": [float(v) for v in self.extents],
            "rotation": [[float(v) for v in row] for row in self.rotation],
        }

    @staticmethod
    def from_json(d: Mapping[str, Sequence]) -> "OrientedBox":
        return OrientedBox(
            center=tuple(float(v) for v in d["center"]),  # type: ignore[arg-type]
            extents=tuple(float(v) for v in d["extents"]),  # type: ignore[arg-type]
            rotation=tuple(tuple(float(v) for v in row) for row in d["rotation"]),
        )


@dataclass(frozen=True)
class InstanceInfo:
    """One instance id of the world: an object, a door frame, or a room surface."""

    id: int
    label: str
    class_id: int
    room_id: int
    """Room it stands in (-1 for door frames, which sit between two rooms)."""
    box: OrientedBox

    @property
    def is_object(self) -> bool:
        return self.label not in STRUCTURE_CLASSES


@dataclass(frozen=True)
class FrameInfo:
    """Per-frame ground truth besides the pose and the images."""

    room_id: int
    """Room containing the camera centre."""
    door_fraction: float
    """Share of pixels on a door frame or seen through a door into another room."""
    corridor_fraction: float
    """Share of pixels on corridor surfaces."""
    door_in_view: bool
    corridor_in_view: bool

    @property
    def cue_in_view(self) -> bool:
        """A room-transition cue (door or corridor) is in view."""
        return self.door_in_view or self.corridor_in_view


@runtime_checkable
class GroundTruthSource(Protocol):
    """Frames with full ground truth (in-memory sequence or on-disk dataset).

    ``depth`` is z-depth in metres (0 where no surface), ``instance`` is int32
    (0 = none), poses are camera-to-world 4x4 (OpenCV camera axes).
    """

    camera: PinholeCamera
    poses_c2w: np.ndarray
    instances: Mapping[int, InstanceInfo]

    @property
    def num_frames(self) -> int: ...

    def rgb(self, index: int) -> np.ndarray: ...

    def depth(self, index: int) -> np.ndarray: ...

    def instance(self, index: int) -> np.ndarray: ...

    def frame_info(self, index: int) -> FrameInfo: ...
