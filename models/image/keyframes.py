"""Keyframe structure from motion: COLMAP on a few well-spread frames, the rest by PnP.

Incremental SfM over every frame of a room batch spends most of its time in matching
(all pairs) and in the repeated bundle adjustments of the growing model. Here COLMAP
(:func:`.sfm.run_sfm`) reconstructs only the keyframes: every ``step``-th frame of the
batch (and its last), and every frame where the camera has turned ``max_turn_deg`` since
the last keyframe (measured from consecutive frames' matches), since keyframes of a
turning camera ``step`` frames apart share too few points for a right model. Every other
frame is then registered against the triangulated points:

1. its SIFT features (COLMAP's extractor, in memory) are matched to the nearest
   registered frames in time (mutual nearest neighbours with Lowe's ratio, OpenCV);
2. the matched keypoints that belong to a triangulated point give 2D-3D
   correspondences, and OpenCV's ``solvePnPRansac`` (AP3P inside RANSAC) followed by a
   Levenberg-Marquardt refinement on the inliers gives the pose. A registered frame's
   inliers become its observations (sparse depth), and it joins the frames later
   frames are matched with. Its matches with those frames that have no point yet are
   triangulated (both rays in front, reprojection within ``reprojection_px``, rays
   meeting at ``min_triangulation_deg`` or more), so the model grows into the parts of
   the room the keyframes did not see and the next frames register against them.
   A PnP pose that turns the frame more than ``max_turn_error_deg`` away from the turn
   its matches with an adjacent registered frame fit is refused (a repeated texture on
   the far wall can explain the 2D-3D matches of a camera turned half-way round);
3. a frame with too few matches on model points for PnP, but with parallax against an
   adjacent registered frame, gets the relative pose of their essential matrix (OpenCV),
   its step length from the model points both see, refined by least squares over the
   epipolar and reprojection errors (SciPy);
4. a frame that none of these register but that matches an adjacent registered frame
   under a pure rotation (every match explained by ``x_b ~ K R K^-1 x_a`` within
   ``rotation_px``) gets that frame's centre and the rotated orientation. This is the
   exact model of a camera turning on the spot (the walkthroughs turn in place at each
   room), and the residual test refuses it wherever the camera moved.

After a consistency cut (:mod:`.consistency`) the frames it dropped go through 2-4
again, outwards from the part kept and the pure rotation first, and the model is
checked once more. Frames that pass none of these stay unregistered (NaN), never invented. When too few
keyframes register (for example a batch that only turns, where no keyframe pair has
parallax) the batch falls back to SfM over every frame.

Pure rotation is degenerate for SfM (nothing to triangulate from) but not for PnP
against points triangulated from other frames of the batch, which is why this order
also registers more frames than SfM over all of them.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Optional, Tuple

import cv2
import numpy as np

from .motion import fit_rotation, is_pure_rotation, rotation_angle_deg
from .pairs import match_descriptors, sift_features
from .sfm import SfmOptions, SfmResult, epipolar_support, run_sfm, timed

__all__ = ["KeyframeOptions", "consecutive_matches", "consecutive_turns", "keyframe_indices", "register_remaining",
           "run_keyframe_sfm", "uses_keyframes"]


@dataclasses.dataclass(frozen=True)
class KeyframeOptions:
    """Settings of :func:`run_keyframe_sfm`."""

    step: int = 3
    """Every ``step``-th batch frame (and the last) goes to COLMAP; 1: every frame."""
    min_frames: int = 12
    """Batches of at most this many frames run SfM on every frame."""
    neighbours: int = 3
    """Registered frames (nearest in time) each other frame is matched with."""
    ratio: float = 0.8
    reprojection_px: float = 3.0
    """RANSAC inlier threshold of PnP, pixels."""
    min_inlier_share: float = 0.3
    """Share of the 2D-3D correspondences PnP must explain."""
    rotation_px: float = 1.0
    """Largest median residual of the pure-rotation model for a rotation-only pose."""
    rotation_p90_px: float = 2.0
    """Largest 90th-percentile residual of that model (a sideways step of a few
    centimetres passes, one of 25 cm at 3-6 m does not: with 0.4 px keypoint noise at
    f = 160 px its residuals are 1.5 px median, 3.1 px at the 90th percentile)."""
    rotation_inlier_px: float = 4.0
    rotation_share: float = 0.7
    """The residual tests above are over the matches within ``rotation_inlier_px`` (raw
    SIFT matches of a pure turn are 5-15 % wrong, which alone puts the 90th percentile of
    all of them above 2 px), and at least this share of the matches must be among them."""
    rotation_reach: int = 2
    """Rotation-only poses come from registered frames at most this many frames away."""
    max_turn_deg: Optional[float] = 12.0
    """A frame also becomes a keyframe once the camera has turned this much since the last
    keyframe (the turn of each consecutive pair from its matches, a rotation fit), and
    where consecutive frames do not match; None: every ``step``-th frame only. A
    turning camera's keyframes ``step`` frames apart share too few points, and the model
    COLMAP builds from them goes wrong (measured on a turning batch of 21 frames at
    13-20 degrees per frame: camera-path error 0.19 m with every third frame, 0.007 m with
    every frame)."""
    max_turn_error_deg: float = 30.0
    """A PnP pose is refused when it turns the frame this much away from the turn its
    matches with an adjacent registered frame fit (:func:`_turn_agrees`)."""
    two_view: bool = True
    """A frame that PnP cannot register (too few of its matches have a point) but that
    shows parallax against an adjacent registered frame: the relative pose of their
    essential matrix, its step length from the points they share (:func:`_two_view_pose`)."""
    two_view_parallax_px: float = 2.0
    two_view_points: int = 8
    grow: bool = True
    """Triangulate new points between each frame PnP registers and the registered frames it
    was matched with, so the model grows into parts of the room the keyframes did not
    see and later frames register against them."""
    min_triangulation_deg: float = 2.0
    """Smallest angle between the two rays of a new point."""
    fallback_share: float = 0.5
    """Fewer than 3 registered keyframes, or fewer registered frames than this share of
    the batch in the end: SfM on every frame instead."""


def uses_keyframes(num_frames: int, options: KeyframeOptions) -> bool:
    """Whether :func:`run_keyframe_sfm` takes the keyframe path for this batch size."""
    return options.step > 1 and num_frames > options.min_frames


def _sift_settings(shape: Tuple[int, ...], sfm: SfmOptions) -> Tuple[int, int]:
    small = max(shape[:2]) <= sfm.small_side
    feats = sfm.max_features or (1024 if small else 2048)
    return feats, (sfm.first_octave if sfm.first_octave is not None else (0 if small else -1))


def consecutive_matches(images: np.ndarray, sfm: SfmOptions = SfmOptions(), ratio: float = 0.8,
                        seconds: Optional[Dict[str, float]] = None):
    """Mutual-ratio SIFT matches ``(k, k + 1) -> (xy_k, xy_k+1)`` of consecutive frames
    (features in memory, the same ones the keyframe path reuses)."""
    feats, octave = _sift_settings(images.shape[1:], sfm)
    with timed(seconds, "features"):
        kd = [sift_features(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), feats, octave) for im in images]
    out = {}
    with timed(seconds, "matching"):
        for k in range(len(images) - 1):
            m = match_descriptors(kd[k][1], kd[k + 1][1], ratio)
            if len(m):
                out[(k, k + 1)] = (kd[k][0][m[:, 0]], kd[k + 1][0][m[:, 1]])
    return out


def keyframe_indices(num_frames: int, step: int, turns_deg: Optional[np.ndarray] = None,
                     max_turn_deg: Optional[float] = None) -> np.ndarray:
    """Batch indices ``0, step, 2 step, ...`` and the last frame; with ``turns_deg``
    (``(num_frames - 1,)``, the turn from each frame to the next, inf where unmatched) and
    ``max_turn_deg``, also a keyframe wherever the turn since the last one reaches
    ``max_turn_deg`` (and on both sides of an unmatched pair), restarting the count of
    ``step`` there."""
    step = max(1, step)
    if turns_deg is None or max_turn_deg is None:
        idx = np.arange(0, num_frames, step)
        return idx if idx[-1] == num_frames - 1 else np.append(idx, num_frames - 1)
    turns = np.asarray(turns_deg, np.float64)
    out, acc, last = [0], 0.0, 0
    for k in range(1, num_frames):
        if not np.isfinite(turns[k - 1]) and out[-1] != k - 1:
            out.append(k - 1)  # the frame before a break
            acc, last = 0.0, k - 1
        acc += turns[k - 1]
        if k - last >= step or acc >= max_turn_deg or k == num_frames - 1:
            out.append(k)
            acc, last = 0.0, k
    return np.asarray(out, np.int64)


def consecutive_turns(matches, K: np.ndarray, num_frames: int, min_matches: int) -> np.ndarray:
    """Turn (degrees) from each frame to the next, from the rotation that best fits their
    matches (``matches`` as :func:`consecutive_matches`); inf where fewer than
    ``min_matches`` matches."""
    out = np.full(max(num_frames - 1, 0), np.inf)
    for (a, b), (xa, xb) in matches.items():
        if b == a + 1 and len(xa) >= min_matches:
            R, _ = fit_rotation(K, xa, xb)
            out[a] = rotation_angle_deg(R)
    return out


def _lift(res: SfmResult, kf: np.ndarray, f: int) -> SfmResult:
    """A keyframe model re-indexed to the ``f`` frames of the batch."""
    reg = np.zeros(f, bool)
    reg[kf] = res.registered
    poses = np.full((f, 4, 4), np.nan)
    poses[kf] = res.cam_to_world
    kps: List[np.ndarray] = [np.zeros((0, 2))] * f
    descs: List[np.ndarray] = [np.zeros((0, 128), np.float32)] * f
    for n, k in enumerate(kf):
        if res.keypoints is not None:
            kps[k], descs[k] = res.keypoints[n], res.descriptors[n]
    matches = {(int(kf[a]), int(kf[b])): m for (a, b), m in res.matches.items()}
    return dataclasses.replace(res, registered=reg, cam_to_world=poses, obs_frame=kf[res.obs_frame],
                               matches=matches, keypoints=kps, descriptors=descs)


class _PairFits:
    """Descriptor matches of frame pairs of ``res`` and the rotation fit of each pair's
    matched keypoints, each computed once (the frames' keypoints and descriptors do not
    change while :func:`register_remaining` runs). Pairs are ordered: Lowe's ratio test
    of :func:`.pairs.match_descriptors` is the first frame's, so ``(a, b)`` and
    ``(b, a)`` are matched apart. The arrays returned are read-only."""

    def __init__(self, res: SfmResult, K: np.ndarray, ratio: float) -> None:
        self._res, self._K, self._ratio = res, K, ratio
        self._matches: Dict[Tuple[int, int], np.ndarray] = {}
        self._rotations: Dict[Tuple[int, int], Tuple[np.ndarray, np.ndarray]] = {}

    def matches(self, a: int, b: int) -> np.ndarray:
        """Rows ``(keypoint of a, keypoint of b)``."""
        key = (int(a), int(b))
        if key not in self._matches:
            m = match_descriptors(self._res.descriptors[a], self._res.descriptors[b], self._ratio)
            m.flags.writeable = False
            self._matches[key] = m
        return self._matches[key]

    def rotation(self, a: int, b: int) -> Tuple[np.ndarray, np.ndarray]:
        """:func:`.motion.fit_rotation` of the matches of ``(a, b)``: ``R`` (rays of a to
        rays of b) and the per-match residuals, pixels."""
        key = (int(a), int(b))
        if key not in self._rotations:
            m, kp = self.matches(a, b), self._res.keypoints
            R, resid = fit_rotation(self._K, kp[a][m[:, 0]], kp[b][m[:, 1]])
            R.flags.writeable = resid.flags.writeable = False
            self._rotations[key] = (R, resid)
        return self._rotations[key]


def _pnp(obj: np.ndarray, img: np.ndarray, K: np.ndarray, options: KeyframeOptions,
         min_inliers: int):
    """Camera-to-model pose and inlier mask, or None."""
    if len(obj) < max(min_inliers, 6):
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=200,
                                             reprojectionError=options.reprojection_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    if not ok or inl is None or len(inl) < min_inliers or len(inl) < options.min_inlier_share * len(obj):
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    proj = (obj @ R.T + tvec.ravel())
    z = proj[:, 2]
    uv = (proj @ K.T)[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None]
    mask = (z > 1e-9) & (np.linalg.norm(uv - img, axis=1) < options.reprojection_px)
    if mask.sum() < min_inliers or mask.sum() < options.min_inlier_share * len(obj):
        return None
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ tvec.ravel()
    return T, mask


def run_keyframe_sfm(images: np.ndarray, K: np.ndarray, sfm: SfmOptions = SfmOptions(),
                     options: KeyframeOptions = KeyframeOptions(),
                     seconds: Optional[Dict[str, float]] = None,
                     consecutive: Optional[dict] = None) -> Tuple[SfmResult, Dict[str, int]]:
    """Reconstruct ``(F, H, W, 3)`` uint8 frames; also counts of how frames registered
    (``keyframes``, ``pnp``, ``rotation``, ``fallback``: 1 when SfM ran on every frame).
    ``consecutive``: :func:`consecutive_matches` of the frames, which places keyframes
    by the camera's turn (``options.max_turn_deg``); computed here when needed.

    ``seconds`` (optional) accumulates wall time per step as :func:`.sfm.run_sfm` does,
    plus ``pnp`` (PnP and rotation-only poses); the other frames' SIFT counts as
    ``features`` and their descriptor matching as ``matching``."""
    f, h, w, _ = images.shape
    counts = {"keyframes": 0, "pnp": 0, "rotation": 0, "fallback": 0}
    if not uses_keyframes(f, options):
        return _every_frame(images, K, sfm, counts, seconds, fallback=False)
    turns = None
    if options.max_turn_deg is not None:
        if consecutive is None:
            consecutive = consecutive_matches(images, sfm, options.ratio, seconds)
        turns = consecutive_turns(consecutive, K, f, sfm.min_inliers)
    kf = keyframe_indices(f, options.step, turns, options.max_turn_deg)
    if len(kf) == f:  # every frame is a keyframe: plain SfM
        return _every_frame(images, K, sfm, counts, seconds, fallback=False)
    res_k = run_sfm(images[kf], K, sfm, seconds)
    if res_k.registered.sum() < 3:
        return _every_frame(images, K, sfm, counts, seconds)
    res = _lift(res_k, kf, f)
    counts["keyframes"] = int(res.registered.sum())
    res = register_remaining(res, images, sfm, options, counts, seconds)
    if res.registered.sum() < options.fallback_share * f:
        return _every_frame(images, K, sfm, counts, seconds)
    res.support = epipolar_support(res)
    return res, counts


def register_remaining(res: SfmResult, images: np.ndarray, sfm: SfmOptions, options: KeyframeOptions,
                       counts: Dict[str, int], seconds: Optional[Dict[str, float]] = None,
                       rotation_first: bool = False) -> SfmResult:
    """``res`` with its unregistered frames registered where they can be: by PnP against
    the model's points (which grow by each new frame's triangulations), then by a checked
    pure rotation from an adjacent registered frame (steps 1-4 of the module docstring).
    Frames without SIFT features get them here. ``counts`` gains ``pnp`` and ``rotation``.
    ``rotation_first``: try the pure rotation before PnP (for frames a consistency cut
    dropped, where PnP against a few points of a repeated texture is the likelier error),
    growing outwards from the registered frames."""
    f, h, w, _ = images.shape
    res = dataclasses.replace(res, registered=res.registered.copy(), cam_to_world=res.cam_to_world.copy(),
                              matches=dict(res.matches), keypoints=list(res.keypoints),
                              descriptors=list(res.descriptors))
    Kr = res.K
    feats, octave = _sift_settings((h, w), sfm)
    # keypoint -> point row, per frame with a model
    kp2pt: Dict[int, np.ndarray] = {}
    for k in np.flatnonzero(res.registered):
        arr = np.full(len(res.keypoints[k]), -1, np.int64)
        sel = res.obs_frame == k
        arr[res.obs_kp[sel]] = res.obs_point[sel]
        kp2pt[int(k)] = arr
    obs_f, obs_p, obs_xy, obs_kp = [res.obs_frame], [res.obs_point], [res.obs_xy], [res.obs_kp]
    pending = [j for j in range(f) if not res.registered[j]]
    with timed(seconds, "features"):
        for j in pending:
            if res.keypoints[j] is None or len(res.keypoints[j]) == 0:
                grey = cv2.cvtColor(images[j], cv2.COLOR_RGB2GRAY)
                res.keypoints[j], res.descriptors[j] = sift_features(grey, feats, octave)
    fits = _PairFits(res, Kr, options.ratio)  # each pair matched once, whichever step asks first
    sweeps = [pending, pending[::-1]]
    if rotation_first and res.registered.any():  # outwards from the registered part first
        reg = np.flatnonzero(res.registered)
        sweeps.insert(0, [j for j in pending if j < reg[0]][::-1] + [j for j in pending if j > reg[-1]])
    for sweep in sweeps:
        for j in sweep:
            if res.registered[j]:
                continue
            if rotation_first:
                T = _rotation_pose(res, j, Kr, options, sfm.min_inliers, fits)
                if T is not None:
                    res.registered[j], res.cam_to_world[j] = True, T
                    counts["rotation"] += 1
                    continue
            near = sorted(kp2pt, key=lambda k: (abs(k - j), k))[:options.neighbours]
            xy_j = res.keypoints[j]
            rows, seen, found = [], set(), {}
            for k in near:
                with timed(seconds, "matching"):
                    m = fits.matches(j, k)
                if len(m) == 0:
                    continue
                found[k] = m
                pid = kp2pt[k][m[:, 1]]
                for (a, b), p in zip(m, pid):
                    if p >= 0 and a not in seen:
                        seen.add(a)
                        rows.append((a, p, k, b))
            got = None
            if rows:
                r = np.asarray(rows, np.int64)
                with timed(seconds, "pnp"):
                    got = _pnp(res.points[r[:, 1]].astype(np.float64), xy_j[r[:, 0]].astype(np.float64), Kr,
                               options, sfm.min_inliers)
                if got is not None and not _turn_agrees(res, j, got[0], Kr, options, sfm.min_inliers, fits):
                    got = None  # a pose its neighbour's matches contradict (a repeated texture)
                if got is not None:
                    T, mask = got
                    r = r[mask]
                    counts["pnp"] += 1
            if got is None and options.two_view:
                with timed(seconds, "pnp"):
                    got = _two_view_pose(res, j, found, kp2pt, Kr, options, sfm.min_inliers)
                if got is not None:
                    T, r = got
                    found = {int(r[0, 2]): found[int(r[0, 2])]}
                    counts["two_view"] = counts.get("two_view", 0) + 1
            if got is None:
                continue
            res.registered[j], res.cam_to_world[j] = True, T
            arr = np.full(len(xy_j), -1, np.int64)
            arr[r[:, 0]] = r[:, 1]
            kp2pt[j] = arr
            obs_f.append(np.full(len(r), j, np.int64))
            obs_p.append(r[:, 1])
            obs_xy.append(xy_j[r[:, 0]])
            obs_kp.append(r[:, 0])
            for k in np.unique(r[:, 2]):
                s = r[r[:, 2] == k]
                a, b = (j, int(k)) if j < k else (int(k), j)
                xa, xb = (xy_j[s[:, 0]], res.keypoints[k][s[:, 3]])
                res.matches[(a, b)] = (xa, xb) if j < k else (xb, xa)
            if options.grow:
                with timed(seconds, "pnp"):
                    for k, m in found.items():
                        new_obs = _triangulate_new(res, kp2pt, j, k, m, Kr, images, options)
                        for acc, part in zip((obs_f, obs_p, obs_xy, obs_kp), new_obs):
                            acc.append(part)
    with timed(seconds, "pnp"):
        _rotation_bridge(res, Kr, options, sfm.min_inliers, counts, fits)
    return dataclasses.replace(res, obs_frame=np.concatenate(obs_f), obs_point=np.concatenate(obs_p),
                               obs_xy=np.concatenate(obs_xy), obs_kp=np.concatenate(obs_kp))


def _turn_agrees(res: SfmResult, j: int, T: np.ndarray, K: np.ndarray, options: KeyframeOptions,
                 min_matches: int, fits: Optional[_PairFits] = None) -> bool:
    """Whether pose ``T`` of frame ``j`` turns it from its nearest registered neighbour
    (within ``rotation_reach``) by what their own matches fit, within ``max_turn_error_deg``
    (True where no neighbour has ``2 * min_matches`` matches to test it with). PnP against
    a repeated texture on the far wall can explain its matches with a camera turned
    half-way round; the neighbour's matches show the true turn. ``fits``: the matches
    and rotation fits already made (:class:`_PairFits`), None: made here."""
    fits = _PairFits(res, K, options.ratio) if fits is None else fits
    f = len(res.registered)
    for d in range(1, options.rotation_reach + 1):
        for n in (j - d, j + d):
            if not (0 <= n < f and res.registered[n]) or res.keypoints[n].size == 0:
                continue
            if len(fits.matches(n, j)) < 2 * min_matches:
                continue
            R_fit, _ = fits.rotation(n, j)
            R_model = T[:3, :3].T @ res.cam_to_world[n][:3, :3]  # rays of n -> rays of j
            return rotation_angle_deg(R_model @ R_fit.T) <= options.max_turn_error_deg
    return True


def _two_view_pose(res: SfmResult, j: int, found: Dict[int, np.ndarray], kp2pt: Dict[int, np.ndarray],
                   K: np.ndarray, options: KeyframeOptions, min_inliers: int):
    """Frame ``j``'s pose from its essential matrix with an adjacent registered frame ``n``
    (within ``rotation_reach``; ``found[n]``: their matches, rows ``(kp of j, kp of n)``):
    the rotation and the direction of the step from the matches, the step's length from
    the model points ``n`` sees that ``j`` matched (each gives it by one linear equation;
    their median, refitted on those that reproject within ``reprojection_px``). Where the
    matches show parallax (``two_view_parallax_px``) and at least ``two_view_points``
    points, half of them, agree. Returns ``(T, rows (a, point, n, b))`` or None."""
    Kinv = np.linalg.inv(K)
    for n in sorted((k for k in found if 0 < abs(k - j) <= options.rotation_reach), key=lambda k: abs(k - j)):
        m = found[n]
        if len(m) < 2 * min_inliers:
            continue
        xj = res.keypoints[j][m[:, 0]].astype(np.float64)
        xn = res.keypoints[n][m[:, 1]].astype(np.float64)
        _, resid = fit_rotation(K, xn, xj)
        if np.median(resid) < options.two_view_parallax_px:
            continue  # (nearly) a pure turn: no step direction
        E, mask = cv2.findEssentialMat(xn, xj, K, cv2.RANSAC, 0.999, 1.0)
        if E is None or E.shape != (3, 3) or mask is None or int(mask.sum()) < min_inliers:
            continue
        good, R, t, mask = cv2.recoverPose(E, xn, xj, K, mask=mask.copy())
        if good < min_inliers:
            continue
        t = t.ravel()
        pid = kp2pt[n][m[:, 1]]
        sel = np.flatnonzero((mask.ravel() > 0) & (pid >= 0))
        if len(sel) < options.two_view_points:
            continue
        T_cn = np.linalg.inv(res.cam_to_world[n])
        Xn = res.points[pid[sel]] @ T_cn[:3, :3].T + T_cn[:3, 3]  # points in camera n
        u = np.c_[xj[sel], np.ones(len(sel))] @ Kinv.T
        a, b = np.cross(u, Xn @ R.T), np.cross(u, np.broadcast_to(t, u.shape))  # a + s b = 0
        bb = (b * b).sum(1)
        ok = bb > 1e-12
        if ok.sum() < options.two_view_points:
            continue
        scale = float(np.median(-(a[ok] * b[ok]).sum(1) / bb[ok]))
        for _ in range(2):
            if not scale > 0:
                break
            Xj = Xn @ R.T + scale * t
            z = Xj[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = (Xj @ K.T)[:, :2] / z[:, None]
            inl = (z > 1e-9) & (np.linalg.norm(uv - xj[sel], axis=1) < options.reprojection_px)
            if inl.sum() < options.two_view_points or inl.mean() < 0.5:
                scale = 0.0
                break
            scale = float(-(a[inl] * b[inl]).sum() / (b[inl] * b[inl]).sum())
        if not scale > 0:
            continue
        ep = np.flatnonzero(mask.ravel() > 0)
        R, t = _refine_two_view(K, R, scale * t, xn[ep], xj[ep], Xn[inl], xj[sel[inl]])
        Xj = Xn @ R.T + t
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (Xj @ K.T)[:, :2] / Xj[:, 2:3]
        inl = (Xj[:, 2] > 1e-9) & (np.linalg.norm(uv - xj[sel], axis=1) < options.reprojection_px)
        if inl.sum() < options.two_view_points:
            continue
        T_jn = np.eye(4)  # camera n -> camera j
        T_jn[:3, :3], T_jn[:3, 3] = R, t
        T = res.cam_to_world[n] @ np.linalg.inv(T_jn)
        rows = np.c_[m[sel[inl], 0], pid[sel[inl]], np.full(int(inl.sum()), n), m[sel[inl], 1]].astype(np.int64)
        return T, rows
    return None


def _refine_two_view(K: np.ndarray, R: np.ndarray, t: np.ndarray, xn: np.ndarray, xj: np.ndarray,
                     Xn: np.ndarray, xj_pts: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``x_j = R x_n + t`` refined by least squares (SciPy, soft-L1) over the Sampson
    distances of the epipolar inliers ``xn <-> xj`` and the reprojections of the model
    points ``Xn`` (camera ``n`` coordinates) at ``xj_pts``, all in pixels."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    Kinv = np.linalg.inv(K)
    hn = np.c_[xn, np.ones(len(xn))]
    hj = np.c_[xj, np.ones(len(xj))]

    def residuals(p):
        Rp = Rotation.from_rotvec(p[:3]).as_matrix()
        tp = p[3:]
        tx = np.array([[0, -tp[2], tp[1]], [tp[2], 0, -tp[0]], [-tp[1], tp[0], 0]])
        F = Kinv.T @ tx @ Rp @ Kinv
        Fx, Ftx = hn @ F.T, hj @ F
        num = (hj * Fx).sum(1)
        den = np.sqrt(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2) + 1e-12
        Xj = Xn @ Rp.T + tp
        z = np.maximum(Xj[:, 2], 1e-6)
        uv = np.c_[K[0, 0] * Xj[:, 0] / z + K[0, 2], K[1, 1] * Xj[:, 1] / z + K[1, 2]]
        return np.r_[num / den, (uv - xj_pts).ravel()]

    p0 = np.r_[Rotation.from_matrix(R).as_rotvec(), t]
    scales = np.r_[np.full(3, 1e-2), np.full(3, 0.1 * max(float(np.linalg.norm(t)), 1e-3))]
    sol = least_squares(residuals, p0, loss="soft_l1", f_scale=1.0, x_scale=scales, max_nfev=50)
    return Rotation.from_rotvec(sol.x[:3]).as_matrix(), sol.x[3:]


def _triangulate_new(res: SfmResult, kp2pt: Dict[int, np.ndarray], j: int, k: int, m: np.ndarray,
                     K: np.ndarray, images: np.ndarray, options: KeyframeOptions):
    """New points from the matches ``m`` (rows ``(kp of j, kp of k)``) of two registered
    frames where neither keypoint has a point yet; kept when both rays see it in front,
    both reprojections are within ``reprojection_px`` and the rays meet at
    ``min_triangulation_deg`` or more. Appends to ``res.points`` / ``colors`` /
    ``point_error``, updates ``kp2pt`` and returns the new observations
    ``(frames, points, xy, keypoints)``."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64))
    free = (kp2pt[j][m[:, 0]] < 0) & (kp2pt[k][m[:, 1]] < 0)
    m = m[free]
    if len(m) < 8:
        return empty
    xa, xb = res.keypoints[j][m[:, 0]].astype(np.float64), res.keypoints[k][m[:, 1]].astype(np.float64)
    Ta, Tb = res.cam_to_world[j], res.cam_to_world[k]

    def projection(T):
        Rw = T[:3, :3].T
        return K @ np.hstack([Rw, (-Rw @ T[:3, 3])[:, None]])

    Pa, Pb = projection(Ta), projection(Tb)
    X = cv2.triangulatePoints(Pa, Pb, xa.T, xb.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (X[:3] / X[3]).T
    ok = np.isfinite(X).all(axis=1)
    errs = []
    for P, x in ((Pa, xa), (Pb, xb)):
        h = np.c_[X, np.ones(len(X))] @ P.T
        z = h[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(h[:, :2] / z[:, None] - x, axis=1)
        ok &= (z > 1e-9) & (e < options.reprojection_px)
        errs.append(e)
    ra, rb = X - Ta[:3, 3], X - Tb[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = (ra * rb).sum(1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1))
    ok &= cos < np.cos(np.radians(options.min_triangulation_deg))
    if ok.sum() < 8:
        return empty
    m, X, xa, xb = m[ok], X[ok], xa[ok], xb[ok]
    err = 0.5 * (errs[0][ok] + errs[1][ok])
    first = len(res.points)
    ids = np.arange(first, first + len(X))
    px = np.clip(np.rint(xa).astype(int), 0, [images.shape[2] - 1, images.shape[1] - 1])
    cols = images[j][px[:, 1], px[:, 0]].astype(np.float64) / 255.0
    res.points = np.concatenate([res.points.reshape(-1, 3), X])
    res.colors = np.concatenate([res.colors.reshape(-1, 3), cols])
    res.point_error = np.concatenate([res.point_error, err])
    kp2pt[j][m[:, 0]] = ids
    kp2pt[k][m[:, 1]] = ids
    n = len(ids)
    return (np.r_[np.full(n, j, np.int64), np.full(n, k, np.int64)], np.r_[ids, ids],
            np.r_[xa, xb], np.r_[m[:, 0], m[:, 1]].astype(np.int64))


def _every_frame(images: np.ndarray, K: np.ndarray, sfm: SfmOptions, counts: Dict[str, int],
                 seconds: Optional[Dict[str, float]], fallback: bool = True):
    """SfM on every frame (``fallback``: after the keyframe path failed)."""
    res = run_sfm(images, K, sfm, seconds)
    counts.update(keyframes=int(res.registered.sum()), pnp=0, rotation=0, fallback=int(fallback))
    return res, counts


def _rotation_pose(res: SfmResult, j: int, K: np.ndarray, options: KeyframeOptions,
                   min_matches: int, fits: Optional[_PairFits] = None) -> Optional[np.ndarray]:
    """Frame ``j``'s pose from the nearest registered frame within ``rotation_reach`` whose
    matches with it fit a pure rotation (:func:`.motion.is_pure_rotation` with the
    settings of :class:`KeyframeOptions`), or None. ``fits`` as :func:`_turn_agrees`."""
    fits = _PairFits(res, K, options.ratio) if fits is None else fits
    f = len(res.registered)
    if res.keypoints[j] is None or len(res.keypoints[j]) == 0:
        return None
    for d in range(1, options.rotation_reach + 1):
        for n in (j - d, j + d):
            if not (0 <= n < f and res.registered[n]) or res.keypoints[n].size == 0:
                continue
            if len(fits.matches(n, j)) < min_matches:
                continue
            R, resid = fits.rotation(n, j)
            if not is_pure_rotation(resid, options.rotation_inlier_px, options.rotation_share, options.rotation_px,
                                    options.rotation_p90_px):
                continue
            T = res.cam_to_world[n].copy()
            T[:3, :3] = T[:3, :3] @ R.T  # R maps rays of n to rays of j
            return T
    return None


def _rotation_bridge(res: SfmResult, K: np.ndarray, options: KeyframeOptions, min_matches: int,
                     counts: Dict[str, int], fits: Optional[_PairFits] = None) -> None:
    """Rotation-only poses for unregistered frames next to registered ones (in place);
    ``fits`` as :func:`_turn_agrees`."""
    fits = _PairFits(res, K, options.ratio) if fits is None else fits
    changed = True
    while changed:
        changed = False
        for j in np.flatnonzero(~res.registered):
            T = _rotation_pose(res, int(j), K, options, min_matches, fits)
            if T is not None:
                res.registered[j], res.cam_to_world[j] = True, T
                counts["rotation"] += 1
                changed = True
