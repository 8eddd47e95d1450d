"""Two-view relative Sim(3) between frames of adjacent rooms (transition edges, eq. 2).

For each pair ``(p, q)``: SIFT (COLMAP's, in memory), mutual nearest-neighbour
matching with Lowe's ratio test (OpenCV), an essential matrix by RANSAC and its pose
(OpenCV ``findEssentialMat`` / ``recoverPose``), and triangulation of the inliers at
unit baseline. Two-view geometry fixes rotation and translation direction only;
the length of the translation and the ratio of the two rooms' units come from the
rooms' own depth maps (depth ratios): ``alpha = median(depth_p / z_p)`` and
``beta = median(depth_q / z_q)`` over the inliers where the rooms have depth, then
``T_pq = [(alpha / beta) R | alpha t]`` maps q-camera points in q's room units to
p-camera points in p's room units (the protocol's convention).

A pair whose matches fit a pure rotation about the camera centre (a camera turning on
the spot, where the essential matrix is undefined) gets that rotation and zero
translation, its unit ratio from the ratio of the two rooms' ranges along the matched
rays, or 1 where a room has no depth (a room that only turned: its scale is free).

The depth maps are those the same :class:`~.reconstructor.ImageReconstructor`
produced for these exact images (looked up by a digest of the pixels). A pair is
invalid (``valid = False``, NaN) when it has too few inliers (too little overlap), too
little parallax to fix a translation, or a frame whose room depth is unknown.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections import OrderedDict
from functools import lru_cache
from typing import Optional, Tuple

import cv2
import jax
import numpy as np
import pycolmap
from jax import numpy as jnp

from lexisg_jax.protocols import PairEstimate, check_images
from lexisg_jax.sim3 import Sim3

from .motion import fit_rotation, is_pure_rotation

__all__ = ["DepthCache", "PairOptions", "estimate_pair", "estimate_pairs", "estimate_turn", "estimate_turns",
           "image_digest", "match_descriptors", "sift_features"]


@dataclasses.dataclass(frozen=True)
class PairOptions:
    min_inliers: int = 30
    """Fewest essential-matrix inliers (with depth in both rooms) for a valid pair."""
    min_parallax_deg: float = 1.0
    """Median triangulation angle below which the translation is not observable."""
    ratio: float = 0.8
    max_features: Optional[int] = None
    first_octave: Optional[int] = None
    """None: by image size, as :class:`.sfm.SfmOptions` chooses."""
    small_side: int = 400
    rotation_px: float = 1.0
    """A pair is a pure rotation when the median residual of its rotation-only model over
    the matches within ``rotation_inlier_px`` is at most this (pixels) ..."""
    rotation_inlier_px: float = 2.0
    rotation_share: float = 0.7
    """... and at least this share of the matches lies within ``rotation_inlier_px``."""
    planar_share: float = 0.8
    planar_turn_weight: float = 0.2
    """A turn from the essential matrix where one homography explains this share of the
    matches (within 2 px) gets this weight (:func:`estimate_turn`)."""


def image_digest(image: np.ndarray) -> str:
    """A key for one uint8 image (its shape and pixels)."""
    arr = np.ascontiguousarray(image)
    return hashlib.blake2b(arr.tobytes() + str(arr.shape).encode(), digest_size=16).hexdigest()


class DepthCache:
    """Depth maps of recently reconstructed frames.

    digest -> (depth, confidence, K of the depth map, K of the image), oldest dropped
    first.
    """

    def __init__(self, capacity: int = 256) -> None:
        self.capacity = capacity
        self._items: "OrderedDict[str, Tuple[np.ndarray, ...]]" = OrderedDict()

    def put(self, image: np.ndarray, depth: np.ndarray, confidence: np.ndarray,
            K_depth: np.ndarray, K_image: np.ndarray) -> None:
        key = image_digest(image)
        self._items[key] = (np.asarray(depth, np.float32), np.asarray(confidence, np.float32),
                            np.asarray(K_depth, np.float64), np.asarray(K_image, np.float64))
        self._items.move_to_end(key)
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)

    def get(self, image: np.ndarray) -> Optional[Tuple[np.ndarray, ...]]:
        return self._items.get(image_digest(image))


_FEATURES: "OrderedDict[Tuple[str, int, int], Tuple[np.ndarray, np.ndarray]]" = OrderedDict()


def sift_features(grey: np.ndarray, max_features: int, first_octave: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Keypoints and descriptors of one grey image (the last 64 images' are kept: a
    transition edge pairs each boundary frame with several frames of the other room)."""
    key = (image_digest(grey), int(max_features), int(first_octave))
    if key in _FEATURES:
        _FEATURES.move_to_end(key)
        return _FEATURES[key]
    out = _extract(grey, max_features, first_octave)
    _FEATURES[key] = out
    while len(_FEATURES) > 64:
        _FEATURES.popitem(last=False)
    return out


