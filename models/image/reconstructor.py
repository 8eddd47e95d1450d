"""Image-only reconstructor: a room batch of pixels -> :class:`RoomReconstruction`.

Classical multi-view geometry, nothing downloaded: SIFT, matching, incremental
registration and bundle adjustment with COLMAP (:mod:`.sfm`, which says why COLMAP),
then per-frame depth from the triangulated points, densified by plane-sweep stereo
(:mod:`.densify`). Every room comes out in its own frame (the first registered
camera) at its own arbitrary scale, normalised so that the median depth of the
triangulated points is 1; the mapper's Sim(3) room graph fixes the rest.

Outcomes (``ImageReconstructor.last_report`` / the second value of
:func:`reconstruct_room`):

* ``"ok"``: at least ``min_registered`` frames (and ``min_registered_share`` of the
  batch) registered. Frames that did not register keep NaN poses, zero depth and
  zero confidence: they are marked, never invented (a consumer tests
  ``isfinite(poses)``; :func:`registered_frames`).
* ``"still"`` / ``"rotation"``: no parallax (:mod:`.motion`). Poses are the recovered
  rotations with zero translation, depth is unknown (zero, zero confidence), there are
  no points, and the report carries a warning. Finite: the batch stays one room.
  A one-frame batch (``"single"``) is handled the same way.
* ``"failed"``: too few frames registered. Following the protocol's failure channel
  the result is non-finite (all poses NaN); the report's ``reason`` says why, and
  with ``on_failure="raise"`` a :class:`ImageFrontendError` carries that reason
  instead.

The room frame is the camera of the batch's first frame when it registered (the
protocol's rule); when frame 0 did not register its pose is NaN and the room frame is
the camera of the first frame that did.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Optional, Tuple

import jax
import numpy as np
from jax import numpy as jnp

from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import PairEstimate, RoomReconstruction, check_frame_ids, check_images
from lexisg_jax.sim3 import Sim3

from .consistency import ConsistencyOptions, consistent_part, frame_matches
from .densify import SweepOptions
from .keyframes import KeyframeOptions, consecutive_matches, register_remaining, run_keyframe_sfm, uses_keyframes
from .motion import check_rotation_only
from .pairs import DepthCache, PairOptions, estimate_pairs, estimate_turns
from .sfm import SfmOptions, SfmResult, camera_matrix

__all__ = [
    "ImageFrontendConfig",
    "ImageFrontendError",
    "ImageFrontendWarning",
    "ImageReconstructor",
    "RoomReport",
    "reconstruct_room",
    "registered_frames",
]


class ImageFrontendError(LexisgError):
    """A room batch the image front-end could not reconstruct (message = reason)."""


class ImageFrontendWarning(UserWarning):
    """A room batch reconstructed with a caveat (degenerate motion, unregistered frames)."""


@dataclasses.dataclass(frozen=True)
class ImageFrontendConfig:
    """Settings of the image-only front-end."""

    intrinsics: Optional[Tuple[float, ...]] = None
    """``(fx, fy, cx, cy)`` in input pixels, when the dataset gives them."""
    fov_deg: float = 60.0
    """Horizontal field of view used when ``intrinsics`` is None."""
    refine_intrinsics: Optional[bool] = None
    """Refine the focal length in bundle adjustment; None: only when guessed from the FOV."""
    min_registered: int = 3
    """Fewest registered frames for a room (smaller batches need all frames)."""
    min_registered_share: float = 0.3
    """Smallest share of the batch that must register (a batch across a doorway often
    registers as one part: keeping it beats failing the room)."""
    depth_max_side: int = 160
    """The plane sweep runs at most this many pixels on the long side; its depth is
    brought back to the input resolution (nearest pixel), where the triangulated
    pixels keep their own depth. Depth maps and intrinsics are at the input resolution."""
    densify: bool = True
    """Fill depth by plane-sweep stereo (else only the sparse triangulated pixels)."""
    sweep: SweepOptions = SweepOptions()
    """Plane-sweep settings (planes, neighbour views, window)."""
    densify_max_frames: Optional[int] = 4
    """Densify at most this many frames of a batch (None: all): the first and last
    ``densify_ends`` (the frames transition edges and room-scale ratios read) and the
    rest evenly spaced. The others keep their triangulated depth only (confidence 0
    elsewhere). The plane sweep is the front-end's costliest step on a CPU."""
    densify_ends: int = 1
    dense_points: bool = True
    """Add the densified pixels of the densified frames (at the plane sweep's
    resolution, confidence at least ``sweep.min_confidence``) to the room cloud, beside
    the triangulated points: a room cloud of triangulated points alone holds a few
    hundred points, far too few to cover the room's surfaces."""
    on_failure: str = "nan"
    """``"nan"``: return a non-finite result (protocol); ``"raise"``: raise the reason."""
    sfm: SfmOptions = SfmOptions()
    keyframes: KeyframeOptions = KeyframeOptions()
    """COLMAP on every ``keyframes.step``-th frame, the others by PnP (:mod:`.keyframes`)."""
    consistency: ConsistencyOptions = ConsistencyOptions()
    """Keep the part of the model that consecutive frames' own matches support
    (:mod:`.consistency`)."""


