"""Checks of a room model that need no ground truth: keep the part the frames' own matches support.

Incremental SfM can join two parts of a batch wrongly: frames on either side of a run
that did not register, linked only by a few matches of a repeated texture, or a pair of
consecutive frames placed at orientations their matches contradict. Such a model
reprojects its own points well (bundle adjustment made it self-consistent), so its
reprojection error does not show it, but it places part of the room metres away, and
that part then carries the room's transition edges into the map.

The test here uses the consecutive frames' own SIFT matches, which the model did not
choose:

* two registered frames adjacent in the batch whose matches fit a rotation (the turn
  between them, :func:`.motion.fit_rotation`) that differs from the model's relative
  rotation by more than ``max_turn_error_deg`` are *contradicted*;
* two registered frames adjacent in the batch whose matches show parallax, and whose
  essential matrix puts the second camera in a direction more than
  ``max_step_error_deg`` from where the model puts it, are contradicted too (a corridor
  of repeated doors folded onto itself: frames further along placed back at its start);
* two registered frames separated only by unregistered frames are *unsupported* when
  they have fewer than ``min_matches`` matches and the model holds fewer than
  ``min_gap_support`` verified matches between frames on the two sides.

The batch is cut at every contradicted or unsupported link and the part with the most
registered frames is kept; the other frames become unregistered (never re-invented),
and the points only they observe are dropped. A camera that turns between frames while
it moves has a fitted rotation within a few degrees of the true one at these frame
rates, far inside the 30-degree default.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np

from .keyframes import _sift_settings
from .motion import fit_rotation, rotation_angle_deg
from .pairs import match_descriptors, sift_features
from .sfm import SfmOptions, SfmResult

__all__ = ["ConsistencyOptions", "consistent_part", "frame_matches"]

Matches = Dict[Tuple[int, int], Tuple[np.ndarray, np.ndarray]]


@dataclasses.dataclass(frozen=True)
class ConsistencyOptions:
    """Settings of :func:`consistent_part`."""

    enabled: bool = True
    max_turn_error_deg: float = 30.0
    """Largest difference between a consecutive pair's model rotation and the rotation
    its matches fit."""
    min_matches: int = 30
    """Matches a link needs to be tested (adjacent frames) or to count as support
    (frames across an unregistered run)."""
    max_step_error_deg: float = 120.0
    """Largest angle between the model's step from one frame to the next and the step
    direction of their essential matrix, tested where the matches show parallax ..."""
    min_parallax_px: float = 3.0
    """... (the median residual of the best pure rotation at least this many pixels)."""
    min_gap_support: int = 100
    """... or the model's verified matches between frames on the two sides of the run."""


def _step_direction(K: np.ndarray, xa: np.ndarray, xb: np.ndarray, min_inliers: int) -> Optional[np.ndarray]:
    """Unit direction of camera b's centre in camera a's frame, from the essential matrix
    of the matches (OpenCV, RANSAC at 1 px; the cheirality check fixes the sign), or None."""
    xa, xb = np.asarray(xa, np.float64), np.asarray(xb, np.float64)
    E, mask = cv2.findEssentialMat(xa, xb, K, cv2.RANSAC, 0.999, 1.0)
    if E is None or E.shape != (3, 3) or mask is None or int(mask.sum()) < min_inliers:
        return None
    n, R, t, _ = cv2.recoverPose(E, xa, xb, K, mask=mask.copy())
    if n < min_inliers:
        return None
    c = -R.T @ t.ravel()  # x_b = R x_a + t: b's centre in a's frame
    return c / np.linalg.norm(c)


