"""Point-cloud tools shared by the metrics: voxel grids and ground-truth room boxes.

Everything here is numpy (evaluation runs outside jit, on clouds of varying size).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Hashable, Sequence

import numpy as onp

from ..errors import LexisgError
from ..sim3 import Sim3

__all__ = [
    "RoomBoxes",
    "apply_sim3",
    "voxel_downsample",
    "voxel_keys",
    "check_points",
    "capacity_bucket",
]


def capacity_bucket(n: int) -> int:
    """The smallest power of two >= ``n`` (at least 1): padded sizes for jit."""
    return 1 << max(0, math.ceil(math.log2(max(n, 1))))


def check_points(points: onp.ndarray, field: str) -> onp.ndarray:
    """``points`` as a float64 ``(N, 3)`` array; raises :class:`LexisgError` otherwise."""
    p = onp.asarray(points, dtype=onp.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise LexisgError(f"{field}: points must have shape (N, 3), got {p.shape}")
    bad = onp.flatnonzero(~onp.isfinite(p).all(axis=1))
    if bad.size:
        raise LexisgError(f"{field}[{int(bad[0])}]: point is not finite")
    return p


def apply_sim3(transform: Sim3, points: onp.ndarray) -> onp.ndarray:
    """``s R p + t`` in float64 numpy for a single (unbatched) ``Sim3``."""
    m = onp.asarray(transform.as_matrix(), dtype=onp.float64)
    if m.shape != (4, 4):
        raise LexisgError(f"alignment: expected a single Sim3, got batch shape {m.shape[:-2]}")
    return points @ m[:3, :3].T + m[:3, 3]


def voxel_keys(points: onp.ndarray, voxel_size: float) -> onp.ndarray:
    """Integer voxel index ``floor(p / voxel_size)`` of each point, ``(N, 3)`` int64."""
    return onp.floor(onp.asarray(points, dtype=onp.float64) / voxel_size).astype(onp.int64)


def voxel_downsample(
    points: onp.ndarray, voxel_size: float
) -> tuple[onp.ndarray, onp.ndarray]:
    """Average the points of each occupied voxel (Open3D's ``voxel_down_sample``).

    The grid starts half a voxel below the cloud's minimum corner, as in Open3D,
    and each output point is the centroid of the input points in its voxel.

    Returns
    -------
    centroids:
        ``(V, 3)``, ordered by voxel index (lexicographic).
    inverse:
        ``(N,)`` voxel (row of ``centroids``) of each input point.
    """
    p = onp.asarray(points, dtype=onp.float64)
    if p.shape[0] == 0:
        return p.reshape(0, 3), onp.zeros(0, dtype=onp.int64)
    if not voxel_size > 0:
        raise LexisgError(f"voxel_size: must be positive, got {voxel_size}")
    origin = p.min(axis=0) - 0.5 * voxel_size
    keys = onp.floor((p - origin) / voxel_size).astype(onp.int64)
    _, inverse = onp.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    v = int(inverse.max()) + 1
    sums = onp.zeros((v, 3))
    onp.add.at(sums, inverse, p)
    counts = onp.bincount(inverse, minlength=v).astype(onp.float64)
    return sums / counts[:, None], inverse


@dataclasses.dataclass(frozen=True)
class RoomBoxes:
    """Ground-truth rooms as oriented boxes (several boxes may form one room).

    A point belongs to the room of the *first* box (in the order given) that
    contains it, as Hydra's room geometry assigns voxels; a point inside no box
    belongs to no room.

    Attributes
    ----------
    room_ids:
        ``(B,)`` the room each box belongs to (any hashable ids; ints in practice).
    centers:
        ``(B, 3)`` box centres (world frame).
    extents:
        ``(B, 3)`` full side lengths along the box axes.
    rotations:
        ``(B, 3, 3)`` world-from-box rotations (columns are the box axes).
    """

    room_ids: tuple
    centers: onp.ndarray
    extents: onp.ndarray
    rotations: onp.ndarray

    def __post_init__(self) -> None:
        b = len(self.room_ids)
        c = onp.asarray(self.centers, dtype=onp.float64)
        e = onp.asarray(self.extents, dtype=onp.float64)
        r = onp.asarray(self.rotations, dtype=onp.float64)
        if c.shape != (b, 3) or e.shape != (b, 3) or r.shape != (b, 3, 3):
            raise LexisgError(
                f"RoomBoxes: need (B,3) centers/extents and (B,3,3) rotations for "
                f"{b} boxes, got {c.shape}, {e.shape}, {r.shape}"
            )
        bad = onp.flatnonzero((e < 0).any(axis=1) | ~onp.isfinite(e).all(axis=1))
        if bad.size:
            raise LexisgError(f"RoomBoxes.extents[{int(bad[0])}]: must be finite and >= 0")
        ortho = onp.abs(onp.einsum("bji,bjk->bik", r, r) - onp.eye(3)).max(axis=(1, 2))
        bad = onp.flatnonzero(ortho > 1e-6)
        if bad.size:
            raise LexisgError(f"RoomBoxes.rotations[{int(bad[0])}]: not a rotation matrix")
        object.__setattr__(self, "room_ids", tuple(self.room_ids))
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "extents", e)
        object.__setattr__(self, "rotations", r)

    @staticmethod
    def axis_aligned(
        room_ids: Sequence[Hashable], mins: onp.ndarray, maxs: onp.ndarray
    ) -> "RoomBoxes":
        """Boxes from ``(B, 3)`` minimum and maximum corners."""
        mins = onp.asarray(mins, dtype=onp.float64)
        maxs = onp.asarray(maxs, dtype=onp.float64)
        return RoomBoxes(
            room_ids=tuple(room_ids),
            centers=0.5 * (mins + maxs),
            extents=maxs - mins,
            rotations=onp.broadcast_to(onp.eye(3), (len(room_ids), 3, 3)).copy(),
        )

    @property
    def unique_rooms(self) -> tuple:
        """Room ids in order of first appearance."""
        return tuple(dict.fromkeys(self.room_ids))

    def contains(self, points: onp.ndarray) -> onp.ndarray:
        """``(N, B)`` bool: point n inside box b (faces included)."""
        p = onp.asarray(points, dtype=onp.float64)
        local = onp.einsum("bji,nbj->nbi", self.rotations, p[:, None, :] - self.centers[None])
        return (onp.abs(local) <= 0.5 * self.extents[None]).all(axis=-1)

    def assign(self, points: onp.ndarray) -> onp.ndarray:
        """Index into :attr:`unique_rooms` of each point's room, ``-1`` for none."""
        p = onp.asarray(points, dtype=onp.float64)
        rooms = self.unique_rooms
        box_room = onp.asarray([rooms.index(r) for r in self.room_ids], dtype=onp.int64)
        out = onp.full(p.shape[0], -1, dtype=onp.int64)
        chunk = 65536
        for k in range(0, p.shape[0], chunk):
            inside = self.contains(p[k : k + chunk])
            if inside.shape[1] == 0:
                continue
            first = onp.argmax(inside, axis=1)
            hit = inside[onp.arange(inside.shape[0]), first]
            out[k : k + chunk] = onp.where(hit, box_room[first], -1)
        return out
