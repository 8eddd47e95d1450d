"""Scores of a map against ground truth: ATE (evo's), chamfer, room precision / recall."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Optional

import numpy as onp

from ..io.trajectory import Trajectory
from ..metrics.ate import ate_trajectories
from ..metrics.chamfer import chamfer_distance
from ..metrics.geometry import RoomBoxes
from ..metrics.room_segmentation import (
    hovsg_gt_rooms, hovsg_predicted_room, hovsg_room_metrics, hydra_room_metrics,
)
from ..rooms.open_plan import map_areas
from ..sim3 import Sim3
from .objects import apply_params
from .state import MapResult

__all__ = ["MapScores", "room_boxes_from", "score_dataset", "score_map"]


@dataclasses.dataclass(frozen=True)
class MapScores:
    ate_rmse: float
    """Keyframe ATE RMSE after Sim(3) alignment (m)."""
    keyframes: int
    alignment: onp.ndarray
    """``(8,)`` Sim3 estimate -> ground truth."""
    chamfer: Optional[float] = None
    accuracy: Optional[float] = None
    completion: Optional[float] = None
    room_precision: Optional[float] = None
    """Hydra's size-weighted room precision (voxels)."""
    room_recall: Optional[float] = None
    """Hydra's size-weighted room recall."""
    hovsg_room_precision: Optional[float] = None
    """HOV-SG's room precision (bird's-eye view, mean over predicted rooms)."""
    hovsg_room_recall: Optional[float] = None
    """HOV-SG's room recall (mean over ground-truth rooms)."""
    rooms_found: int = 0
    """Live rooms of the map."""
    rooms_failed: int = 0
    rooms_output: int = 0
    """Rooms of the output: the live rooms, each open-plan area of a split room counted as a
    room (:func:`lexisg_jax.rooms.open_plan.map_areas`); the room metrics score these."""

    def as_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["alignment"] = [float(v) for v in self.alignment]
        return d


def room_boxes_from(boxes: Dict[int, list]) -> RoomBoxes:
    """:class:`RoomBoxes` from ``room id -> [OrientedBox]`` (synthetic / dataset ground truth)."""
    ids, c, e, r = [], [], [], []
    for rid, lst in boxes.items():
        for b in lst:
            ids.append(int(rid))
            c.append(b.center)
            e.append(b.extents)
            r.append(b.rotation)
    return RoomBoxes(tuple(ids), onp.asarray(c), onp.asarray(e), onp.asarray(r))


def score_map(result: MapResult, gt_stamps: onp.ndarray, gt_poses_c2w: onp.ndarray,
              gt_points: Optional[onp.ndarray] = None, gt_rooms: Optional[RoomBoxes] = None,
              room_voxel: float = 0.1) -> MapScores:
    """ATE of the keyframes (evo's association and Sim(3) alignment), and if given the
    chamfer distance of the merged cloud (after that alignment) and the room precision /
    recall of the aligned room clouds, Hydra's and HOV-SG's
    (:mod:`lexisg_jax.metrics.room_segmentation`; the ground truth's z is up). The rooms
    scored are the rooms of the output: with the open-plan split on, each area of a
    split room is a room (:func:`~lexisg_jax.rooms.open_plan.map_areas`)."""
    from ..export.formats import keyframe_trajectory

    est = keyframe_trajectory(result)
    gt = onp.asarray(gt_poses_c2w, onp.float64)
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(gt[:, :3, :3]).as_quat()
    ref = Trajectory.from_arrays(onp.asarray(gt_stamps, onp.float64), gt[:, :3, 3], q[:, [3, 0, 1, 2]], name="ground truth")
    ate = ate_trajectories(ref, est, alignment="sim3")
    align = Sim3(onp.asarray(ate.alignment.wxyz_xyz_logs, onp.float64))
    scores: Dict[str, Any] = dict(
        ate_rmse=float(ate.rmse), keyframes=int(ate.num_pairs), alignment=onp.asarray(align.wxyz_xyz_logs),
        rooms_found=len(result.live_rooms()), rooms_failed=len(result.failed_rooms()),
    )
    areas = map_areas(result)
    scores["rooms_output"] = len(areas)
    if gt_points is not None:
        pts, _, _ = result.merged_points_world()
        if pts.shape[0]:
            ch = chamfer_distance(pts, gt_points, alignment=align)
            scores.update(chamfer=float(ch.chamfer), accuracy=float(ch.accuracy), completion=float(ch.completion))
    if gt_rooms is not None and gt_points is not None:
        est_rooms = {a.name: apply_params(scores["alignment"], result.room_points_world(a.room)[a.rows])
                     for a in areas if a.rows.stop > a.rows.start}
        m = hydra_room_metrics(gt_points, gt_rooms, est_rooms, voxel_size=room_voxel)
        scores.update(room_precision=float(m.total_precision), room_recall=float(m.total_recall))
        gts = hovsg_gt_rooms(gt_points, gt_rooms)
        if gts and est_rooms:
            hv = hovsg_room_metrics(gts, [hovsg_predicted_room(k, p) for k, p in est_rooms.items()])
            scores.update(hovsg_room_precision=hv.precision, hovsg_room_recall=hv.recall)
    return MapScores(**scores)


def score_dataset(result: MapResult, dataset: Any) -> MapScores:
    """:func:`score_map` against a ``lexisg-rgbd`` dataset's ground truth: its poses and
    timestamps, its ``gt_cloud.ply`` and its room boxes. The demo, ``lexisg run`` and
    ``lexisg eval`` all score through this, so one dataset gives one set of numbers."""
    return score_map(result, dataset.timestamps, dataset.poses_c2w, dataset.point_cloud()[0],
                     room_boxes_from(dataset.room_boxes()))