@lru_cache(maxsize=8)
def _extractor(max_features: int, first_octave: int):
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = 1
    opts.sift.max_num_features = max_features
    opts.sift.first_octave = first_octave
    return pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)


def _extract(grey: np.ndarray, max_features: int, first_octave: int) -> Tuple[np.ndarray, np.ndarray]:
    extractor = _extractor(int(max_features), int(first_octave))
    kp, desc = extractor.extract_from_uint8_array(np.ascontiguousarray(grey))
    xy = np.asarray(pycolmap.keypoints_to_matrix(kp), np.float64).reshape(-1, 4)[:, :2] - 0.5
    arr = np.asarray(desc.data, np.float32)
    return xy, (arr.reshape(len(xy), -1) if len(xy) else np.zeros((0, 128), np.float32))


def match_descriptors(da: np.ndarray, db: np.ndarray, ratio: float) -> np.ndarray:
    """Mutual nearest neighbours (L2) that pass Lowe's ratio test: rows ``(index in da,
    index in db)``. One matrix product gives all squared distances (the same matches
    as OpenCV's brute-force ``knnMatch`` both ways, about 2.5x faster at 450 x 450)."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), int)
    da, db = np.asarray(da, np.float32), np.asarray(db, np.float32)
    d2 = (da * da).sum(1)[:, None] + (db * db).sum(1)[None, :] - 2.0 * (da @ db.T)
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(len(da))
    two = np.argpartition(d2, 1, axis=1)[:, :2]
    a, b = d2[rows, two[:, 0]], d2[rows, two[:, 1]]
    best = np.where(a <= b, two[:, 0], two[:, 1])
    ok = (np.sqrt(np.minimum(a, b)) < ratio * np.sqrt(np.maximum(a, b))) & (np.argmin(d2, axis=0)[best] == rows)
    return np.c_[rows[ok], best[ok]].astype(int)


def _sample(entry: Tuple[np.ndarray, ...], xy: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Room depth at image pixels ``xy`` and whether it was triangulated (not densified).

    A triangulated pixel within one depth-map pixel is preferred (the pair's SIFT
    keypoints mostly are the room's); else the nearest pixel's densified depth.
    0 where unknown or outside.
    """
    depth, conf, K_depth, K_img = entry
    ray = (xy - K_img[:2, 2]) / np.diag(K_img)[:2]
    uv = np.rint(ray * np.diag(K_depth)[:2] + K_depth[:2, 2]).astype(int)
    h, w = depth.shape
    out = np.zeros(len(xy))
    best = np.full(len(xy), -1.0)
    for du in (0, -1, 1):
        for dv in (0, -1, 1):
            u, v = uv[:, 0] + du, uv[:, 1] + dv
            ok = (u >= 0) & (v >= 0) & (u < w) & (v < h)
            c = np.full(len(xy), -1.0)
            c[ok] = conf[v[ok], u[ok]]
            d = np.zeros(len(xy))
            d[ok] = depth[v[ok], u[ok]]
            near = (du == 0) & (dv == 0)
            take = (d > 0) & np.isfinite(d) & ((c >= 1.0) & (best < 1.0) | (near & (best < 0)))
            out[take], best[take] = d[take], c[take]
    tri = best >= 1.0
    return out, tri


def _depth_scale(z_room: np.ndarray, tri: np.ndarray, z_pair: np.ndarray) -> Optional[float]:
    """Median room-units per pair-unit, from triangulated pixels when there are 8."""
    use = tri if tri.sum() >= 8 else z_room > 0
    return float(np.median(z_room[use] / z_pair[use])) if use.any() else None


def _turn_only(resid: np.ndarray, options: PairOptions) -> bool:
    """The pure-rotation test of :func:`.motion.is_pure_rotation` with the pair settings
    (``rotation_inlier_px``, ``rotation_share``, ``rotation_px``; at least ``min_inliers``
    inliers; no percentile test)."""
    return is_pure_rotation(resid, options.rotation_inlier_px, options.rotation_share, options.rotation_px,
                            min_inliers=options.min_inliers)


