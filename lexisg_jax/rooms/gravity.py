"""Which way is up: a gravity estimate per room and for the map, from the data alone.

A monocular map has no gravity: its world frame is the first camera's (OpenCV axes,
y pointing down). Pictures and exports that look "top-down" need the up direction,
with or without ground truth. It is estimated per room from two cues:

1. **Camera prior.** A hand-held or robot camera is held roughly level, so the mean
   of the cameras' down axes (the second column of each camera-to-room rotation) is
   roughly gravity. Pitch and roll that vary around the room average out; a constant
   pitch (looking slightly down) does not, so this is only a prior (source
   ``"cameras"``).
2. **Floor plane.** Among the room points below every camera (heights along the
   prior), a RANSAC plane whose normal lies within ``max_tilt`` of the prior, with an
   inlier band of ``band`` times the cloud's size (scale-free: rooms of a monocular
   map have arbitrary scale), refined by a least-squares fit to its inliers. When it
   holds at least ``min_floor_points`` points, its normal, pointed towards the
   cameras, is the room's up (source ``"floor"``).

The map's up is the inlier-weighted mean of the rooms' ups rotated into the world by
the room poses, over the rooms within ``max_disagreement`` of the best-supported room
(so a room whose floor was missed, or whose pose is wrong, is left out). Everything is numpy on
the host: room clouds have data-dependent sizes.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Optional, Sequence, Tuple

import numpy as onp

__all__ = ["MapUp", "RoomUp", "estimate_map_up", "estimate_room_up", "top_down_rotation", "quat_wxyz_to_matrix"]


@dataclasses.dataclass(frozen=True)
class RoomUp:
    """The up direction of one room, in its room frame."""

    up: onp.ndarray
    """``(3,)`` unit vector."""
    source: str
    """``"floor"`` (a fitted floor plane) or ``"cameras"`` (the camera prior only)."""
    floor_points: int = 0
    """Inliers of the floor plane (0 for the camera prior)."""


@dataclasses.dataclass(frozen=True)
class MapUp:
    """The map's up direction (world frame) and the rooms' (room frames)."""

    up: onp.ndarray
    """``(3,)`` unit vector, world frame."""
    rooms: Dict[int, RoomUp]
    """Room record id -> its estimate (room frame)."""
    used: Tuple[int, ...]
    """Rooms that agreed and were averaged."""


def quat_wxyz_to_matrix(q: onp.ndarray) -> onp.ndarray:
    """``(..., 3, 3)`` rotations of ``(..., 4)`` wxyz quaternions (normalised first)."""
    from scipy.spatial.transform import Rotation

    q = onp.asarray(q, onp.float64)
    flat = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix()
    return flat.reshape(q.shape[:-1] + (3, 3))


def _unit(v: onp.ndarray) -> onp.ndarray:
    n = onp.linalg.norm(v, axis=-1, keepdims=True)
    return v / onp.maximum(n, 1e-300)


def _angle(a: onp.ndarray, b: onp.ndarray) -> onp.ndarray:
    return onp.arccos(onp.clip(_unit(a) @ _unit(b), -1.0, 1.0))


def estimate_room_up(
    points: onp.ndarray,
    camera_poses: onp.ndarray,
    *,
    max_tilt: float = onp.deg2rad(30.0),
    band: float = 0.01,
    min_floor_points: int = 100,
    iterations: int = 256,
    seed: int = 0,
) -> Optional[RoomUp]:
    """Up of one room (room frame) from its cloud ``(P, 3)`` and camera-to-room Sim3
    parameters ``(F, 8)``; None without cameras. See the module docstring."""
    poses = onp.asarray(camera_poses, onp.float64).reshape(-1, 8)
    if poses.shape[0] == 0 or not onp.isfinite(poses).all():
        return None
    down = quat_wxyz_to_matrix(poses[:, :4])[:, :, 1]
    prior = -_unit(down.mean(axis=0))
    pts = onp.asarray(points, onp.float64).reshape(-1, 3)
    pts = pts[onp.isfinite(pts).all(axis=1)]
    fallback = RoomUp(prior, "cameras", 0)
    if pts.shape[0] < max(3, min_floor_points):
        return fallback
    below = pts[pts @ prior < (poses[:, 4:7] @ prior).min()]
    if below.shape[0] < min_floor_points:
        return fallback
    rng = onp.random.default_rng(seed)
    if below.shape[0] > 10000:
        below = below[rng.choice(below.shape[0], 10000, replace=False)]
    size = float(onp.linalg.norm(onp.percentile(pts, 98, axis=0) - onp.percentile(pts, 2, axis=0)))
    tol = band * max(size, 1e-12)
    tri = below[rng.integers(0, below.shape[0], size=(iterations, 3))]
    normals = onp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ok = onp.linalg.norm(normals, axis=1) > 1e-12
    normals = _unit(normals[ok])
    normals = normals * onp.sign(normals @ prior)[:, None]
    tri = tri[ok]
    keep = _angle(normals, prior) <= max_tilt
    if not keep.any():
        return fallback
    normals, tri = normals[keep], tri[keep]
    dist = onp.abs((below[None, :, :] - tri[:, None, 0, :]) @ normals[:, :, None])[..., 0]  # (C, N)
    counts = (dist <= tol).sum(axis=1)
    best = int(onp.argmax(counts))
    inl = below[dist[best] <= tol]
    normal = normals[best]
    for _ in range(2):  # least-squares refinement on the inliers
        if inl.shape[0] < 3:
            break
        c = inl.mean(axis=0)
        _, _, vt = onp.linalg.svd(inl - c, full_matrices=False)
        n = vt[-1] * onp.sign(vt[-1] @ prior)
        if _angle(n, prior) > max_tilt:
            break
        normal = n
        inl = below[onp.abs((below - c) @ normal) <= tol]
    if inl.shape[0] < min_floor_points:
        return fallback
    return RoomUp(_unit(normal), "floor", int(inl.shape[0]))


def estimate_map_up(
    room_ups: Dict[int, RoomUp],
    room_rotations: Dict[int, onp.ndarray],
    max_disagreement: float = onp.deg2rad(15.0),
) -> Optional[MapUp]:
    """The map's up from the rooms' (room frames) and world-from-room rotations ``(3, 3)``."""
    ids = [i for i in room_ups if i in room_rotations]
    if not ids:
        return None
    world = onp.stack([room_rotations[i] @ room_ups[i].up for i in ids])
    # A floor fit counts by its inliers; the camera prior as much as a small floor.
    weight = onp.asarray([max(room_ups[i].floor_points, 50) for i in ids], onp.float64)
    # The room with the most (weighted) support seeds the consensus; the mean is taken
    # over the rooms that agree with it.
    close = onp.arccos(onp.clip(world @ world.T, -1.0, 1.0)) <= max_disagreement
    seed = int(onp.argmax(close.astype(onp.float64) @ weight))
    agree = close[seed]
    mean = _unit((weight[agree, None] * world[agree]).sum(axis=0))
    used = tuple(i for i, a in zip(ids, agree) if a)
    return MapUp(mean, {i: room_ups[i] for i in ids}, used)


def top_down_rotation(up: Optional[Sequence[float]]) -> onp.ndarray:
    """The smallest rotation taking ``up`` to ``+z`` (identity for None): applied to a
    map, x-y is then the floor plane and the picture looks down along gravity."""
    if up is None:
        return onp.eye(3)
    u = _unit(onp.asarray(up, onp.float64))
    z = onp.array([0.0, 0.0, 1.0])
    v = onp.cross(u, z)
    c = float(u @ z)
    s = float(onp.linalg.norm(v))
    if s < 1e-12:
        return onp.eye(3) if c > 0 else onp.diag([1.0, -1.0, -1.0])
    k = onp.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    return onp.eye(3) + s * k + (1 - c) * (k @ k)
