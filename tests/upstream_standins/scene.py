"""The synthetic scene every stand-in reports: known camera motion, depth and intrinsics.

Rotations come from scipy, an implementation independent of the adapters' own
quaternion code, so a test comparing an adapter's output with these values checks
the adapter's conventions, not a shared function.
"""

from __future__ import annotations

import numpy as onp
from scipy.spatial.transform import Rotation


def pose(rotvec, t):
    """4x4 rigid transform from a rotation vector and a translation."""
    m = onp.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = t
    return m


#: Camera-to-room poses of the known motion (room = camera 0).
ROOM_POSES = onp.stack(
    [
        onp.eye(4),
        pose([0.0, 0.17, 0.0], [0.30, -0.10, 0.20]),
        pose(0.44 * onp.array([1.0, 2.0, 3.0]) / onp.sqrt(14.0), [-0.50, 0.20, 0.40]),
    ]
)
#: An arbitrary world frame in which a model may report its poses.
WORLD = pose([0.3, -0.7, 1.1], [2.0, -1.0, 0.5])


def sliding_poses(n: int) -> list:
    """``n`` camera-to-room poses: the known motion, then a slow sideways slide."""
    out = [ROOM_POSES[i] for i in range(min(n, len(ROOM_POSES)))]
    for i in range(len(out), n):
        out.append(pose([0.0, 0.05 * i, 0.0], [0.25 * i, 0.0, 0.05 * i]))
    return out


def intrinsics(h, w, centred=False):
    cx, cy = (w / 2, h / 2) if centred else (w / 2 - 0.7, h / 2 + 0.4)
    return onp.array([[48.0, 0.0, cx], [0.0, 46.0, cy], [0.0, 0.0, 1.0]])


def depth(f, h, w):
    v, u = onp.mgrid[0:h, 0:w].astype(float)
    return 2.0 + 0.01 * u + 0.02 * v + 0.3 * f + 0.1 * onp.sin(0.3 * u + f)


def cam_points(d, k):
    h, w = d.shape
    v, u = onp.mgrid[0:h, 0:w].astype(float)
    x = (u - k[0, 2]) / k[0, 0] * d
    y = (v - k[1, 2]) / k[1, 1] * d
    return onp.stack([x, y, d], -1)


def apply(m, pts):
    return pts @ m[:3, :3].T + m[:3, 3]


def images(f, h, w, seed=0):
    return onp.random.default_rng(seed).uniform(0.0, 1.0, (f, h, w, 3))


def xyzw(rot):
    """xyzw quaternion of a rotation matrix (scipy's order, MapAnything's and VGGT's)."""
    return Rotation.from_matrix(rot).as_quat()
