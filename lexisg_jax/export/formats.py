"""File outputs of a map: PLY clouds, the TUM keyframe trajectory, the OpenLex3D triplet.

All in the world frame after optimisation (room clouds and objects are stored in
room frames and mapped through the current room poses here).

* :func:`write_plys`: ``rooms/room_<id>.ply`` (coloured), ``objects/object_<room>_<k>.ply``
  and ``map.ply`` (all rooms merged) with trimesh.
* :func:`write_keyframes_tum`: one line per keyframe (batch frame of a live room).
  A camera pose has no scale of its own: the room's Sim(3) scale acts on positions
  only, so the written pose is the position and orientation of ``T_wr T_rf``.
* :func:`openlex3d_triplet`: ``embeddings (O, D)`` (object features), ``index (N,)``
  (point -> object) and ``points (N, 3)`` (object points, world frame).
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Dict, List

import numpy as onp
import trimesh

from ..io.trajectory import Trajectory, write_tum
from ..mapper.state import MapResult
from ..metrics.openlex3d import PredictionTriplet, save_triplet

__all__ = ["openlex3d_triplet", "write_keyframes_tum", "write_openlex3d", "write_plys", "keyframe_trajectory"]


def _write_cloud(path: Path, points: onp.ndarray, colors: onp.ndarray | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if len(points) == 0:  # a room with no 3D points (e.g. rotation only): a valid empty PLY
        path.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                        "property float z\nend_header\n", encoding="ascii")
        return
    cols = None
    if colors is not None and len(colors):
        rgb = onp.clip(onp.rint(onp.asarray(colors) * 255.0), 0, 255).astype(onp.uint8)
        cols = onp.concatenate([rgb, onp.full((rgb.shape[0], 1), 255, onp.uint8)], axis=1)
    trimesh.PointCloud(onp.asarray(points, onp.float64).reshape(-1, 3), colors=cols).export(str(path))


def write_plys(result: MapResult, directory: str | PathLike) -> Dict[str, List[Path]]:
    """Write per-room, per-object and merged PLY clouds; returns the paths by kind."""
    out = Path(directory)
    written: Dict[str, List[Path]] = {"rooms": [], "objects": [], "map": []}
    for room in result.live_rooms():
        p = out / "rooms" / f"room_{room.id:03d}.ply"
        _write_cloud(p, result.room_points_world(room), room.colors)
        written["rooms"].append(p)
        for k in range(room.objects.count):
            q = out / "objects" / f"object_{room.id:03d}_{k:03d}_{room.objects.labels[k].replace(' ', '_')}.ply"
            _write_cloud(q, result.object_points_world(room, k))
            written["objects"].append(q)
    pts, cols, _ = result.merged_points_world()
    p = out / "map.ply"
    _write_cloud(p, pts, cols)
    written["map"].append(p)
    return written


def keyframe_trajectory(result: MapResult) -> Trajectory:
    """The keyframes' camera-to-world poses (log-scale dropped, see module docstring)."""
    _, stamps, poses = result.keyframes()
    params = poses.copy()
    params[:, 7] = 0.0
    return Trajectory.from_arrays(stamps, params[:, 4:7], params[:, 0:4], name="keyframes")


def write_keyframes_tum(result: MapResult, path: str | PathLike) -> Path:
    """Write the keyframe trajectory as TUM (``timestamp tx ty tz qx qy qz qw``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    write_tum(p, keyframe_trajectory(result), header="LEXI-SG keyframes, world frame after optimisation\n"
              "timestamp tx ty tz qx qy qz qw")
    return p


def openlex3d_triplet(result: MapResult) -> PredictionTriplet:
    """Objects as OpenLex3D's input triplet (world frame)."""
    emb, idx, pts = [], [], []
    for room in result.live_rooms():
        for k in range(room.objects.count):
            p = result.object_points_world(room, k)
            idx.append(onp.full(p.shape[0], len(emb), onp.int64))
            emb.append(room.objects.features[k])
            pts.append(p)
    dim = result.object_feature_dim
    if not emb:
        return PredictionTriplet(onp.zeros((0, dim)), onp.zeros(0, onp.int64), onp.zeros((0, 3)))
    return PredictionTriplet(onp.stack(emb), onp.concatenate(idx), onp.concatenate(pts))


def write_openlex3d(result: MapResult, directory: str | PathLike) -> Path:
    """Write ``embeddings.npy``, ``index.npy`` and ``point_cloud.ply`` into ``directory``."""
    d = Path(directory)
    save_triplet(d, openlex3d_triplet(result))
    return d
