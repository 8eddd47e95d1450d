"""Incremental structure from motion over one room batch, with COLMAP (``pycolmap``).

Why COLMAP and not OpenCV: OpenCV has the pieces (SIFT, RANSAC essential matrix, PnP)
but no incremental mapper, track building or bundle adjustment; writing those again
would be a second, less tested COLMAP. ``pycolmap`` ships CPU wheels on PyPI and runs
the whole chain (SIFT extraction, exhaustive or sequential matching with geometric
verification, incremental registration, triangulation, local and global bundle
adjustment with Ceres) without any downloaded weights.

The batch is written as PNG files into a temporary folder (COLMAP's reader imports
them, with one shared camera); nothing else touches the disk and the folder is
removed afterwards.

Import order: ``cv2`` is imported before ``pycolmap``. With the wheels of both
installed together, importing ``pycolmap`` first makes OpenCV's PNG encoder abort the
process (a zlib symbol clash); the other order is safe.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import tempfile
import time
from typing import Dict, Iterator, Optional, Tuple

import cv2  # noqa: F401  (must come before pycolmap, see the module docstring)
import numpy as np
import pycolmap

__all__ = ["SfmOptions", "SfmResult", "camera_matrix", "epipolar_support", "run_sfm", "timed"]


@dataclasses.dataclass(frozen=True)
class SfmOptions:
    """Settings of one structure-from-motion call."""

    max_features: Optional[int] = None
    """SIFT features per image; None: 1024 up to ``small_side`` pixels on the long side,
    else 2048."""
    first_octave: Optional[int] = None
    """SIFT's first octave; None: 0 (the input resolution) up to ``small_side`` pixels on
    the long side, else -1 (COLMAP's default: the image doubled first). Measured: octave 0
    extracts and matches about 5x faster on 320 x 240 renders with the same registration,
    while on the real 640 x 480 frames of the benchmark octave 0 gave a wrong 3-frame model
    (8-23 degree rotation errors) where octave -1 with 2048 features stays within 1 degree."""
    small_side: int = 400
    exhaustive_max: int = 24
    """Exhaustive matching up to this many frames, sequential matching above (a room
    batch is an ordered walk: beyond a few dozen frames, exhaustive pairs cost more
    than they add)."""
    sequential_overlap: int = 10
    """Neighbours matched per frame by sequential matching."""
    min_inliers: int = 15
    """Geometric-verification inliers for a pair, and 2D-3D inliers to register a frame."""
    init_min_tri_angle: float = 16.0
    """Triangulation angle (degrees) the initial pair must reach in the first trial."""
    refine_focal: bool = True
    """Refine the focal length(s) in bundle adjustment."""
    equalize: bool = False
    """Contrast-limited histogram equalisation before SIFT (helps dim indoor frames)."""
    trials: int = 3
    """Incremental-mapping runs at most (new seed, half the initial triangulation angle
    each); the model with most registered frames, then best support, wins."""
    good_support: float = 0.95
    """Stop trying once every frame is registered and this share of matches is explained."""
    ba_global_iterations: int = 30
    """Ceres iterations of each global bundle adjustment (COLMAP: 50)."""
    ba_local_iterations: int = 15
    """Ceres iterations of each local bundle adjustment (COLMAP: 25)."""
    num_threads: int = 1
    seed: int = 0


@dataclasses.dataclass
class SfmResult:
    """What COLMAP recovered for one batch of ``F`` frames (numpy, float64)."""

    registered: np.ndarray
    """``(F,)`` bool: the frame has a pose."""
    cam_to_world: np.ndarray
    """``(F, 4, 4)`` camera-to-model poses (OpenCV axes); NaN where not registered."""
    K: np.ndarray
    """``(3, 3)`` intrinsics after bundle adjustment (shared by all frames)."""
    points: np.ndarray
    """``(P, 3)`` triangulated points in the model frame."""
    colors: np.ndarray
    """``(P, 3)`` RGB in ``[0, 1]``."""
    point_error: np.ndarray
    """``(P,)`` mean reprojection error in pixels."""
    obs_frame: np.ndarray
    """``(O,)`` batch index of each observation of a triangulated point."""
    obs_point: np.ndarray
    """``(O,)`` row of ``points`` observed."""
    obs_xy: np.ndarray
    """``(O, 2)`` pixel of the observation."""
    matches: Dict[Tuple[int, int], Tuple[np.ndarray, np.ndarray]]
    """Verified matches ``(a, b) -> (xy_a (n, 2), xy_b (n, 2))`` between batch frames."""
    reason: str = ""
    """Empty when a model was built, else why not."""
    support: float = 0.0
    """:func:`epipolar_support` of the model (0 without one)."""
    obs_kp: Optional[np.ndarray] = None
    """``(O,)`` keypoint index of each observation in its frame's ``keypoints``."""
    keypoints: Optional[list] = None
    """Per batch frame: ``(n, 2)`` SIFT keypoints (OpenCV pixel centres)."""
    descriptors: Optional[list] = None
    """Per batch frame: ``(n, 128)`` float32 SIFT descriptors."""


def camera_matrix(width: int, height: int, intrinsics: Optional[np.ndarray] = None,
                  fov_deg: Optional[float] = None) -> np.ndarray:
    """``K`` from given intrinsics ``(3, 3)`` or ``(fx, fy, cx, cy)``, else a horizontal FOV.

    With neither, a 60-degree horizontal field of view (COLMAP's own default guess
    for an unknown camera is similar: focal 1.2 x the longest side, about 45 degrees).
    """
    if intrinsics is not None:
        k = np.asarray(intrinsics, np.float64)
        if k.shape == (4,):
            k = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1.0]])
        if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(f"intrinsics: expected a (3, 3) pinhole matrix or (fx, fy, cx, cy), "
                             f"got {np.asarray(intrinsics).tolist()}")
        return k
    fov = 60.0 if fov_deg is None else float(fov_deg)
    if not 1.0 <= fov <= 179.0:
        raise ValueError(f"fov_deg: {fov} outside [1, 179] degrees")
    f = 0.5 * width / np.tan(np.radians(fov) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def _camera_spec(K: np.ndarray) -> Tuple[str, str]:
    """COLMAP model and parameter string: one focal when fx and fy agree within 1 %.

    COLMAP puts pixel centres at half-integers, OpenCV at integers: ``c + 0.5``.
    """
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))
    if abs(fx - fy) <= 0.01 * max(fx, fy):
        return "SIMPLE_PINHOLE", f"{(fx + fy) / 2!r},{cx!r},{cy!r}"
    return "PINHOLE", f"{fx!r},{fy!r},{cx!r},{cy!r}"


