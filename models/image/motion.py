"""Degenerate camera motion from verified matches: a still camera or a pure rotation.

Without translation there is no parallax: every pair of views is related by the
infinite homography ``H = K R K^-1`` and nothing can be triangulated, so structure
from motion either fails or returns noise. This module tests the matches for that
case and, when it holds, recovers the rotations alone (translation zero, depth
unknown), which is the honest reconstruction of such a batch.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Optional, Tuple

import cv2
import numpy as np

__all__ = ["MotionCheck", "check_rotation_only", "fit_rotation", "is_pure_rotation", "rotation_angle_deg"]

Matches = Dict[Tuple[int, int], Tuple[np.ndarray, np.ndarray]]


@dataclasses.dataclass
class MotionCheck:
    """Outcome of :func:`check_rotation_only` for ``F`` frames."""

    degenerate: bool
    """Every matched pair is explained by a rotation about the camera centre."""
    kind: str
    """``"still"`` (rotations under ``still_deg``), ``"rotation"``, or ``""``."""
    rotations: np.ndarray
    """``(F, 3, 3)`` camera-to-first-frame rotations; NaN for frames not connected."""
    parallax_px: float
    """Largest per-pair median residual of the rotation-only model, pixels."""


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of the rotation matrix ``R``, degrees."""
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(np.asarray(R, np.float64))[0])))


def fit_rotation(K: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Rotation ``R_ba`` (rays of a to rays of b) and the per-match pixel residuals."""
    Kinv = np.linalg.inv(K)
    ra = np.c_[xa, np.ones(len(xa))] @ Kinv.T
    rb = np.c_[xb, np.ones(len(xb))] @ Kinv.T
    ra /= np.linalg.norm(ra, axis=1, keepdims=True)
    rb /= np.linalg.norm(rb, axis=1, keepdims=True)
    keep = np.ones(len(xa), bool)
    R = np.eye(3)
    for _ in range(3):  # Kabsch on bearings, then trim gross outliers and refit
        u, _, vt = np.linalg.svd(rb[keep].T @ ra[keep])
        R = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
        proj = (ra @ R.T) @ K.T
        res = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - xb, axis=1)
        keep = res < max(3.0, 3 * np.median(res))
    return R, res


def is_pure_rotation(residuals: np.ndarray, inlier_px: float, share: float, median_px: float,
                     p90_px: Optional[float] = None, min_inliers: int = 0) -> bool:
    """Whether the per-match pixel residuals of a rotation-only fit (:func:`fit_rotation`)
    show a camera turning about its centre.

    The tests are over the inliers, the residuals under ``inlier_px`` (raw descriptor
    matches of a pure turn are a few per cent wrong): at least ``share`` of all the
    matches and at least ``min_inliers`` of them must be inliers, their median at most
    ``median_px`` and, with ``p90_px`` (None: no such test), their 90th percentile at most
    ``p90_px``. A camera that stepped sideways leaves parallax, residuals that grow with
    the step and with the nearness of what it sees.
    """
    res = np.asarray(residuals, np.float64).ravel()
    inl = res[res < inlier_px]
    if len(inl) == 0 or len(inl) < min_inliers or len(inl) < share * len(res):
        return False
    if np.median(inl) > median_px:
        return False
    return p90_px is None or float(np.percentile(inl, 90)) <= p90_px


def check_rotation_only(matches: Matches, K: np.ndarray, num_frames: int,
                        max_parallax_px: float = 1.0, still_deg: float = 0.5,
                        min_matches: int = 15) -> MotionCheck:
    """Is the batch a still camera or a pure rotation? Rotations chained from frame 0.

    A pair counts when it has at least ``min_matches`` verified matches; the batch is
    degenerate when every counted pair's median residual under the best rotation-only
    model is at most ``max_parallax_px`` and at least one pair counted.
    """
    rots = np.full((num_frames, 3, 3), np.nan)
    rel: Dict[Tuple[int, int], np.ndarray] = {}
    worst = 0.0
    for (a, b), (xa, xb) in matches.items():
        if len(xa) < min_matches:
            continue
        R, res = fit_rotation(K, xa, xb)
        worst = max(worst, float(np.median(res)))
        rel[(a, b)] = R
    if not rel or worst > max_parallax_px:
        return MotionCheck(False, "", rots, worst if rel else float("inf"))
    # Chain camera-to-frame-0 rotations along a breadth-first tree of matched pairs.
    rots[0] = np.eye(3)
    frontier = [0]
    while frontier:
        a = frontier.pop(0)
        for (i, j), R in rel.items():  # R maps rays of i to rays of j: R_ji
            if i == a and np.isnan(rots[j]).any():
                rots[j] = rots[i] @ R.T
                frontier.append(j)
            elif j == a and np.isnan(rots[i]).any():
                rots[i] = rots[j] @ R
                frontier.append(i)
    known = ~np.isnan(rots).any(axis=(1, 2))
    angles = [rotation_angle_deg(r) for r in rots[known]]
    kind = "still" if max(angles) < still_deg else "rotation"
    return MotionCheck(True, kind, rots, worst)
