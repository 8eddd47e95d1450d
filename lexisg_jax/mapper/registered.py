"""Frames a reconstruction could not register, masked out of a room (host side).

A front-end that cannot place a frame (structure from motion that leaves an image
unregistered) returns it with a non-finite pose, zero depth and zero confidence.
Such a frame gives the room nothing: :func:`registered_subset` keeps the other
frames, their depth, confidence and points, re-anchored on the first kept frame if
frame 0 was dropped, so the room is built from what was registered; the mapper fails
the room only when fewer than ``MapperConfig.min_registered_frames`` remain.
"""

from __future__ import annotations

import numpy as onp
from jax import numpy as jnp

from ..protocols import RoomReconstruction
from ..sim3 import Sim3

__all__ = ["registered_frames", "registered_subset"]


def registered_frames(recon: RoomReconstruction) -> onp.ndarray:
    """``(F,)`` bool: frames whose pose is finite."""
    return onp.isfinite(onp.asarray(recon.poses.wxyz_xyz_logs)).all(axis=1)


def registered_subset(recon: RoomReconstruction, keep: onp.ndarray) -> RoomReconstruction:
    """The reconstruction of the frames ``keep`` (``(F,)`` bool, at least one True).

    Points of dropped frames are dropped and ``point_frame`` renumbered; if frame 0 is
    dropped, poses and points are re-expressed in the first kept camera's frame.
    """
    keep = onp.asarray(keep, bool)
    new_index = onp.cumsum(keep) - 1
    pf = onp.asarray(recon.point_frame)
    pts_keep = keep[pf] & onp.isfinite(onp.asarray(recon.points)).all(axis=1)
    sub = dict(
        frame_ids=jnp.asarray(onp.asarray(recon.frame_ids)[keep]),
        poses=Sim3(jnp.asarray(onp.asarray(recon.poses.wxyz_xyz_logs)[keep])),
        depth=jnp.asarray(onp.asarray(recon.depth)[keep]),
        intrinsics=jnp.asarray(onp.asarray(recon.intrinsics)[keep]),
        confidence=jnp.asarray(onp.asarray(recon.confidence)[keep]),
        points=jnp.asarray(onp.asarray(recon.points)[pts_keep]),
        point_colors=jnp.asarray(onp.asarray(recon.point_colors)[pts_keep]),
        point_frame=jnp.asarray(new_index[pf[pts_keep]].astype(pf.dtype)),
        point_confidence=jnp.asarray(onp.asarray(recon.point_confidence)[pts_keep]),
    )
    if keep[0]:
        return RoomReconstruction(**sub)
    return RoomReconstruction.reanchored(**sub)