def _prepare(image: np.ndarray, equalize: bool) -> np.ndarray:
    """uint8 RGB -> uint8 BGR for the PNG writer, equalised per channel of lightness."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not equalize:
        return bgr
    lab = cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB)
    clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))
    lab[..., 0] = clahe.apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)


def _read_matches(db_path: pathlib.Path, index: Dict[int, int]):
    """Verified matches of every pair in the database, as pixel arrays."""
    db = pycolmap.Database.open(str(db_path))
    try:
        kps = {iid: db.read_keypoints(iid)[:, :2].astype(np.float64) - 0.5 for iid in index}
        ids, geoms = db.read_two_view_geometries()
        out = {}
        for pair_id, g in zip(ids, geoms):
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            m = np.asarray(g.inlier_matches)
            if m.size == 0 or i1 not in index or i2 not in index:
                continue
            a, b = index[i1], index[i2]
            xa, xb = kps[i1][m[:, 0]], kps[i2][m[:, 1]]
            out[(a, b) if a < b else (b, a)] = (xa, xb) if a < b else (xb, xa)
        return out
    finally:
        db.close()


def _read_features(db_path: pathlib.Path, index: Dict[int, int], f: int):
    """Keypoints and descriptors of every batch frame, in batch order."""
    db = pycolmap.Database.open(str(db_path))
    try:
        kps, descs = [np.zeros((0, 2))] * f, [np.zeros((0, 128), np.float32)] * f
        for iid, k in index.items():
            kps[k] = db.read_keypoints(iid)[:, :2].astype(np.float64) - 0.5
            d = db.read_descriptors(iid)
            arr = np.asarray(getattr(d, "data", d), np.float32)
            descs[k] = arr.reshape(len(kps[k]), -1) if len(kps[k]) else np.zeros((0, 128), np.float32)
        return kps, descs
    finally:
        db.close()


@contextlib.contextmanager
def timed(seconds: Optional[Dict[str, float]], name: str) -> Iterator[None]:
    """Add the wall seconds of the block to ``seconds[name]`` (nothing when None)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        _lap(seconds, name, t0)


def _lap(seconds: Optional[Dict[str, float]], name: str, t0: float) -> float:
    """Add the wall seconds since ``t0`` to ``seconds[name]``; returns now."""
    now = time.perf_counter()
    if seconds is not None:
        seconds[name] = seconds.get(name, 0.0) + now - t0
    return now


