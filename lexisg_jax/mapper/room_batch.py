"""A room batch at the driver's boundary: the front end's reconstruction (the one impure
call of a room), what the frame store keeps of it, and where a failed room hangs."""

from __future__ import annotations

from typing import Callable, ContextManager, Optional, Sequence, Tuple

import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError
from ..protocols import Reconstructor, RoomReconstruction
from ..rooms.open_plan import order_by_area
from .config import MapperConfig
from .objects import voxel_downsample
from .registered import registered_frames, registered_subset
from .store import RoomFrames, host

__all__ = ["failure_host", "reconstruct_batch", "room_data"]


def reconstruct_batch(reconstructor: Reconstructor, images: onp.ndarray, ids: onp.ndarray, min_registered: int,
                      front_end: Callable[[], ContextManager[None]], partial: bool = False
                      ) -> Tuple[Optional[RoomReconstruction], str]:
    """The model's reconstruction of a batch, or ``(None, why)``; a model error is data,
    not a crash. With ``partial``, frames it left unregistered (non-finite pose) are
    dropped (:mod:`lexisg_jax.mapper.registered`): the result then holds only the
    registered frames, at least ``min_registered`` of them."""
    try:
        with front_end():
            recon = reconstructor.reconstruct(jnp.asarray(images), jnp.asarray(ids, jnp.int32))
    except Exception as err:
        return None, f"reconstructor raised {type(err).__name__}: {err}"
    if not isinstance(recon, RoomReconstruction):
        return None, f"reconstructor returned {type(recon).__name__}, not a RoomReconstruction"
    if not onp.array_equal(onp.asarray(recon.frame_ids), ids):
        return None, "reconstructor returned other frame_ids than it was given"
    if partial and not recon.is_finite():
        keep = registered_frames(recon)
        if keep.sum() < min_registered:
            return None, (f"non-finite reconstruction: {int(keep.sum())} of {keep.size} frames registered "
                          f"(finite pose), at least {min_registered} needed")
        if not keep.all():
            recon = registered_subset(recon, keep)
    if not recon.is_finite():
        try:
            recon.check_finite()
        except LexisgError as err:
            return None, f"non-finite reconstruction ({err})"
    return recon, ""


def room_data(config: MapperConfig, room: RoomFrames, recon: RoomReconstruction) -> onp.ndarray:
    """Fill the store's entry from a reconstruction (camera-to-room poses, colours,
    boundary depth, open-plan areas); returns the room's voxel-downsampled cloud (room
    frame), which goes into the scene graph."""
    room.local_poses = host(recon.poses.wxyz_xyz_logs, onp.float64)
    pts = host(recon.points, onp.float64)
    cols = host(recon.point_colors, onp.float64)
    if pts.shape[0] > config.max_room_points:
        stride = int(onp.ceil(pts.shape[0] / config.max_room_points))
        pts, cols = pts[::stride], cols[::stride]
    if pts.shape[0]:
        cent, inv = voxel_downsample(pts, config.room_voxel)
        v = cent.shape[0]
        csum = onp.stack([onp.bincount(inv, weights=cols[:, k], minlength=v) for k in range(3)], axis=1)
        cols = csum / onp.bincount(inv, minlength=v)[:, None]
        pts = cent
    room.colors = onp.clip(cols, 0.0, 1.0)
    depth = onp.asarray(recon.depth)
    nb = max(config.overlap, config.pair_frames)
    f = depth.shape[0]
    keep = set(range(min(nb, f))) | set(range(max(f - nb, 0), f))
    room.boundary_depth = {int(room.frame_ids[k]): depth[k].astype(onp.float32) for k in sorted(keep)}
    room.areas = None
    if config.open_plan_split and config.mode == "rooms":  # an open-plan batch spans two areas
        pts, room.colors, room.areas = order_by_area(pts, room.colors, room.local_poses)
    return pts


def failure_host(live: Sequence[RoomFrames], start: int) -> Optional[Tuple[RoomFrames, onp.ndarray]]:
    """The live room holding the keyframe nearest before frame ``start`` (else nearest
    after it), and that keyframe's camera-to-room pose: where a failed room hangs."""
    best = None
    for r in live:
        ids = onp.asarray(r.frame_ids)
        if not ids.size:
            continue
        before = ids <= start
        k = int(onp.argmax(onp.where(before, ids, -1))) if before.any() else int(onp.argmin(ids))
        key = (0, start - int(ids[k])) if before.any() else (1, int(ids[k]) - start)
        if best is None or key < best[0]:
            best = (key, r, onp.asarray(r.local_poses[k], onp.float64))
    return None if best is None else (best[1], best[2])