def _rotation_pair(a: np.ndarray, b: np.ndarray, dp, dq, K: np.ndarray, options: PairOptions):
    """``(T_pq, inliers, "")`` when the matches are a pure rotation about the camera
    centre (no parallax: the essential matrix is undefined there, the pose is not), else
    None. The unit ratio is the median ratio of the two rooms' ranges along the matched
    rays (a rotation keeps the range of every point); 1 where neither room has depth
    there (a room that only turned has no depth, and its scale is free)."""
    R, resid = fit_rotation(K, a, b)  # rays of p -> rays of q
    if not _turn_only(resid, options):
        return None
    inl = resid < options.rotation_inlier_px
    (zp, _), (zq, _) = _sample(dp, a[inl]), _sample(dq, b[inl])
    Kinv = np.linalg.inv(K)
    ra = np.linalg.norm(np.c_[a[inl], np.ones(inl.sum())] @ Kinv.T, axis=1)
    rb = np.linalg.norm(np.c_[b[inl], np.ones(inl.sum())] @ Kinv.T, axis=1)
    both = (zp > 0) & (zq > 0)
    ratio = float(np.median(zp[both] * ra[both] / (zq[both] * rb[both]))) if both.sum() >= 8 else 1.0
    T = np.eye(4)
    T[:3, :3] = ratio * R.T
    return T, float(inl.sum()), ""


def _pair_matches(img_p: np.ndarray, img_q: np.ndarray, options: PairOptions
                  ) -> Tuple[np.ndarray, np.ndarray, str]:
    """Matched SIFT keypoints ``(xy_p, xy_q)`` (float64) of two uint8 RGB frames and ``""``,
    or empty arrays and the reason (fewer than ``options.min_inliers`` matches)."""
    gp, gq = (cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) for i in (img_p, img_q))
    small = max(gp.shape) <= options.small_side
    feats = options.max_features or (1024 if small else 2048)
    octave = options.first_octave if options.first_octave is not None else (0 if small else -1)
    xp, desc_p = sift_features(gp, feats, octave)
    xq, desc_q = sift_features(gq, feats, octave)
    m = match_descriptors(desc_p, desc_q, options.ratio)
    if len(m) < options.min_inliers:
        return np.zeros((0, 2)), np.zeros((0, 2)), f"too little overlap: {len(m)} matches"
    return xp[m[:, 0]].astype(np.float64), xq[m[:, 1]].astype(np.float64), ""


def estimate_pair(img_p: np.ndarray, img_q: np.ndarray, cache: DepthCache,
                  options: PairOptions = PairOptions()) -> Tuple[np.ndarray, float, str]:
    """``(T_pq 4x4, inlier count, "")`` or ``(NaN, 0, reason)`` for uint8 RGB images."""
    nan = np.full((4, 4), np.nan)
    dp, dq = cache.get(img_p), cache.get(img_q)
    if dp is None or dq is None:
        return nan, 0.0, "room depth unknown for a frame of the pair (not reconstructed here)"
    K = dp[3]  # the camera is shared; p's room refined it
    a, b, why = _pair_matches(img_p, img_q, options)
    if why:
        return nan, 0.0, why
    rot = _rotation_pair(a, b, dp, dq, K, options)
    if rot is not None:
        return rot
    E, mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999, threshold=1.5)
    if E is None or E.shape != (3, 3):
        return nan, 0.0, "no essential matrix"
    n_in, R, t, mask = cv2.recoverPose(E, a, b, K, mask=mask.copy())
    inl = mask.ravel() > 0
    if n_in < options.min_inliers:
        return nan, 0.0, f"too little overlap: {n_in} inliers"
    P1 = K @ np.eye(3, 4)
    P2 = K @ np.c_[R, t]
    Xh = cv2.triangulatePoints(P1, P2, a[inl].T, b[inl].T)
    Xp = (Xh[:3] / Xh[3]).T  # camera p, unit baseline
    Xq = Xp @ R.T + t.ravel()
    cq = -R.T @ t.ravel()
    cos = np.sum(Xp * (Xp - cq), 1) / (np.linalg.norm(Xp, axis=1) * np.linalg.norm(Xp - cq, axis=1))
    if np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))) < options.min_parallax_deg:
        return nan, 0.0, "too little parallax to fix the translation"
    (zp, tp), (zq, tq) = _sample(dp, a[inl]), _sample(dq, b[inl])
    good = (zp > 0) & (zq > 0) & (Xp[:, 2] > 0) & (Xq[:, 2] > 0)
    if good.sum() < options.min_inliers:
        return nan, 0.0, f"too few inliers with room depth: {int(good.sum())}"
    alpha = _depth_scale(zp[good], tp[good], Xp[good, 2])
    beta = _depth_scale(zq[good], tq[good], Xq[good, 2])
    assert alpha is not None and beta is not None
    T = np.eye(4)
    T[:3, :3] = (alpha / beta) * R.T
    T[:3, 3] = alpha * (-R.T @ t.ravel())
    return T, float(good.sum()), ""