def run_sfm(images: np.ndarray, K: np.ndarray, options: SfmOptions = SfmOptions(),
            seconds: Optional[Dict[str, float]] = None) -> SfmResult:
    """Reconstruct ``(F, H, W, 3)`` uint8 RGB frames with a shared pinhole camera ``K``.

    ``seconds`` (optional) accumulates wall time per step: ``features`` (PNG writing and
    SIFT), ``matching`` (with geometric verification) and ``mapping`` (incremental
    registration, triangulation and bundle adjustment).

    COLMAP's log is kept to errors during the call (its bundle adjustments warn about
    every rank-deficient step of a small model, which says nothing to a user).
    """
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 2)
    try:
        return _run_sfm(images, K, options, seconds)
    finally:
        pycolmap.logging.minloglevel = level


def _run_sfm(images: np.ndarray, K: np.ndarray, options: SfmOptions,
             seconds: Optional[Dict[str, float]] = None) -> SfmResult:
    f, h, w, _ = images.shape
    model, params = _camera_spec(K)
    with tempfile.TemporaryDirectory(prefix="lexisg-sfm-") as tmp:
        root = pathlib.Path(tmp)
        img_dir = root / "images"
        img_dir.mkdir()
        names = [f"{k:05d}.png" for k in range(f)]
        t0 = time.perf_counter()
        for name, im in zip(names, images):
            cv2.imwrite(str(img_dir / name), _prepare(im, options.equalize))
        db_path = root / "database.db"
        reader = pycolmap.ImageReaderOptions(camera_model=model, camera_params=params)
        extract = pycolmap.FeatureExtractionOptions()
        extract.num_threads = options.num_threads
        small = max(h, w) <= options.small_side
        extract.sift.max_num_features = options.max_features or (1024 if small else 2048)
        extract.sift.first_octave = options.first_octave if options.first_octave is not None else (0 if small else -1)
        cpu = pycolmap.Device.cpu
        pycolmap.set_random_seed(options.seed)
        pycolmap.extract_features(db_path, img_dir, image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extract, device=cpu)
        t0 = _lap(seconds, "features", t0)
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = options.num_threads
        verify = pycolmap.TwoViewGeometryOptions()
        verify.min_num_inliers = options.min_inliers
        verify.ransac.random_seed = options.seed
        if f <= options.exhaustive_max:
            pycolmap.match_exhaustive(db_path, matching_options=matching,
                                      verification_options=verify, device=cpu)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = options.sequential_overlap
            pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing,
                                      verification_options=verify, device=cpu)
        db = pycolmap.Database.open(str(db_path))
        index = {im.image_id: names.index(im.name) for im in db.read_all_images()}
        db.close()
        matches = _read_matches(db_path, index)
        keypoints, descriptors = _read_features(db_path, index, f)
        _lap(seconds, "matching", t0)
        best: Optional[SfmResult] = None
        for trial in range(max(1, options.trials)):
            with timed(seconds, "mapping"):
                recs = pycolmap.incremental_mapping(db_path, img_dir, root / f"sparse{trial}",
                                                    options=_mapper_options(options, trial))
            res = _collect(recs, images, K, index, matches)
            res.keypoints, res.descriptors = keypoints, descriptors
            res.support = epipolar_support(res)
            if best is None or (res.registered.sum(), res.support) > (best.registered.sum(), best.support):
                best = res
            if best.registered.all() and best.support >= options.good_support:
                break
    assert best is not None
    return best


def _mapper_options(options: SfmOptions, trial: int) -> "pycolmap.IncrementalPipelineOptions":
    seed = options.seed + trial
    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.num_threads = options.num_threads
    mapper.random_seed = seed
    mapper.multiple_models = False
    mapper.min_model_size = 2
    mapper.min_num_matches = options.min_inliers
    mapper.extract_colors = False
    mapper.ba_refine_focal_length = options.refine_focal
    mapper.ba_refine_principal_point = False
    mapper.ba_refine_extra_params = False
    mapper.ba_global_max_num_iterations = options.ba_global_iterations
    mapper.ba_local_max_num_iterations = options.ba_local_iterations
    # Each further trial halves the initial pair's triangulation angle (small rooms
    # walked forward rarely have a 16-degree pair; COLMAP's own relaxing stops early).
    mapper.mapper.init_min_tri_angle = options.init_min_tri_angle / 2 ** trial
    mapper.mapper.abs_pose_min_num_inliers = options.min_inliers
    mapper.mapper.abs_pose_refine_focal_length = options.refine_focal
    mapper.mapper.abs_pose_refine_extra_params = False
    mapper.mapper.random_seed = seed
    mapper.triangulation.random_seed = seed
    return mapper


