"""Room segmentation precision and recall, in the two variants the literature uses.

Every result carries a ``variant`` field (``"hydra"`` or ``"hovsg"``): the two give
different numbers for the same segmentation and must not be mixed in one table.

Hydra (MIT-SPARK/Hydra ``eval/src/room_metrics.cpp``, ``room_evaluator.cpp``)
    Rooms are sets of voxels. Ground-truth room ``i`` holds the map voxels whose
    centre lies in one of its boxes (first containing box wins); predicted room
    ``j`` holds its voxels, restricted (``only_labeled``) to voxels whose centre lies
    in some ground-truth room. With ``O[i, j] = |GT_i & EST_j|``:
    ``recall_i = max_j O[i, j] / |GT_i|``, ``precision_j = max_i O[i, j] / |EST_j|``,
    ``total_recall = sum_i max_j O / sum_i |GT_i|`` and
    ``total_precision = sum_j max_i O / sum_j |EST_j|`` (size-weighted, no one-to-one
    matching, no threshold).

HOV-SG (hovsg/HOV-SG ``hovsg/eval/hm3dsem_evaluator.py::evaluate_rooms``, reported as
``hydra_prec`` / ``hydra_recall`` there)
    Bird's-eye view: a predicted room's points are put at the ground-truth room's
    floor height (the up coordinate set to the GT room's ``min_height``), both clouds
    are voxel downsampled at 5 cm, and with
    ``share(A, B) = #{a in A with a point of B within 5 cm} / |B|`` clipped to 1,
    ``precision = mean_pred max_gt share(GT -> pred)`` and
    ``recall = mean_gt max_pred share(pred -> GT)`` (unweighted means over *all*
    rooms). A pair is scored only when the GT room's ``mean_height`` lies inside a
    floor's ``(lower, upper)`` and the predicted room's mid-height
    ``zero_level + height / 2`` lies inside the GT room's ``(min_height, max_height)``
    (strict inequalities); other pairs score 0. HOV-SG re-downsamples the GT cloud
    in every loop iteration; here it is downsampled once.
"""

from __future__ import annotations

import dataclasses
from typing import Hashable, Mapping, Sequence

import numpy as onp
from scipy.spatial import cKDTree

from ..errors import LexisgError
from .geometry import RoomBoxes, check_points, voxel_downsample, voxel_keys

__all__ = [
    "HydraRoomMetrics",
    "HovsgRoomMetrics",
    "GtRoomBev",
    "PredictedRoom",
    "score_rooms_hydra",
    "hydra_room_metrics",
    "hovsg_share",
    "hovsg_room_metrics",
    "hovsg_gt_rooms",
    "hovsg_predicted_room",
]


# --- Hydra -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class HydraRoomMetrics:
    """Hydra's voxel-overlap room metrics (``variant == "hydra"``).

    ``overlaps[i, j]`` counts voxels shared by GT room ``gt_ids[i]`` and predicted
    room ``est_ids[j]``.
    """

    total_precision: float
    total_recall: float
    precisions: tuple[float, ...]
    recalls: tuple[float, ...]
    gt_ids: tuple
    est_ids: tuple
    gt_sizes: tuple[int, ...]
    est_sizes: tuple[int, ...]
    overlaps: onp.ndarray
    variant: str = "hydra"


def _key_set(keys: onp.ndarray, field: str) -> set[tuple[int, int, int]]:
    k = onp.asarray(keys)
    if k.ndim != 2 or k.shape[1] != 3 or not onp.issubdtype(k.dtype, onp.integer):
        raise LexisgError(f"{field}: voxel keys must be an integer (K, 3) array, got {k.shape} {k.dtype}")
    return set(map(tuple, k.tolist()))


