"""Chamfer distance of a reconstruction, as the feed-forward SLAM papers compute it.

Definition (VGGT-SLAM 1.0 ``evals/geometry_eval_utils.py::chamfer_distance_RMSE``,
labelled there "adapted from MASt3R-SLAM"; see ``shared/notes/metrics.md``):

1. the trajectory's Sim(3) alignment (evo Umeyama with scale, estimate onto ground
   truth) is applied to the reconstructed points;
2. optionally a point-to-point ICP refines it (SE(3)): both clouds are voxel
   downsampled at 5 cm and correspondences are kept within 0.1 m;
3. nearest-neighbour distances both ways (scipy ``cKDTree``), each clipped at
   ``max_error = 0.5`` m;
4. ``accuracy = RMSE(estimate -> ground truth)``,
   ``completion = RMSE(ground truth -> estimate)``,
   ``chamfer = (accuracy + completion) / 2``.

Per room (as LEXI-SG reports it): after the global alignment (and ICP), both
clouds are split with the ground-truth room boxes (:class:`RoomBoxes`; a point goes
to the first box that contains it) and the three numbers are computed per room.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import numpy as onp
from scipy.spatial import cKDTree

from ..alignment import umeyama
from ..errors import LexisgError
from ..sim3 import Sim3
from .geometry import RoomBoxes, apply_sim3, capacity_bucket, check_points, voxel_downsample

__all__ = [
    "ChamferResult",
    "IcpResult",
    "IcpSettings",
    "register_reconstruction",
    "icp_point_to_point",
    "chamfer_distance",
    "chamfer_per_room",
]


@dataclasses.dataclass(frozen=True)
class ChamferResult:
    """Accuracy, completion and chamfer distance (metres, RMSE of clipped distances).

    ``accuracy`` is ``None`` when the estimate is empty (nothing to measure), and
    ``completion`` is ``None`` when the ground truth is empty; ``chamfer`` is ``None``
    when either is.
    """

    accuracy: float | None
    completion: float | None
    chamfer: float | None
    num_est: int
    num_gt: int


@dataclasses.dataclass(frozen=True)
class IcpResult:
    """Point-to-point ICP outcome.

    Attributes
    ----------
    transform:
        SE(3) (as ``Sim3`` with unit scale) mapping the source onto the target.
    fitness:
        Share of source points with a correspondence within ``max_distance``.
    inlier_rmse:
        RMSE of those correspondences.
    iterations:
        Iterations run.
    converged:
        Stopped on the relative-change criterion before ``max_iterations``.
    """

    transform: Sim3
    fitness: float
    inlier_rmse: float
    iterations: int
    converged: bool


@partial(jax.jit, static_argnames=("with_scale",))
def _weighted_umeyama(src, dst, w, with_scale: bool) -> Sim3:
    return umeyama(src, dst, weights=w, with_scale=with_scale)


def icp_point_to_point(
    source: onp.ndarray,
    target: onp.ndarray,
    max_distance: float = 0.1,
    init: Sim3 | None = None,
    max_iterations: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
) -> IcpResult:
    """Rigid point-to-point ICP (scipy ``cKDTree`` correspondences, Umeyama SE(3) fit).

    Each iteration pairs every (transformed) source point with its nearest target
    point, keeps pairs closer than ``max_distance``, and refits the full transform
    from the original source points to the paired targets. It stops when fitness and
    inlier RMSE change by less than the relative thresholds (Open3D's criteria and
    defaults) or after ``max_iterations``. Correspondence sets are padded to powers
    of two so the fit compiles a bounded number of times.
    """
    src = check_points(source, "source")
    dst = check_points(target, "target")
    if src.shape[0] < 3 or dst.shape[0] < 3:
        raise LexisgError(
            f"icp: need at least 3 points in each cloud, got {src.shape[0]} and {dst.shape[0]}"
        )
    tree = cKDTree(dst)
    transform = Sim3.identity() if init is None else init
    size = capacity_bucket(src.shape[0])
    pad_src = onp.zeros((size, 3))
    pad_src[: src.shape[0]] = src

    def evaluate(t: Sim3) -> tuple[onp.ndarray, onp.ndarray, float, float]:
        moved = apply_sim3(t, src)
        dist, idx = tree.query(moved, k=1, distance_upper_bound=max_distance)
        inl = onp.isfinite(dist)
        n_in = int(inl.sum())
        fit = n_in / src.shape[0]
        rmse = float(onp.sqrt(onp.mean(dist[inl] ** 2))) if n_in else 0.0
        return inl, idx, fit, rmse

    inliers, idx, fitness, rmse = evaluate(transform)
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        if int(inliers.sum()) < 3:
            break
        pad_dst = onp.zeros((size, 3))
        w = onp.zeros(size)
        pad_dst[: src.shape[0]][inliers] = dst[idx[inliers]]
        w[: src.shape[0]][inliers] = 1.0
        fitted = _weighted_umeyama(pad_src, pad_dst, w, with_scale=False)
        transform = Sim3(wxyz_xyz_logs=onp.asarray(fitted.wxyz_xyz_logs, dtype=onp.float64))
        inliers, idx, new_fit, new_rmse = evaluate(transform)
        done = abs(new_fit - fitness) < relative_fitness and abs(new_rmse - rmse) < relative_rmse
        fitness, rmse = new_fit, new_rmse
        if done:
            converged = True
            break
    return IcpResult(transform, fitness, rmse, it, converged)


def _rmse_clipped(dist: onp.ndarray, max_error: float) -> float:
    d = onp.clip(dist, 0.0, max_error)
    return float(onp.sqrt(onp.mean(d * d)))


def _chamfer(est: onp.ndarray, gt: onp.ndarray, max_error: float) -> ChamferResult:
    acc = comp = None
    if est.shape[0] and gt.shape[0]:
        acc = _rmse_clipped(cKDTree(gt).query(est, k=1)[0], max_error)
        comp = _rmse_clipped(cKDTree(est).query(gt, k=1)[0], max_error)
    elif gt.shape[0]:
        comp = float(max_error)  # no estimate: every GT point is missed (clipped)
    elif est.shape[0]:
        acc = float(max_error)
    cham = None if acc is None or comp is None else 0.5 * (acc + comp)
    return ChamferResult(acc, comp, cham, int(est.shape[0]), int(gt.shape[0]))


@dataclasses.dataclass(frozen=True)
class IcpSettings:
    """ICP refinement settings (defaults as in the chamfer evaluation: 5 cm voxels,
    0.1 m correspondences, Open3D's 30 iterations)."""

    voxel_size: float = 0.05
    max_correspondence: float = 0.1
    max_iterations: int = 30


def register_reconstruction(
    est_points: onp.ndarray,
    gt_points: onp.ndarray,
    alignment: Sim3 | None = None,
    icp: bool | IcpSettings = False,
) -> tuple[onp.ndarray, Sim3]:
    """Move the estimate onto the ground truth: ``alignment`` first, then optional ICP.

    ICP runs on the voxel-downsampled clouds and its SE(3) result is applied to the
    full estimate. Returns the moved points and the total ``Sim3`` applied.
    """
    est = check_points(est_points, "est_points")
    gt = check_points(gt_points, "gt_points")
    total = Sim3.identity() if alignment is None else alignment
    moved = est if alignment is None else apply_sim3(alignment, est)
    settings = IcpSettings() if icp is True else icp
    if settings:
        src, _ = voxel_downsample(moved, settings.voxel_size)
        dst, _ = voxel_downsample(gt, settings.voxel_size)
        refine = icp_point_to_point(
            src,
            dst,
            max_distance=settings.max_correspondence,
            max_iterations=settings.max_iterations,
        ).transform
        moved = apply_sim3(refine, moved)
        total = refine @ total
    return moved, total


def chamfer_distance(
    est_points: onp.ndarray,
    gt_points: onp.ndarray,
    alignment: Sim3 | None = None,
    icp: bool | IcpSettings = False,
    max_error: float = 0.5,
) -> ChamferResult:
    """Chamfer distance of a reconstruction against ground-truth points.

    Parameters
    ----------
    est_points, gt_points:
        ``(N, 3)`` and ``(M, 3)`` clouds.
    alignment:
        ``Sim3`` applied to the estimate first, typically
        ``ate(...).alignment`` with ``"sim3"`` (estimate onto ground truth).
    icp:
        Refine with point-to-point ICP after the alignment (``True`` for the
        default :class:`IcpSettings`).
    max_error:
        Clip for every nearest-neighbour distance.
    """
    moved, _ = register_reconstruction(est_points, gt_points, alignment, icp)
    return _chamfer(moved, check_points(gt_points, "gt_points"), max_error)


def chamfer_per_room(
    est_points: onp.ndarray,
    gt_points: onp.ndarray,
    rooms: RoomBoxes,
    alignment: Sim3 | None = None,
    icp: bool | IcpSettings = False,
    max_error: float = 0.5,
) -> dict:
    """Chamfer distance per ground-truth room.

    The whole estimate is registered once (:func:`register_reconstruction`); then
    both clouds are split by ``rooms`` (first containing box wins; points in no box
    are dropped) and a :class:`ChamferResult` is computed for each room id.
    """
    moved, _ = register_reconstruction(est_points, gt_points, alignment, icp)
    gt = check_points(gt_points, "gt_points")
    est_room = rooms.assign(moved)
    gt_room = rooms.assign(gt)
    return {
        rid: _chamfer(moved[est_room == k], gt[gt_room == k], max_error)
        for k, rid in enumerate(rooms.unique_rooms)
    }