@dataclasses.dataclass
class RoomReport:
    """How one batch went."""

    status: str
    """``"ok"``, ``"still"``, ``"rotation"``, ``"single"`` or ``"failed"``."""
    reason: str
    registered: np.ndarray
    """``(F,)`` bool."""
    support: float = 0.0
    """Share of verified matches the model explains (:func:`.sfm.epipolar_support`)."""
    warnings: Tuple[str, ...] = ()
    K: Optional[np.ndarray] = None
    """``(3, 3)`` intrinsics at the input resolution after bundle adjustment."""
    counts: Optional[dict] = None
    """How frames registered (:func:`.keyframes.run_keyframe_sfm`)."""
    seconds: Optional[dict] = None
    """Wall seconds per step: ``sfm`` (all of structure from motion), and its parts
    ``features``, ``matching``, ``mapping``, ``pnp``; then ``densify``."""


def registered_frames(recon: RoomReconstruction) -> np.ndarray:
    """``(F,)`` bool: frames with a finite pose."""
    return np.isfinite(np.asarray(recon.poses.wxyz_xyz_logs)).all(axis=-1)


def _output_size(h: int, w: int, max_side: int) -> Tuple[int, int, int]:
    step = max(1, int(np.ceil(max(h, w) / max_side)))
    return h // step, w // step, step


def _scaled_K(K: np.ndarray, step: int) -> np.ndarray:
    out = K.copy()
    out[:2, :2] /= step
    out[:2, 2] = (K[:2, 2] + 0.5) / step - 0.5  # pixel centres stay pixel centres
    return out