def consistent_part(res: SfmResult, matches: Matches, K: np.ndarray,
                    options: ConsistencyOptions = ConsistencyOptions()) -> Tuple[SfmResult, List[str]]:
    """``res`` reduced to its largest supported part, and a note per cut link.

    ``matches``: ``(a, b) -> (xy_a, xy_b)`` raw matches between batch frames (at least the
    pairs of consecutive registered frames; pairs not in it count as having none).
    """
    reg = np.asarray(res.registered, bool)
    frames = np.flatnonzero(reg)
    if not options.enabled or len(frames) < 2:
        return res, []
    cuts, notes = [], []
    for a, b in zip(frames[:-1], frames[1:]):
        xa, xb = matches.get((int(a), int(b)), (np.zeros((0, 2)), np.zeros((0, 2))))
        n = len(xa)
        if b > a + 1:
            cross = sum(len(v[0]) for (i, j), v in res.matches.items()
                        if reg[i] and reg[j] and min(i, j) <= a and max(i, j) >= b)
            if n < options.min_matches and cross < options.min_gap_support:
                cuts.append(b)
                notes.append(f"frames {a} and {b} are joined across {b - a - 1} unregistered frames "
                             f"by {n} matches and {cross} verified matches across the gap (fewer than "
                             f"{options.min_matches} and {options.min_gap_support})")
            continue
        if n < options.min_matches:
            continue
        R_fit, resid = fit_rotation(K, xa, xb)  # rays of a -> rays of b
        Ta, Tb = res.cam_to_world[a], res.cam_to_world[b]
        R_model = Tb[:3, :3].T @ Ta[:3, :3]
        err = rotation_angle_deg(R_model @ R_fit.T)
        if err > options.max_turn_error_deg:
            cuts.append(b)
            notes.append(f"frames {a} and {b}: the model turns them {err:.0f} degrees away from what "
                         f"their {n} matches show")
            continue
        if np.median(resid) < options.min_parallax_px:
            continue  # (nearly) a pure turn: the direction of the step is not observed
        step = _step_direction(K, xa, xb, options.min_matches)
        if step is None:
            continue
        c_model = (np.linalg.inv(Ta) @ np.append(Tb[:3, 3], 1.0))[:3]  # b's centre in camera a
        norm = np.linalg.norm(c_model)
        if norm <= 0:
            continue
        dev = float(np.degrees(np.arccos(np.clip(c_model @ step / norm, -1.0, 1.0))))
        if dev > options.max_step_error_deg:
            cuts.append(b)
            notes.append(f"frames {a} and {b}: the model steps {dev:.0f} degrees away from the direction "
                         f"their {n} matches show")
    if not cuts:
        return res, []
    part = np.searchsorted(np.asarray(cuts), frames, side="right")  # part index of each frame
    best = int(np.argmax(np.bincount(part)))
    keep = np.zeros(len(reg), bool)
    keep[frames[part == best]] = True
    return _restrict(res, keep), notes


def _restrict(res: SfmResult, keep: np.ndarray) -> SfmResult:
    """``res`` with only the frames ``keep`` registered and the points two of them observe."""
    obs_ok = keep[res.obs_frame]
    seen = np.bincount(res.obs_point[obs_ok], minlength=len(res.points))
    live = seen >= 2
    new_row = np.cumsum(live) - 1
    sel = obs_ok & live[res.obs_point]
    poses = res.cam_to_world.copy()
    poses[~keep] = np.nan
    matches = {k: v for k, v in res.matches.items() if keep[k[0]] and keep[k[1]]}
    return dataclasses.replace(
        res, registered=keep.copy(), cam_to_world=poses, points=res.points[live],
        colors=np.asarray(res.colors).reshape(-1, 3)[live], point_error=res.point_error[live],
        obs_frame=res.obs_frame[sel], obs_point=new_row[res.obs_point[sel]], obs_xy=res.obs_xy[sel],
        obs_kp=None if res.obs_kp is None else res.obs_kp[sel], matches=matches)


def frame_matches(images: np.ndarray, registered: np.ndarray, sfm: SfmOptions, ratio: float,
                  known: Optional[Matches] = None) -> Matches:
    """Raw SIFT matches between each pair of consecutive registered frames of ``(F, H, W, 3)``
    uint8 ``images`` (pairs in ``known`` reused; the features are cached by image)."""
    feats, octave = _sift_settings(images.shape[1:], sfm)
    out: Matches = {}
    frames = np.flatnonzero(registered)
    for a, b in zip(frames[:-1], frames[1:]):
        key = (int(a), int(b))
        if known is not None and key in known:
            out[key] = known[key]
            continue
        ka, kb = (sift_features(cv2.cvtColor(images[k], cv2.COLOR_RGB2GRAY), feats, octave) for k in key)
        m = match_descriptors(ka[1], kb[1], ratio)
        out[key] = (ka[0][m[:, 0]], kb[0][m[:, 1]]) if len(m) else (np.zeros((0, 2)), np.zeros((0, 2)))
    return out