def score_rooms_hydra(
    gt_rooms: Mapping[Hashable, onp.ndarray], est_rooms: Mapping[Hashable, onp.ndarray]
) -> HydraRoomMetrics:
    """Hydra's ``scoreRooms`` on rooms given as integer voxel keys ``(K, 3)``.

    Empty rooms score 0 (as in Hydra); an empty side makes its total 0.
    """
    gt_sets = [_key_set(v, f"gt_rooms[{k!r}]") for k, v in gt_rooms.items()]
    est_sets = [_key_set(v, f"est_rooms[{k!r}]") for k, v in est_rooms.items()]
    overlaps = onp.zeros((len(gt_sets), len(est_sets)))
    for i, g in enumerate(gt_sets):
        for j, e in enumerate(est_sets):
            overlaps[i, j] = len(g & e)
    gt_sizes = tuple(len(g) for g in gt_sets)
    est_sizes = tuple(len(e) for e in est_sets)
    max_gt = overlaps.max(axis=1) if est_sets else onp.zeros(len(gt_sets))
    max_est = overlaps.max(axis=0) if gt_sets else onp.zeros(len(est_sets))
    recalls = tuple(float(m / s) if s else 0.0 for m, s in zip(max_gt, gt_sizes))
    precisions = tuple(float(m / s) if s else 0.0 for m, s in zip(max_est, est_sizes))
    total_gt = sum(gt_sizes)
    total_est = sum(est_sizes)
    return HydraRoomMetrics(
        total_precision=float(max_est.sum() / total_est) if total_est else 0.0,
        total_recall=float(max_gt.sum() / total_gt) if total_gt else 0.0,
        precisions=precisions,
        recalls=recalls,
        gt_ids=tuple(gt_rooms.keys()),
        est_ids=tuple(est_rooms.keys()),
        gt_sizes=gt_sizes,
        est_sizes=est_sizes,
        overlaps=overlaps,
    )


def hydra_room_metrics(
    map_points: onp.ndarray,
    rooms: RoomBoxes,
    est_room_points: Mapping[Hashable, onp.ndarray],
    voxel_size: float = 0.1,
    only_labeled: bool = True,
) -> HydraRoomMetrics:
    """Hydra's room metrics from points.

    Parameters
    ----------
    map_points:
        ``(N, 3)`` points of the mapped space (Hydra: TSDF voxels with weight and
        distance above threshold); their voxels, assigned by centre to the first
        containing box of ``rooms``, are the ground-truth rooms.
    rooms:
        Ground-truth room boxes.
    est_room_points:
        Predicted room id -> ``(K, 3)`` points (e.g. the free-space voxels near the
        room's places, or the room's reconstructed points).
    voxel_size:
        Voxel edge (Hydra's TSDF voxel size).
    only_labeled:
        Keep only predicted voxels whose centre is inside some GT room (Hydra's
        default for the papers' numbers).
    """
    pts = check_points(map_points, "map_points")
    keys = onp.unique(voxel_keys(pts, voxel_size), axis=0)
    labels = rooms.assign((keys + 0.5) * voxel_size)
    gt = {rid: keys[labels == k] for k, rid in enumerate(rooms.unique_rooms)}
    est = {}
    for rid, p in est_room_points.items():
        p = check_points(p, f"est_room_points[{rid!r}]")
        k = onp.unique(voxel_keys(p, voxel_size), axis=0).reshape(-1, 3)
        if only_labeled and k.shape[0]:
            k = k[rooms.assign((k + 0.5) * voxel_size) >= 0]
        est[rid] = k
    return score_rooms_hydra(gt, est)


# --- HOV-SG ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GtRoomBev:
    """A ground-truth room for the HOV-SG evaluation.

    Attributes
    ----------
    room_id:
        Any hashable id.
    bev_points:
        ``(K, 3)`` the room's bird's-eye-view points (its floor area, up coordinate
        at ``min_height``).
    min_height, max_height, mean_height:
        The room's vertical extent and mean height (up coordinate).
    """

    room_id: Hashable
    bev_points: onp.ndarray
    min_height: float
    max_height: float
    mean_height: float


@dataclasses.dataclass(frozen=True)
class PredictedRoom:
    """A predicted room: its points, floor level and height (up coordinate)."""

    room_id: Hashable
    points: onp.ndarray
    zero_level: float
    height: float


@dataclasses.dataclass(frozen=True)
class HovsgRoomMetrics:
    """HOV-SG's BEV room precision/recall (``variant == "hovsg"``).

    ``share_over_pred[j, i] = min(1, share(GT_i -> pred_j))`` and
    ``share_over_gt[j, i] = min(1, share(pred_j -> GT_i))`` (0 for pairs not scored).
    """

    precision: float
    recall: float
    share_over_pred: onp.ndarray
    share_over_gt: onp.ndarray
    gt_ids: tuple
    pred_ids: tuple
    variant: str = "hovsg"


def hovsg_share(a: onp.ndarray, b: onp.ndarray, radius: float = 0.05) -> float:
    """``#{points of a with a point of b closer than radius} / |b|`` (0 if either is empty).

    Not clipped; HOV-SG clips it to 1 where it is used.
    """
    a = onp.asarray(a, dtype=onp.float64).reshape(-1, 3)
    b = onp.asarray(b, dtype=onp.float64).reshape(-1, 3)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return 0.0
    dist, _ = cKDTree(b).query(a, k=1, distance_upper_bound=radius)
    return float(onp.isfinite(dist).sum() / b.shape[0])