def epipolar_support(res: SfmResult, threshold_px: float = 2.0) -> float:
    """Share of all verified matches between registered frames that the model explains.

    A match is explained when its Sampson distance to the epipolar geometry of the
    two recovered poses is below ``threshold_px``. A wrong model (for example a
    flipped initial pair that bundle adjustment still made self-consistent) leaves
    many pairs' matches unexplained, while its own reprojection error stays small.
    0 when no pair of registered frames has matches.
    """
    Kinv = np.linalg.inv(res.K)
    ok = total = 0
    for (a, b), (xa, xb) in res.matches.items():
        if not (res.registered[a] and res.registered[b]):
            continue
        T = np.linalg.inv(res.cam_to_world[b]) @ res.cam_to_world[a]  # camera a -> camera b
        t = T[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        F = Kinv.T @ tx @ T[:3, :3] @ Kinv
        ha = np.c_[xa, np.ones(len(xa))]
        hb = np.c_[xb, np.ones(len(xb))]
        fa, fb = ha @ F.T, hb @ F
        num = np.sum(hb * fa, 1) ** 2
        den = fa[:, 0] ** 2 + fa[:, 1] ** 2 + fb[:, 0] ** 2 + fb[:, 1] ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            ok += int(np.sum(num / den < threshold_px ** 2))
        total += len(xa)
    return ok / total if total else 0.0


def _collect(recs, images: np.ndarray, K: np.ndarray, index: Dict[int, int], matches) -> SfmResult:
    f = images.shape[0]
    reg = np.zeros(f, bool)
    poses = np.full((f, 4, 4), np.nan)
    empty = dict(points=np.zeros((0, 3)), colors=np.zeros((0, 3)), point_error=np.zeros(0),
                 obs_frame=np.zeros(0, np.int64), obs_point=np.zeros(0, np.int64),
                 obs_xy=np.zeros((0, 2)), obs_kp=np.zeros(0, np.int64))
    if not recs:
        return SfmResult(reg, poses, K.copy(), matches=matches,
                         reason="no initial image pair with enough matches and parallax", **empty)
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    cam = next(iter(rec.cameras.values()))
    K_ref = np.asarray(cam.calibration_matrix(), np.float64)
    K_ref[:2, 2] -= 0.5  # back to OpenCV pixel centres
    for iid in rec.reg_image_ids():
        k = index[iid]
        cw = np.asarray(rec.images[iid].cam_from_world().matrix(), np.float64)
        T = np.eye(4)
        T[:3, :3] = cw[:3, :3].T
        T[:3, 3] = -cw[:3, :3].T @ cw[:3, 3]
        reg[k], poses[k] = True, T
    pids = sorted(rec.points3D)
    row = {pid: n for n, pid in enumerate(pids)}
    pts = np.array([rec.points3D[p].xyz for p in pids]).reshape(-1, 3)
    err = np.array([rec.points3D[p].error for p in pids], np.float64)
    of, op, oxy, okp = [], [], [], []
    for p in pids:
        for el in rec.points3D[p].track.elements:
            of.append(index[el.image_id])
            op.append(row[p])
            okp.append(el.point2D_idx)
            oxy.append(rec.images[el.image_id].points2D[el.point2D_idx].xy - 0.5)
    of_a, op_a = np.asarray(of, np.int64), np.asarray(op, np.int64)
    oxy_a = np.asarray(oxy, np.float64).reshape(-1, 2)
    cols = np.zeros((len(pids), 3))
    if len(pids):
        # Colour of each point from the original (not equalised) pixels it was seen at.
        px = np.clip(np.rint(oxy_a).astype(int), 0, [images.shape[2] - 1, images.shape[1] - 1])
        rgb = images[of_a, px[:, 1], px[:, 0]].astype(np.float64) / 255.0
        counts = np.bincount(op_a, minlength=len(pids))[:, None]
        cols = np.stack([np.bincount(op_a, rgb[:, c], len(pids)) for c in range(3)], 1) / counts
    return SfmResult(reg, poses, K_ref, pts, cols, err, of_a, op_a, oxy_a, matches,
                     obs_kp=np.asarray(okp, np.int64))