def _sim3(T: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` rigid matrices (NaN allowed) -> ``(N, 8)`` Sim3 parameters."""
    ok = np.isfinite(T).all(axis=(1, 2))
    out = np.full((T.shape[0], 8), np.nan)
    if ok.any():
        out[ok] = np.asarray(Sim3.from_matrix(jnp.asarray(T[ok])).wxyz_xyz_logs, np.float64)
    return out


def _sparse_depth(res: SfmResult, T_wc: np.ndarray, shape: Tuple[int, int], step: int):
    """Per-frame z-depth at the observed pixels (output resolution), 0 elsewhere."""
    f = T_wc.shape[0]
    depth = np.zeros((f,) + shape)
    if res.obs_frame.size == 0:
        return depth
    T_cw = np.linalg.inv(np.where(np.isfinite(T_wc), T_wc, np.eye(4)))
    p = res.points[res.obs_point]
    R, t = T_cw[res.obs_frame, :3, :3], T_cw[res.obs_frame, :3, 3]
    z = np.einsum("nij,nj->ni", R, p)[:, 2] + t[:, 2]
    uv = np.rint((res.obs_xy + 0.5) / step - 0.5).astype(int)
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < shape[1]) & (uv[:, 1] < shape[0])
    depth[res.obs_frame[ok], uv[ok, 1], uv[ok, 0]] = z[ok]
    return depth


def _result(frame_ids, poses, depth, K, conf, points, colors, pframe, pconf, dtype):
    f = depth.shape[0]
    params = _sim3(poses)
    if np.isfinite(params[0]).all():
        params[0] = [1.0, 0, 0, 0, 0, 0, 0, 0]
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return RoomReconstruction(
        frame_ids=frame_ids,
        poses=Sim3(wxyz_xyz_logs=cast(params)),
        depth=cast(depth),
        intrinsics=cast(np.broadcast_to(K, (f, 3, 3))),
        confidence=cast(conf),
        points=cast(points.reshape(-1, 3)),
        point_colors=cast(colors.reshape(-1, 3)),
        point_frame=jnp.asarray(pframe, jnp.int32),
        point_confidence=cast(pconf),
    )


def _to_uint8(images: jax.Array) -> np.ndarray:
    arr = np.asarray(images)
    if arr.dtype == np.uint8:
        return arr
    return np.rint(np.clip(arr, 0, 1) * 255).astype(np.uint8)


def reconstruct_room(images: jax.Array, frame_ids: jax.Array,
                     config: ImageFrontendConfig = ImageFrontendConfig()
                     ) -> Tuple[RoomReconstruction, RoomReport]:
    """Reconstruct one room batch; see the module docstring for the outcomes."""
    if config.on_failure not in ("nan", "raise"):
        raise LexisgError(f"ImageFrontendConfig.on_failure: {config.on_failure!r}, expected 'nan' or 'raise'")
    floats = check_images(images)
    ids = check_frame_ids(frame_ids, floats.shape[0])
    dtype = floats.dtype
    rgb = _to_uint8(images)
    f, h, w, _ = rgb.shape
    K = camera_matrix(w, h, config.intrinsics, config.fov_deg)
    refine = config.intrinsics is None if config.refine_intrinsics is None else config.refine_intrinsics
    oh, ow, step = _output_size(h, w, config.depth_max_side)
    zeros = np.zeros((f, h, w))
    none3 = np.zeros((0, 3))

    def rotation_only(rots: np.ndarray, status: str, message: str):
        T = np.tile(np.eye(4), (f, 1, 1))
        T[:, :3, :3] = rots
        T[np.isnan(rots).any(axis=(1, 2))] = np.nan
        reg = np.isfinite(T).all(axis=(1, 2))
        recon = _result(ids, T, zeros, K, zeros, none3, none3,
                        np.zeros(0, np.int32), np.zeros(0), dtype)
        warnings.warn(message, ImageFrontendWarning, stacklevel=3)
        return recon, RoomReport(status, "", reg, warnings=(message,), K=K)

    def degenerate(motion):
        what = "camera standing still" if motion.kind == "still" else "pure rotation"
        return rotation_only(motion.rotations, motion.kind,
                             f"{what} over {f} frames (parallax {motion.parallax_px:.2f} px): "
                             "rotations only, no depth; the batch stays one room")

    if f == 1:
        return rotation_only(np.eye(3)[None], "single", "one frame: pose is the room frame, depth unknown")
    t0 = time.perf_counter()
    seconds: dict = {}
    sfm_options = dataclasses.replace(config.sfm, refine_focal=refine)
    consecutive = None
    if uses_keyframes(f, config.keyframes):
        # Degenerate motion first, from consecutive frames: SfM on keyframes of a camera
        # that only turns can still build a (wrong) model with invented translation.
        consecutive = consecutive_matches(rgb, sfm_options, seconds=seconds)
        motion = check_rotation_only(consecutive, K, f, min_matches=config.sfm.min_inliers)
        if motion.degenerate:
            return degenerate(motion)
    res, counts = run_keyframe_sfm(rgb, K, sfm_options, config.keyframes, seconds, consecutive)
    cut_notes: list = []
    if config.consistency.enabled and res.registered.sum() >= 2:
        links = frame_matches(rgb, res.registered, sfm_options, config.keyframes.ratio, consecutive)
        res, cuts = consistent_part(res, links, res.K, config.consistency)
        if cuts and res.keypoints is not None:
            # The frames the cut dropped, registered again against the part kept (PnP
            # against its points, or a checked pure rotation), then checked once more.
            res = register_remaining(res, rgb, sfm_options, config.keyframes, counts, seconds,
                                     rotation_first=True)
            links = frame_matches(rgb, res.registered, sfm_options, config.keyframes.ratio,
                                  {**links, **(consecutive or {})})
            res, more = consistent_part(res, links, res.K, config.consistency)
            cuts = cuts + more
        cut_notes = [f"model cut: {note}" for note in cuts]
        for note in cut_notes:
            warnings.warn(note, ImageFrontendWarning, stacklevel=2)
    seconds["sfm"] = time.perf_counter() - t0
    nreg = int(res.registered.sum())
    need = min(f, max(config.min_registered, int(np.ceil(config.min_registered_share * f))))
    motion = check_rotation_only(res.matches, K, f, min_matches=config.sfm.min_inliers)
    if motion.degenerate:
        return degenerate(motion)
    if nreg < need:
        reason = (f"too few registered frames: {nreg} of {f} (need {need})"
                  + (f"; {res.reason}" if res.reason else "")
                  + "".join(f"; {note}" for note in cut_notes))
        if config.on_failure == "raise":
            raise ImageFrontendError(reason)
        nan = np.full((f, 4, 4), np.nan)
        recon = _result(ids, nan, zeros, K, zeros, none3, none3,
                        np.zeros(0, np.int32), np.zeros(0), dtype)
        return recon, RoomReport("failed", reason, res.registered, res.support, counts=counts, seconds=seconds)
    # Room frame: first registered camera; scale: median point depth 1.
    anchor = int(np.argmax(res.registered))
    T = np.linalg.inv(res.cam_to_world[anchor]) @ res.cam_to_world
    pts = res.points @ np.linalg.inv(res.cam_to_world[anchor])[:3, :3].T + np.linalg.inv(
        res.cam_to_world[anchor])[:3, 3]
    room = dataclasses.replace(res, points=pts)
    sparse = _sparse_depth(room, T, (h, w), 1)
    scale = float(np.median(sparse[sparse > 0])) if (sparse > 0).any() else 1.0
    T[:, :3, 3] /= scale
    pts, sparse = pts / scale, sparse / scale
    room = dataclasses.replace(room, points=pts)
    depth, conf = sparse, (sparse > 0).astype(np.float64)
    t0 = time.perf_counter()
    if config.densify:
        from .densify import densify_depth

        small = np.stack([_resize(im, ow, oh) for im in rgb]) if step > 1 else rgb
        sparse_small = _sparse_depth(room, T, (oh, ow), step) if step > 1 else sparse
        d_s, c_s = densify_depth(small, T, _scaled_K(res.K, step), sparse_small, config.sweep,
                                 _densify_targets(f, config.densify_max_frames, config.densify_ends,
                                                  res.registered))
        d_s_small, c_s_small = d_s, c_s
        if step > 1:
            d_s = np.stack([_resize(d, w, h, nearest=True) for d in d_s])
            c_s = np.stack([_resize(c, w, h, nearest=True) for c in c_s])
        depth = np.where(sparse > 0, sparse, d_s)
        conf = np.where(sparse > 0, 1.0, np.minimum(c_s, 0.99))
    seconds["densify"] = time.perf_counter() - t0
    # Points: the triangulated ones, owned by their first observing frame.
    pframe = np.full(len(pts), f, np.int64)
    np.minimum.at(pframe, res.obs_point, res.obs_frame)
    pframe = np.where(pframe >= f, 0, pframe)
    pconf = 1.0 / (1.0 + res.point_error)
    colors = res.colors
    if config.densify and config.dense_points:
        dp, dc, dfr, dconf = _dense_points(small, T, _scaled_K(res.K, step), d_s_small, c_s_small, sparse_small)
        pts, colors = np.concatenate([pts, dp]), np.concatenate([colors.reshape(-1, 3), dc])
        pframe, pconf = np.concatenate([pframe, dfr]), np.concatenate([pconf, dconf])
    notes = list(cut_notes)
    if nreg < f:
        missing = np.flatnonzero(~res.registered).tolist()
        notes.append(f"{f - nreg} of {f} frames did not register (batch indices {missing})")
        warnings.warn(notes[-1], ImageFrontendWarning, stacklevel=2)
    recon = _result(ids, T, depth, res.K, conf, pts, colors, pframe, pconf, dtype)
    return recon, RoomReport("ok", "", res.registered, res.support, tuple(notes), res.K, counts, seconds)


def _dense_points(images: np.ndarray, T_wc: np.ndarray, K: np.ndarray, depth: np.ndarray, conf: np.ndarray,
                  sparse: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Room-frame points, colours in ``[0, 1]``, owning frame and confidence of the
    densified pixels (depth > 0 and no triangulated depth) of ``(F, H, W)`` depth maps
    at the resolution of ``images`` and ``K``; registered frames only."""
    h, w = depth.shape[1:]
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    out = ([], [], [], [])
    for k in range(depth.shape[0]):
        ok = (depth[k] > 0) & (sparse[k] <= 0) & np.isfinite(depth[k])
        if not ok.any() or not np.isfinite(T_wc[k]).all():
            continue
        pc = rays[ok] * depth[k][ok][:, None]
        out[0].append(pc @ T_wc[k, :3, :3].T + T_wc[k, :3, 3])
        out[1].append(images[k][ok].reshape(-1, 3) / 255.0)
        out[2].append(np.full(int(ok.sum()), k, np.int64))
        out[3].append(conf[k][ok])
    if not out[0]:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0)
    return tuple(np.concatenate(x) for x in out)  # type: ignore[return-value]


def _densify_targets(f: int, max_frames: Optional[int], ends: int,
                     registered: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
    """``(F,)`` bool of the frames to densify (None: all): the first and last ``ends``
    *registered* frames (the ones transition pairs and room-scale ratios read: a batch
    end that did not register has no pose to densify, and its registered neighbour takes
    its place in the pairs) and the rest evenly spaced among the registered frames."""
    reg = np.ones(f, bool) if registered is None else np.asarray(registered, bool)
    idx = np.flatnonzero(reg)
    if max_frames is None or idx.size <= max_frames:
        return None if registered is None or reg.all() else reg.copy()
    out = np.zeros(f, bool)
    e = min(ends, max_frames // 2)
    out[idx[:e]] = out[idx[idx.size - e:]] = True
    rest = max_frames - 2 * e
    if rest > 0:
        out[idx[np.linspace(e, idx.size - e - 1, rest).round().astype(int)]] = True
    return out


def _resize(image: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    import cv2

    mode = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(np.ascontiguousarray(image), (width, height), interpolation=mode)


class ImageReconstructor:
    """The :class:`~lexisg_jax.protocols.Reconstructor` of the image front-end.

    ``last_report`` holds the :class:`RoomReport` of the latest ``reconstruct`` call and
    ``last_pair_reasons`` why each pair of the latest ``relative_pose`` call was invalid
    (empty strings for valid pairs). ``relative_pose`` takes its scale from the depth of
    frames this object reconstructed (kept in ``depth_cache``; see :mod:`.pairs`).
    """

    def __init__(self, config: ImageFrontendConfig = ImageFrontendConfig(),
                 pair_options: PairOptions = PairOptions()) -> None:
        self.config = config
        self.pair_options = pair_options
        self.depth_cache = DepthCache()
        self.last_report: Optional[RoomReport] = None
        self.last_pair_reasons: Tuple[str, ...] = ()

    def reconstruct(self, images: jax.Array, frame_ids: jax.Array) -> RoomReconstruction:
        recon, report = reconstruct_room(images, frame_ids, self.config)
        self.last_report = report
        if report.status in ("ok", "still", "rotation"):  # a turning room's depth is unknown (zero)
            rgb = _to_uint8(images)
            depth, conf = np.asarray(recon.depth), np.asarray(recon.confidence)
            K = np.asarray(recon.intrinsics)
            for k in np.flatnonzero(report.registered):
                self.depth_cache.put(rgb[k], depth[k], conf[k], K[k], report.K)
        return recon

    def relative_pose(self, images_p: jax.Array, images_q: jax.Array) -> PairEstimate:
        est, self.last_pair_reasons = estimate_pairs(images_p, images_q, self.depth_cache,
                                                     self.pair_options)
        return est

    def relative_rotation(self, images_p: jax.Array, images_q: jax.Array) -> PairEstimate:
        """:class:`~lexisg_jax.protocols.TurnEstimator`: the turn of each pair from its
        matches alone (no room depth needed), with the camera of the first frame's room
        when this object reconstructed it, else the configured intrinsics or field of view."""
        imgs = _to_uint8(images_p)
        h, w = imgs.shape[1:3]
        known = self.depth_cache.get(imgs[0]) if len(imgs) else None
        K = known[3] if known is not None else camera_matrix(w, h, self.config.intrinsics, self.config.fov_deg)
        est, self.last_pair_reasons = estimate_turns(images_p, images_q, K, self.pair_options)
        return est