def estimate_turn(img_p: np.ndarray, img_q: np.ndarray, K: np.ndarray,
                  options: PairOptions = PairOptions()) -> Tuple[Optional[np.ndarray], float, str]:
    """Rotation ``R_pq`` (camera ``q`` in camera ``p``'s frame) of two uint8 RGB frames
    that needs no room depth, its weight in ``(0, 1]`` and ``""``; or ``(None, 0, reason)``.

    The pure-rotation fit where it explains the matches (:func:`.motion.is_pure_rotation`
    with the pair settings; weight 1), else the rotation of their essential matrix
    (RANSAC, cheirality), which a step of the camera does not bias (weight 1), except
    where one homography explains most matches (a wall filling the view): a plane seen
    from two places is a degenerate configuration of the essential matrix, whose rotation
    is then often 10-25 degrees off (on the rendered walkthroughs), so it gets weight
    ``options.planar_turn_weight``."""
    a, b, why = _pair_matches(img_p, img_q, options)
    if why:
        return None, 0.0, why
    R, resid = fit_rotation(K, a, b)  # rays of p -> rays of q
    if _turn_only(resid, options):
        return R.T, 1.0, ""
    E, mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.9999, threshold=1.0)
    if E is None or E.shape != (3, 3):
        return None, 0.0, "no essential matrix"
    n_in, R, _, _ = cv2.recoverPose(E, a, b, K, mask=mask.copy())
    if n_in < options.min_inliers:
        return None, 0.0, f"too little overlap: {n_in} inliers"
    _, hmask = cv2.findHomography(a, b, cv2.RANSAC, 2.0)
    planar = hmask is not None and hmask.mean() >= options.planar_share
    return R.T, (options.planar_turn_weight if planar else 1.0), ""

def _to_uint8(images: jax.Array) -> np.ndarray:
    arr = np.asarray(images)
    return arr if arr.dtype == np.uint8 else np.rint(np.clip(arr, 0, 1) * 255).astype(np.uint8)


def estimate_pairs(images_p: jax.Array, images_q: jax.Array, cache: DepthCache,
                   options: PairOptions = PairOptions()) -> Tuple[PairEstimate, Tuple[str, ...]]:
    """A :class:`PairEstimate` for ``M`` pairs and the reason of each invalid pair."""
    fp, fq = check_images(images_p, "images_p"), check_images(images_q, "images_q")
    if fp.shape[0] != fq.shape[0]:
        from lexisg_jax.errors import field_error

        raise field_error("images_q", None, f"{fq.shape[0]} images for {fp.shape[0]} in images_p")
    up, uq = _to_uint8(images_p), _to_uint8(images_q)
    mats, conf, reasons = [], [], []
    for a, b in zip(up, uq):
        T, c, why = estimate_pair(a, b, cache, options)
        mats.append(T)
        conf.append(c)
        reasons.append(why)
    mats_a = np.stack(mats)
    ok = np.isfinite(mats_a).all(axis=(1, 2))
    params = np.full((len(mats), 8), np.nan)
    if ok.any():
        params[ok] = np.asarray(Sim3.from_matrix(jnp.asarray(mats_a[ok])).wxyz_xyz_logs)
    est = PairEstimate(T_pq=Sim3(wxyz_xyz_logs=jnp.asarray(params, fp.dtype)),
                       confidence=jnp.asarray(conf, fp.dtype), valid=jnp.asarray(ok))
    return est, tuple(reasons)



def estimate_turns(images_p: jax.Array, images_q: jax.Array, K: np.ndarray,
                   options: PairOptions = PairOptions()) -> Tuple[PairEstimate, Tuple[str, ...]]:
    """:func:`estimate_turn` of ``M`` pairs as a :class:`PairEstimate` (rotation only:
    zero translation and log-scale; ``confidence`` the turn's weight) and the reason of
    each invalid pair."""
    fp, fq = check_images(images_p, "images_p"), check_images(images_q, "images_q")
    if fp.shape[0] != fq.shape[0]:
        from lexisg_jax.errors import field_error

        raise field_error("images_q", None, f"{fq.shape[0]} images for {fp.shape[0]} in images_p")
    params = np.full((fp.shape[0], 8), np.nan)
    weight = np.zeros(fp.shape[0])
    reasons = []
    for k, (a, b) in enumerate(zip(_to_uint8(images_p), _to_uint8(images_q))):
        R, weight[k], why = estimate_turn(a, b, K, options)
        reasons.append(why)
        if R is not None:
            params[k] = 0.0
            params[k, :4] = np.asarray(Sim3.from_matrix(jnp.asarray(np.block([[R, np.zeros((3, 1))],
                                                                               [np.zeros((1, 3)), 1.0]]))).wxyz_xyz_logs)[:4]
    ok = np.isfinite(params).all(axis=1)
    est = PairEstimate(T_pq=Sim3(wxyz_xyz_logs=jnp.asarray(params, fp.dtype)),
                       confidence=jnp.asarray(weight, fp.dtype), valid=jnp.asarray(ok))
    return est, tuple(reasons)