def hovsg_room_metrics(
    gt_rooms: Sequence[GtRoomBev],
    pred_rooms: Sequence[PredictedRoom],
    floors: Sequence[tuple[float, float]] | None = None,
    up_axis: int = 2,
    voxel_size: float = 0.05,
    radius: float = 0.05,
) -> HovsgRoomMetrics:
    """HOV-SG's room precision and recall.

    Parameters
    ----------
    gt_rooms, pred_rooms:
        The rooms (see :class:`GtRoomBev`, :class:`PredictedRoom`).
    floors:
        ``(lower, upper)`` heights of each floor; a GT room is scored only if its
        ``mean_height`` lies strictly inside one. ``None``: a single unbounded floor.
    up_axis:
        Index of the vertical coordinate (HOV-SG's Habitat frame uses 1; z-up is 2).
    voxel_size, radius:
        BEV downsampling voxel and share radius (both 5 cm in HOV-SG).
    """
    if up_axis not in (0, 1, 2):
        raise LexisgError(f"up_axis: must be 0, 1 or 2, got {up_axis}")
    if floors is None:
        floors = [(-onp.inf, onp.inf)]
    if not gt_rooms or not pred_rooms:
        raise LexisgError(
            f"rooms: need at least one GT and one predicted room, got {len(gt_rooms)} and {len(pred_rooms)}"
        )
    gt_down = [
        voxel_downsample(check_points(g.bev_points, f"gt_rooms[{i}].bev_points"), voxel_size)[0]
        for i, g in enumerate(gt_rooms)
    ]
    pred_pts = [check_points(p.points, f"pred_rooms[{j}].points") for j, p in enumerate(pred_rooms)]
    over_pred = onp.zeros((len(pred_rooms), len(gt_rooms)))
    over_gt = onp.zeros((len(pred_rooms), len(gt_rooms)))
    for i, g in enumerate(gt_rooms):
        if not any(lo < g.mean_height < hi for lo, hi in floors):
            continue
        for j, p in enumerate(pred_rooms):
            mid = p.zero_level + p.height / 2.0
            if not (g.min_height < mid < g.max_height):
                continue
            bev = pred_pts[j].copy()
            bev[:, up_axis] = g.min_height
            bev = voxel_downsample(bev, voxel_size)[0]
            over_pred[j, i] = min(hovsg_share(gt_down[i], bev, radius), 1.0)
            over_gt[j, i] = min(hovsg_share(bev, gt_down[i], radius), 1.0)
    return HovsgRoomMetrics(
        precision=float(over_pred.max(axis=1).mean()),
        recall=float(over_gt.max(axis=0).mean()),
        share_over_pred=over_pred,
        share_over_gt=over_gt,
        gt_ids=tuple(g.room_id for g in gt_rooms),
        pred_ids=tuple(p.room_id for p in pred_rooms),
    )


def hovsg_gt_rooms(gt_points: onp.ndarray, rooms: RoomBoxes, up_axis: int = 2) -> list[GtRoomBev]:
    """HOV-SG's ground-truth rooms from a ground-truth cloud and room boxes: each room's
    points (by :meth:`RoomBoxes.assign`), its floor and ceiling the lowest and highest of
    them (``mean_height`` halfway), and its bird's-eye view at the floor. Rooms with no
    point are left out."""
    if up_axis not in (0, 1, 2):
        raise LexisgError(f"up_axis: must be 0, 1 or 2, got {up_axis}")
    pts = check_points(gt_points, "gt_points")
    labels = rooms.assign(pts)
    out = []
    for k, rid in enumerate(rooms.unique_rooms):
        p = pts[labels == k].copy()
        if p.shape[0] == 0:
            continue
        lo, hi = float(p[:, up_axis].min()), float(p[:, up_axis].max())
        p[:, up_axis] = lo
        out.append(GtRoomBev(rid, p, lo, hi, 0.5 * (lo + hi)))
    return out


def hovsg_predicted_room(room_id: Hashable, points: onp.ndarray, up_axis: int = 2) -> PredictedRoom:
    """A predicted room for HOV-SG from its cloud (ground-truth frame): floor level and
    height from the 1st and 99th percentiles of the up coordinate."""
    p = check_points(points, f"points[{room_id!r}]")
    lo, hi = onp.percentile(p[:, up_axis], [1.0, 99.0]) if p.shape[0] else (0.0, 0.0)
    return PredictedRoom(room_id, p, float(lo), float(hi - lo))
