"""A *simulated* front end: feed-forward-model-like outputs derived from ground truth.

Nothing here is a learned model. Each class reads the ground truth of a
:class:`~lexisg_jax.synthetic.groundtruth.GroundTruthSource` (an in-memory
:class:`~lexisg_jax.synthetic.sequence.SyntheticSequence` or an on-disk
:class:`~lexisg_jax.io.dataset.Dataset`) and corrupts it with configurable noise that
mimics the error structure of the models the paper uses (MapAnything for
reconstruction, dino.txt for transition cues, RAM + Grounding DINO + SAM2 for
objects). Every class is named ``Simulated...``, has ``simulated = True`` and a
``describe()`` that says so, so a simulated result is never mistaken for a model's.

The classes implement the protocols of :mod:`lexisg_jax.protocols`:

* :class:`SimulatedReconstructor` (``Reconstructor``): ``reconstruct(images,
  frame_ids)`` and ``relative_pose(images_p, images_q)``;
* :class:`SimulatedCueEncoder` (``CueEncoder``);
* :class:`SimulatedSegmenter` (``ObjectSegmenter``).

Frames are identified by their ids where the protocol passes them; where it passes
only images (``relative_pose``, ``encode_images``) the image is matched to a frame
of the source by the hash of its uint8 pixels (float input is rounded back to
uint8), searching forward from the last frame matched, so a streaming caller costs
one hash per image. Images that are not frames of the source raise
:class:`~lexisg_jax.errors.LexisgError`.

Randomness is a pure function of ``SimulatedNoise.seed`` and the frame ids of a call
(``numpy.random.default_rng``), so the same call gives the same answer.

Noise model and defaults (:class:`SimulatedNoise`)
-------------------------------------------------
Reconstruction of a batch anchored at its first frame ``0``:

* *scale*: one factor ``s = exp(N(0, scale_log_std^2))`` per batch multiplies every
  translation and depth (metric models are off by a few to ~10 % in scale;
  default ``0.1``);
* *pose drift*: frame ``f`` at ground-truth distance ``d_f`` from the anchor gets a
  rotation error ``Exp(w)``, ``w ~ N(0, (rotation_drift * d_f)^2 I)`` (radians from
  degrees per metre; default 0.5 deg/m) and a translation error
  ``N(0, (translation_drift * d_f)^2 I)`` (default 0.01 = 1 cm per metre): errors
  grow with the distance from the anchor, as a batch model's do; the anchor is exact;
* *depth*: multiplicative log-normal noise ``exp(N(0, depth_log_std^2))`` (default
  0.02, ~2 %), and with probability ``depth_outlier_prob`` (default 1 %) a gross
  outlier ``exp(N(0, depth_outlier_log_std^2))`` (default 0.5); the confidence map is
  ``1 + 9 exp(-|e| / (3 depth_log_std))`` in the error ``e`` of the log depth (1..10,
  MapAnything-like range; high where the depth is good), and 0 where there is no
  depth;
* *failure*: with probability ``failure_prob`` (default 0.02, rare like the paper's
  "X" rows) the whole batch fails: every pose but the anchor, the depth, the points
  are NaN (the protocol's way to report a failed call).

Pairs (``relative_pose``): ``T_pq`` metric up to a pair scale
``exp(N(0, pair_scale_log_std^2))`` (0.05), rotation noise ``pair_rotation_std``
(1 deg), translation noise ``pair_translation_std`` (3 cm); a pair fails
(``valid = False``, NaN) with ``pair_failure_prob`` (0.05) or when the cameras are
more than ``pair_max_angle`` (120 deg) apart in viewing direction. The log-scale of
``T_pq`` is 0: two images carry no room scale.

Cues (``encode_images`` / ``encode_text``): ``D = feature_dim`` (128). Every prompt
maps to a *concept* (``"doorway"``, ``"a door"``, ``"doorways"`` -> door;
``"hallway"``, ``"corridor"`` -> corridor; object class names and plurals -> the
class; any other text -> itself), and each concept to a fixed random unit vector
(hash of the concept and the seed). An image's feature is computed from its
pixels: ``image_weight * unit(P s(image)) + cue_weight * v(door) [door detected] +
cue_weight * v(corridor) [corridor detected] + feature_noise * N(0, I / D)``,
normalised, where ``s`` is :func:`image_statistics` (colour and gradient
statistics of a thumbnail) and ``P`` a fixed random projection. The door /
corridor detector fires when the frame's instance render shows at least the
sequence's threshold of door (frame or another room through a door) / corridor
pixels; a cue in view is missed with ``cue_miss_prob`` (0.05), one not in view is
a false alarm with ``cue_false_positive_prob`` (0.03). Nothing here reads the room
id, the heading or the pose: frames look alike when their pixels do, so similar
rooms alias (loop-closure candidates can be wrong and must be verified).

What the simulated front end takes from ground truth: depth, poses and instance
masks to simulate reconstruction, pair poses and segmentation with noise, and the
rendered door / corridor pixel fractions for the cue detector; cue features,
loop-closure candidates and merge verification never see room ids, headings or
poses.

Objects (``segment``): masks are the ground-truth instance masks of the object
instances (not walls, floors, ceilings, door frames) with at least
``seg_min_pixels`` pixels; each object is missed in a frame with ``seg_miss_prob``
(0.1) and gets a wrong label (another object class) with ``seg_label_noise`` (0.1,
fixed per object); features are ``v(label) + seg_feature_noise * N(0, I / D)``
normalised; track ids are the tracker's own numbering (first seen, first numbered),
not the ground-truth instance ids.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from dataclasses import dataclass
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import cv2
import numpy as np
from jax import numpy as jnp
from scipy.spatial.transform import Rotation

from lexisg_jax.errors import LexisgError, field_error
from lexisg_jax.protocols import InstanceMasks, PairEstimate, RoomReconstruction, check_frame_ids
from lexisg_jax.sim3 import Sim3
from lexisg_jax.synthetic.groundtruth import CLASS_NAMES, STRUCTURE_CLASSES, GroundTruthSource

__all__ = [
    "GROUND_TRUTH_USE",
    "SimulatedCueEncoder",
    "SimulatedFrontEnd",
    "SimulatedNoise",
    "SimulatedReconstructor",
    "SimulatedSegmenter",
    "SimulationRecord",
    "make_simulated_frontend",
]

#: What the simulated front end takes from ground truth, in one sentence (for reports).
GROUND_TRUTH_USE = (
    "The simulated front end takes depth, camera poses and instance masks from the ground truth to simulate "
    "reconstruction (with errors driven by each batch's own content), pair poses and segmentation with "
    "model-like noise, and the rendered door/corridor pixel fractions for its door/corridor detector; its image "
    "features come from the pixels, and room ids, headings and poses never enter a cue, loop-closure or merge "
    "decision."
)

_PROBS = (
    "depth_outlier_prob", "failure_prob", "pair_failure_prob", "cue_miss_prob",
    "cue_false_positive_prob", "seg_miss_prob", "seg_label_noise",
)


@dataclass(frozen=True)
class SimulatedNoise:
    """Every noise level of the simulated front end (see the module docstring)."""

    seed: int = 0
    # reconstructor
    scale_log_std: float = 0.1
    rotation_drift: float = 0.5
    """Degrees of rotation error (std per axis) per metre from the anchor."""
    translation_drift: float = 0.01
    """Metres of translation error (std per axis) per metre from the anchor."""
    depth_log_std: float = 0.02
    depth_outlier_prob: float = 0.01
    depth_outlier_log_std: float = 0.5
    failure_prob: float = 0.02
    visit_gap: float = 10.0
    """A gap in a batch's frame ids over this many times its median gap starts a new visit."""
    min_covisibility: float = 0.1
    visit_rotation_std: float = 1.0
    """Degrees (per axis): extra error of a visit registered on shared content."""
    visit_translation_std: float = 0.03
    point_stride: int = 4
    """Room points are taken from every ``point_stride``-th pixel in each direction."""
    # pair model
    pair_scale_log_std: float = 0.05
    pair_rotation_std: float = 1.0
    """Degrees, per axis."""
    pair_translation_std: float = 0.03
    """Metres, per axis."""
    pair_failure_prob: float = 0.05
    pair_max_angle: float = 120.0
    # cue encoder
    feature_dim: int = 128
    image_weight: float = 1.0
    """Weight of the (unit-norm) projected image statistics."""
    cue_weight: float = 0.7
    feature_noise: float = 0.25
    cue_miss_prob: float = 0.05
    cue_false_positive_prob: float = 0.03
    # segmenter
    seg_miss_prob: float = 0.1
    seg_label_noise: float = 0.1
    seg_min_pixels: int = 20
    seg_feature_noise: float = 0.2

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "seed":
                continue
            if not np.isfinite(v) or v < 0:
                raise field_error(f"SimulatedNoise.{f.name}", None, f"{v} must be finite and >= 0")
        for name in _PROBS:
            if getattr(self, name) > 1:
                raise field_error(f"SimulatedNoise.{name}", None, f"{getattr(self, name)} > 1")
        if self.point_stride < 1 or self.feature_dim < 2:
            raise field_error("SimulatedNoise", None, "point_stride >= 1 and feature_dim >= 2 required")

    @staticmethod
    def zero(seed: int = 0, **changes: Any) -> "SimulatedNoise":
        """No noise, no failures, no misses (the ground truth itself), with ``changes``."""
        base = dict(
            scale_log_std=0.0, rotation_drift=0.0, translation_drift=0.0, depth_log_std=0.0,
            depth_outlier_prob=0.0, failure_prob=0.0, pair_scale_log_std=0.0, pair_rotation_std=0.0,
            pair_translation_std=0.0, pair_failure_prob=0.0, visit_rotation_std=0.0, visit_translation_std=0.0,
            min_covisibility=0.0, pair_max_angle=180.0, feature_noise=0.0,
            cue_miss_prob=0.0, cue_false_positive_prob=0.0, seg_miss_prob=0.0, seg_label_noise=0.0,
            seg_feature_noise=0.0,
        )
        base.update(changes)
        return SimulatedNoise(seed=seed, **base)  # type: ignore[arg-type]


def _rng(seed: int, tag: str, ids: Iterable[int]) -> np.random.Generator:
    h = hashlib.sha256(f"{tag}:{','.join(str(int(i)) for i in ids)}".encode()).digest()
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int.from_bytes(h[:8], "little")])


def _params_from_matrices(T: np.ndarray, log_scale: Optional[np.ndarray] = None) -> np.ndarray:
    """(N, 4, 4) rigid matrices -> (N, 8) Sim3 parameters (wxyz, xyz, log s)."""
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # xyzw
    logs = np.zeros((len(T), 1)) if log_scale is None else np.asarray(log_scale).reshape(-1, 1)
    return np.concatenate([q[:, 3:], q[:, :3], T[:, :3, 3], logs], axis=1)


def _image_key(image: np.ndarray) -> bytes:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.rint(np.clip(img.astype(np.float64), 0, 1) * 255).astype(np.uint8)
    return hashlib.blake2b(np.ascontiguousarray(img).tobytes(), digest_size=16).digest()


class _FrameIndex:
    """Finds the source frame an image is, by hashing pixels (forward search)."""

    def __init__(self, source: GroundTruthSource) -> None:
        self.source = source
        self.keys: Dict[bytes, int] = {}
        self.hashed: Dict[int, bytes] = {}
        self.cursor = 0

    def register(self, frame_ids: Sequence[int], images: np.ndarray) -> None:
        for i, img in zip(frame_ids, images):
            key = _image_key(img)
            self.keys.setdefault(key, int(i))
            self.hashed[int(i)] = key

    def lookup(self, image: np.ndarray, field: str) -> int:
        key = _image_key(image)
        if key in self.keys:
            self.cursor = self.keys[key]
            return self.keys[key]
        n = self.source.num_frames
        for step in range(n):
            i = (self.cursor + step) % n
            if i in self.hashed:
                continue
            k = _image_key(self.source.rgb(i))
            self.hashed[i] = k
            self.keys.setdefault(k, i)
            if k == key:
                self.cursor = i
                return i
        raise field_error(field, None, "image is not a frame of the simulated front end's source")


def _images_np(images: Any, field: str) -> np.ndarray:
    """The checks of :func:`lexisg_jax.protocols.check_images`, in numpy (no XLA
    compile per batch shape); returns the images unchanged as a numpy array."""
    if not hasattr(images, "shape"):
        raise field_error(field, None, f"expected an array, got {type(images).__name__}")
    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3 or 0 in arr.shape:
        raise field_error(field, None, f"shape {arr.shape}, expected (F, H, W, 3) with F, H, W >= 1")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.floating):
            raise field_error(field, None, f"dtype {arr.dtype}, expected uint8 or floating point")
        bad = ~np.isfinite(arr) | (arr < 0) | (arr > 1)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise field_error(field, ", ".join(map(str, idx)), f"{arr[idx]} is not a finite value in [0, 1]")
    return arr


def _frame_ids_np(frame_ids: Any, count: int, source: GroundTruthSource) -> np.ndarray:
    ids = np.asarray(check_frame_ids(frame_ids, count))
    bad = ids >= source.num_frames
    if bad.any():
        k = int(np.argmax(bad))
        raise field_error("frame_ids", k, f"{ids[k]} >= number of frames {source.num_frames}")
    return ids.astype(np.int64)


@dataclass(frozen=True)
class SimulationRecord:
    """What the simulation drew for one ``reconstruct`` call (for tests and diagnosis)."""

    frame_ids: np.ndarray
    scale: float
    failed: bool
    rotation_errors: np.ndarray  # (F, 3) rotation vectors (rad) applied
    translation_errors: np.ndarray  # (F, 3) metres, before scaling
    anchor_distances: np.ndarray  # (F,) metres
    depth_log_errors: np.ndarray  # (F, H, W) (0 where no depth)
    outliers: np.ndarray  # (F, H, W) bool


class _SimulatedModel:
    """Shared construction of the simulated models (source, noise, image index)."""

    simulated = True
    name = "simulated"

    def __init__(self, source: GroundTruthSource, noise: SimulatedNoise = SimulatedNoise(),
                 index: Optional[_FrameIndex] = None) -> None:
        self.source = source
        self.noise = noise
        self._index = index or _FrameIndex(source)

    def describe(self) -> Dict[str, Any]:
        """Says what this is: simulated, its name and every noise level."""
        return {"simulated": True, "name": self.name, "ground_truth_use": GROUND_TRUTH_USE,
                "noise": dataclasses.asdict(self.noise)}


class SimulatedReconstructor(_SimulatedModel):
    """Simulated feed-forward reconstruction (``Reconstructor`` protocol)."""

    name = "simulated-reconstructor"

    def reconstruct(self, images: Any, frame_ids: Any) -> RoomReconstruction:
        return self.reconstruct_with_record(images, frame_ids)[0]

    def reconstruct_with_record(self, images: Any, frame_ids: Any) -> Tuple[RoomReconstruction, SimulationRecord]:
        imgs = _images_np(images, "images")
        ids = _frame_ids_np(frame_ids, imgs.shape[0], self.source)
        cam = self.source.camera
        if imgs.shape[1:3] != (cam.height, cam.width):
            raise field_error("images", None, f"size {imgs.shape[2]}x{imgs.shape[1]}, source frames are "
                              f"{cam.width}x{cam.height}")
        self._index.register(ids, imgs)
        nz = self.noise
        rng = _rng(nz.seed, "reconstruct", ids)
        F = len(ids)
        T = np.asarray(self.source.poses_c2w)[ids]
        rel = np.linalg.inv(T[0]) @ T
        rel[0] = np.eye(4)
        dist = np.linalg.norm(rel[:, :3, 3], axis=1)
        scale = float(np.exp(rng.normal(0.0, nz.scale_log_std))) if nz.scale_log_std > 0 else 1.0
        rot_err = rng.normal(size=(F, 3)) * np.radians(nz.rotation_drift) * dist[:, None]
        trans_err = rng.normal(size=(F, 3)) * nz.translation_drift * dist[:, None]
        noisy = rel.copy()
        if nz.rotation_drift > 0:
            noisy[:, :3, :3] = Rotation.from_rotvec(rot_err).as_matrix() @ rel[:, :3, :3]
        noisy[:, :3, 3] = (rel[:, :3, 3] + trans_err) * scale
        noisy[0] = np.eye(4)
        noisy = self._register_visits(ids, rel, noisy, rng)

        depth_gt = np.stack([np.asarray(self.source.depth(int(i)), dtype=np.float64) for i in ids])
        valid = depth_gt > 0
        shape = depth_gt.shape
        log_err = np.zeros(shape)
        outliers = np.zeros(shape, bool)
        if nz.depth_log_std > 0:
            log_err = rng.normal(0.0, nz.depth_log_std, shape)
        if nz.depth_outlier_prob > 0:
            outliers = (rng.random(shape) < nz.depth_outlier_prob) & valid
            log_err = np.where(outliers, rng.normal(0.0, nz.depth_outlier_log_std, shape), log_err)
        log_err = np.where(valid, log_err, 0.0)
        depth = depth_gt * np.exp(log_err) * scale if (nz.depth_log_std > 0 or nz.depth_outlier_prob > 0 or scale != 1.0) else depth_gt.copy()
        if nz.depth_log_std > 0:
            conf = 1.0 + 9.0 * np.exp(-np.abs(log_err) / (3.0 * nz.depth_log_std))
        else:
            conf = np.where(outliers, 1.0, 10.0)
        conf = np.where(valid, conf, 0.0)
        failed = bool(rng.random() < nz.failure_prob) if nz.failure_prob > 0 else False

        # Room points from every stride-th pixel.
        s = nz.point_stride
        rays = cam.pixel_rays()[::s, ::s].reshape(-1, 3)
        pts, cols, pf, pc = [], [], [], []
        for f in range(F):
            d = depth[f, ::s, ::s].reshape(-1)
            keep = d > 0
            pc_cam = rays[keep] * d[keep, None]
            pts.append(pc_cam @ noisy[f, :3, :3].T + noisy[f, :3, 3])
            rgb = imgs[f, ::s, ::s].reshape(-1, 3)[keep]
            cols.append(rgb.astype(np.float64) / 255.0 if imgs.dtype == np.uint8 else rgb.astype(np.float64))
            pf.append(np.full(int(keep.sum()), f, np.int32))
            pc.append(conf[f, ::s, ::s].reshape(-1)[keep])
        points = np.concatenate(pts)
        params = _params_from_matrices(noisy)
        params[0] = [1.0, 0, 0, 0, 0, 0, 0, 0]
        if failed:
            params[1:] = np.nan
            depth = np.full(shape, np.nan)
            conf = np.zeros(shape)
            points = np.full_like(points, np.nan)
        K = np.broadcast_to(cam.K, (F, 3, 3)).copy()
        recon = RoomReconstruction(
            frame_ids=jnp.asarray(ids, dtype=jnp.int32),
            poses=Sim3(wxyz_xyz_logs=jnp.asarray(params)),
            depth=jnp.asarray(depth),
            intrinsics=jnp.asarray(K),
            confidence=jnp.asarray(conf),
            points=jnp.asarray(points),
            point_colors=jnp.asarray(np.concatenate(cols)),
            point_frame=jnp.asarray(np.concatenate(pf)),
            point_confidence=jnp.asarray(np.concatenate(pc)),
        )
        record = SimulationRecord(ids, scale, failed, rot_err, trans_err, dist, log_err, outliers)
        return recon, record

    def _register_visits(self, ids: np.ndarray, rel: np.ndarray, noisy: np.ndarray,
                         rng: np.random.Generator) -> np.ndarray:
        """A batch of several visits (runs of frame ids split at gaps over
        ``visit_gap`` times the median gap) is registered visit by visit from its own
        content: a visit whose surfaces the earlier visits saw (co-visibility, from the
        depth maps, at least ``min_covisibility``) gets a small extra error; one that
        shares too little is placed with a gross error (a yaw of 20-180 deg and a metre
        scale offset), as a model fusing unrelated views would."""
        nz = self.noise
        gaps = np.diff(ids)
        if len(ids) < 3 or nz.visit_gap <= 0:
            return noisy
        cut = np.flatnonzero(gaps > nz.visit_gap * max(float(np.median(gaps)), 1.0)) + 1
        if not len(cut):
            return noisy
        bounds = [0, *cut.tolist(), len(ids)]
        out = noisy.copy()
        for v in range(1, len(bounds) - 1):
            sel = np.arange(bounds[v], bounds[v + 1])
            covis = self.covisibility(ids[:bounds[v]], ids[sel])
            if covis >= nz.min_covisibility:
                ang = rng.normal(size=3) * np.radians(nz.visit_rotation_std)
                off = rng.normal(size=3) * nz.visit_translation_std
            else:
                yaw = float(rng.uniform(np.radians(20), np.pi)) * (1 if rng.random() < 0.5 else -1)
                ang = np.array([0.0, -yaw, 0.0])  # about the anchor camera's vertical (-y)
                off = rng.normal(size=3) * 1.0
            E = np.eye(4)
            E[:3, :3] = Rotation.from_rotvec(ang).as_matrix()
            c = out[sel[0], :3, 3]
            E[:3, 3] = c - E[:3, :3] @ c + off
            out[sel] = E @ out[sel]
        return out

    def covisibility(self, ids_a: Sequence[int], ids_b: Sequence[int], stride: int = 8) -> float:
        """Share of the surface points seen by frames ``ids_b`` (depth maps, every
        ``stride``-th pixel) that some frame of ``ids_a`` sees too: in view, depth
        within 5 %, the same surface (instance id) at that pixel."""
        cam = self.source.camera
        poses = np.asarray(self.source.poses_c2w)
        rays = cam.pixel_rays()[::stride, ::stride].reshape(-1, 3)
        pts, inst = [], []
        for i in ids_b:
            d = np.asarray(self.source.depth(int(i)))[::stride, ::stride].reshape(-1)
            k = d > 0
            pts.append((rays[k] * d[k, None]) @ poses[int(i)][:3, :3].T + poses[int(i)][:3, 3])
            inst.append(np.asarray(self.source.instance(int(i)))[::stride, ::stride].reshape(-1)[k])
        if not pts:
            return 0.0
        P = np.concatenate(pts)
        I = np.concatenate(inst)
        seen = np.zeros(len(P), bool)
        for j in ids_a:
            T = poses[int(j)]
            pc = (P - T[:3, 3]) @ T[:3, :3]
            z = pc[:, 2]
            ok = z > 1e-6
            uv = np.full((len(P), 2), -1.0)
            uv[ok] = cam.project(pc[ok])
            u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            ok &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            dj = np.asarray(self.source.depth(int(j)))
            ij = np.asarray(self.source.instance(int(j)))
            ok[ok] &= (np.abs(dj[v[ok], u[ok]] - z[ok]) <= 0.05 * z[ok]) & (ij[v[ok], u[ok]] == I[ok])
            seen |= ok
        return float(seen.mean()) if len(P) else 0.0

    def relative_pose(self, images_p: Any, images_q: Any) -> PairEstimate:
        ip = _images_np(images_p, "images_p")
        iq = _images_np(images_q, "images_q")
        if ip.shape[0] != iq.shape[0]:
            raise field_error("images_q", None, f"{iq.shape[0]} images for {ip.shape[0]} in images_p")
        p = [self._index.lookup(im, f"images_p[{k}]") for k, im in enumerate(ip)]
        q = [self._index.lookup(im, f"images_q[{k}]") for k, im in enumerate(iq)]
        return self.relative_pose_ids(p, q)

    def relative_pose_ids(self, p_ids: Sequence[int], q_ids: Sequence[int]) -> PairEstimate:
        """``relative_pose`` for frames given by id."""
        nz = self.noise
        P, Q = np.asarray(p_ids, np.int64), np.asarray(q_ids, np.int64)
        poses = np.asarray(self.source.poses_c2w)
        M = len(P)
        out = np.zeros((M, 4, 4))
        valid = np.zeros(M, bool)
        conf = np.zeros(M)
        for m in range(M):
            rng = _rng(nz.seed, "pair", (P[m], Q[m]))
            T = np.linalg.inv(poses[P[m]]) @ poses[Q[m]]
            angle = np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0)))  # optical axes
            s = float(np.exp(rng.normal(0.0, nz.pair_scale_log_std))) if nz.pair_scale_log_std > 0 else 1.0
            w = rng.normal(size=3) * np.radians(nz.pair_rotation_std)
            e = rng.normal(size=3) * nz.pair_translation_std
            fail = rng.random() < nz.pair_failure_prob or angle > nz.pair_max_angle
            N = T.copy()
            if nz.pair_rotation_std > 0:
                N[:3, :3] = Rotation.from_rotvec(w).as_matrix() @ T[:3, :3]
            N[:3, 3] = (T[:3, 3] + e) * s
            out[m] = N
            valid[m] = not fail
            conf[m] = 0.0 if fail else float(np.exp(-angle / 90.0))
        params = _params_from_matrices(out) if M else np.zeros((0, 8))
        params[~valid] = np.nan
        return PairEstimate(
            T_pq=Sim3(wxyz_xyz_logs=jnp.asarray(params)),
            confidence=jnp.asarray(conf),
            valid=jnp.asarray(valid),
        )


# --- cue encoder --------------------------------------------------------------------

_SYNONYMS = {
    "door": ("door", "doors", "doorway", "doorways", "door frame", "door frames", "doorframe", "entrance", "open door"),
    "corridor": ("corridor", "corridors", "hallway", "hallways", "hall", "passage", "passageway"),
    "sofa": ("couch", "couches", "sofas"),
    "shelf": ("shelves", "bookshelf", "bookshelves", "bookcase"),
    "plant": ("potted plant", "plants", "houseplant"),
    "tv": ("television", "monitor", "screen", "tvs"),
    "cabinet": ("cupboard", "wardrobe", "cabinets", "nightstand", "dresser"),
    "table": ("tables", "coffee table", "dining table"),
}
_CONCEPT: Dict[str, str] = {}
for _c, _words in _SYNONYMS.items():
    for _w in _words:
        _CONCEPT[_w] = _c
for _name in CLASS_NAMES:
    _CONCEPT.setdefault(_name, _name)
    _CONCEPT.setdefault(_name.replace("_", " "), _name)
    _CONCEPT.setdefault(_name + "s", _name)


def prompt_concept(prompt: str) -> str:
    """The concept a prompt names (lower case, articles and 'a photo of' removed)."""
    t = re.sub(r"[^a-z ]+", " ", prompt.lower()).strip()
    t = re.sub(r"^(a |an )?(photo|picture|image) of ", "", t)
    t = re.sub(r"^(a|an|the) ", "", t)
    t = re.sub(r"\s+", " ", t).strip()
    return _CONCEPT.get(t, t)


def concept_vector(concept: str, dim: int, seed: int) -> np.ndarray:
    """Fixed random unit vector of a concept (hash of the concept and the seed)."""
    rng = _rng(seed, "concept:" + concept, ())
    v = rng.normal(size=dim)
    return v / np.linalg.norm(v)


#: Length of :func:`image_statistics`.
N_STATISTICS = 36 + 96 + 24 + 8 + 8


def image_statistics(image: np.ndarray) -> np.ndarray:
    """Colour and gradient statistics of one RGB image, ``(172,)``, roughly centred.

    Layout-bound: the mean colour of a 4 x 3 grid (36) and magnitude-weighted
    gradient-orientation histograms (8 bins) of the same grid (96). Global (the
    same from any viewpoint that sees the same surfaces): a hue histogram (12 bins)
    weighted by saturation and one weighted by brightness (12), a brightness
    histogram (8) and a gradient-orientation histogram (8). Computed on a 32 x 24
    thumbnail, so any resolution works; the global part weighs three times the
    layout part, so views of one place from different headings stay alike."""
    img = np.asarray(image)
    img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    th = cv2.resize(img, (32, 24), interpolation=cv2.INTER_AREA)
    cells = th.reshape(3, 8, 4, 8, 3)
    colour = (cells.mean(axis=(1, 3)).reshape(-1) - 0.45) * 2.0
    gray = th @ np.array([0.299, 0.587, 0.114], np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx**2 + gy**2)
    ori = ((np.arctan2(gy, gx) % np.pi) / np.pi * 8).astype(int) % 8
    hist = np.zeros((3, 4, 8), np.float32)
    np.add.at(hist, ((np.arange(24) // 8)[:, None].repeat(32, 1), (np.arange(32) // 8)[None, :].repeat(24, 0), ori), mag)
    glob_ori = hist.sum(axis=(0, 1))
    hist = hist / (hist.sum(axis=2, keepdims=True) + 1e-6) - 1.0 / 8
    glob_ori = glob_ori / (glob_ori.sum() + 1e-6) - 1.0 / 8
    hsv = cv2.cvtColor(np.clip(th, 0, 1), cv2.COLOR_RGB2HSV)
    hbin = (hsv[..., 0].reshape(-1) / 30.0).astype(int) % 12
    hue_s = np.bincount(hbin, weights=hsv[..., 1].reshape(-1), minlength=12).astype(np.float32)
    hue_v = np.bincount(hbin, weights=hsv[..., 2].reshape(-1), minlength=12).astype(np.float32)
    hue_s = hue_s / (hue_s.sum() + 1e-6) - 1.0 / 12
    hue_v = hue_v / (hue_v.sum() + 1e-6) - 1.0 / 12
    val = np.bincount(np.minimum((gray.reshape(-1) * 8).astype(int), 7), minlength=8).astype(np.float32)
    val = val / val.sum() - 1.0 / 8
    layout = np.concatenate([colour, 3.0 * hist.reshape(-1)])
    glob = np.concatenate([hue_s, hue_v, val, glob_ori]) * 8.0
    return np.concatenate([layout / max(float(np.linalg.norm(layout)), 1e-6),
                           3.0 * glob / max(float(np.linalg.norm(glob)), 1e-6)])


class SimulatedCueEncoder(_SimulatedModel):
    """Simulated image/text embedding (``CueEncoder`` protocol).

    Image features come from the pixels: a fixed random projection (seeded by
    ``SimulatedNoise.seed``) of :func:`image_statistics`, plus the door / corridor
    concept vectors when the simulated detector fires, plus noise. The detector
    reads only what the frame's instance render shows (the door and corridor pixel
    fractions), with calibrated misses and false alarms; never the room id, the
    heading or the pose."""

    name = "simulated-cue-encoder"

    def _v(self, concept: str) -> np.ndarray:
        return concept_vector(concept, self.noise.feature_dim, self.noise.seed)

    def _projection(self) -> np.ndarray:
        P = getattr(self, "_P", None)
        if P is None:
            rng = _rng(self.noise.seed, "projection", ())
            P = rng.normal(size=(self.noise.feature_dim, N_STATISTICS)) / np.sqrt(N_STATISTICS)
            self._P = P
        return P

    def encode_text(self, prompts: Sequence[str]) -> Any:
        if isinstance(prompts, str) or len(prompts) == 0:
            raise field_error("prompts", None, "expected a non-empty sequence of strings")
        return jnp.asarray(np.stack([self._v(prompt_concept(str(p))) for p in prompts]))

    def encode_images(self, images: Any) -> Any:
        imgs = _images_np(images, "images")
        ids = [self._index.lookup(im, f"images[{k}]") for k, im in enumerate(imgs)]
        return jnp.asarray(self.encode_frames(ids, imgs))

    def encode_frames(self, frame_ids: Sequence[int], images: Optional[np.ndarray] = None) -> np.ndarray:
        """Features ``(F, D)`` of frames given by id (their images: ``images`` or the source's)."""
        nz = self.noise
        D = nz.feature_dim
        P = self._projection()
        th = self.source.thresholds if hasattr(self.source, "thresholds") else None
        door_t = th.door if th is not None else 0.05
        corr_t = th.corridor if th is not None else 0.3
        out = np.zeros((len(frame_ids), D))
        for k, i in enumerate(frame_ids):
            rng = _rng(nz.seed, "cue", (i,))
            img = images[k] if images is not None else self.source.rgb(int(i))
            g = P @ image_statistics(img)
            f = nz.image_weight * g / max(float(np.linalg.norm(g)), 1e-12)
            info = self.source.frame_info(int(i))  # only the rendered door / corridor fractions are read
            for cue, frac, thr in (("door", info.door_fraction, door_t), ("corridor", info.corridor_fraction, corr_t)):
                u = rng.random()
                present = frac >= thr
                on = (u >= nz.cue_miss_prob) if present else (u < nz.cue_false_positive_prob)
                if on:
                    f = f + nz.cue_weight * self._v(cue)
            f = f + nz.feature_noise * rng.normal(size=D) / np.sqrt(D)
            out[k] = f / np.linalg.norm(f)
        return out


# --- segmenter ----------------------------------------------------------------------

_OBJECT_CLASSES = tuple(c for c in CLASS_NAMES if c not in STRUCTURE_CLASSES)


class SimulatedSegmenter(_SimulatedModel):
    """Simulated open-vocabulary detection + tracking (``ObjectSegmenter`` protocol)."""

    name = "simulated-segmenter"

    def track_id(self, instance_id: int) -> int:
        """The tracker's id of an object: its own numbering (first seen, first
        numbered, from 1), not the ground-truth instance id."""
        table = self.__dict__.setdefault("_tracks", {})
        if int(instance_id) not in table:
            table[int(instance_id)] = len(table) + 1
        return table[int(instance_id)]

    def instance_of(self, track_id: int) -> int:
        """Ground-truth instance of a track id (for tests and evaluation only)."""
        return {v: k for k, v in self.__dict__.get("_tracks", {}).items()}[int(track_id)]

    def label_of(self, instance_id: int) -> str:
        """The (possibly wrong, fixed per object) label this segmenter gives an object."""
        info = self.source.instances[int(instance_id)]
        rng = _rng(self.noise.seed, "label", (instance_id,))
        if rng.random() < self.noise.seg_label_noise:
            others = [c for c in _OBJECT_CLASSES if c != info.label]
            return others[int(rng.integers(len(others)))]
        return info.label

    def segment(self, images: Any, frame_ids: Any) -> InstanceMasks:
        imgs = _images_np(images, "images")
        ids = _frame_ids_np(frame_ids, imgs.shape[0], self.source)
        nz = self.noise
        gt = np.stack([np.asarray(self.source.instance(int(i))) for i in ids])
        if gt.shape[1:] != imgs.shape[1:3]:
            raise field_error("images", None, f"size {imgs.shape[2]}x{imgs.shape[1]} differs from the source's")
        objects = {k for k, v in self.source.instances.items() if v.is_object}
        masks = np.zeros(gt.shape, np.int32)
        rows: List[Tuple[int, int]] = []  # (instance id, first batch frame)
        for f, i in enumerate(ids):
            present, counts = np.unique(gt[f], return_counts=True)
            for inst, cnt in zip(present, counts):
                inst = int(inst)
                if inst == 0 or inst not in objects or cnt < nz.seg_min_pixels:
                    continue
                if _rng(nz.seed, "miss", (inst, i)).random() < nz.seg_miss_prob:
                    continue
                k = next((r for r, (j, _) in enumerate(rows) if j == inst), None)
                if k is None:
                    rows.append((inst, f))
                    k = len(rows) - 1
                masks[f][gt[f] == inst] = k + 1
        D = nz.feature_dim
        labels = tuple(self.label_of(inst) for inst, _ in rows)
        feats = np.zeros((len(rows), D))
        scores = np.zeros(len(rows))
        for k, (inst, _) in enumerate(rows):
            rng = _rng(nz.seed, "segfeat", (inst,))
            v = concept_vector(prompt_concept(labels[k]), D, nz.seed)
            v = v + nz.seg_feature_noise * rng.normal(size=D) / np.sqrt(D)
            feats[k] = v / np.linalg.norm(v)
            scores[k] = float(rng.uniform(0.6, 1.0)) if nz.seg_feature_noise > 0 else 1.0
        return InstanceMasks(
            frame_ids=jnp.asarray(ids, dtype=jnp.int32),
            masks=jnp.asarray(masks),
            features=jnp.asarray(feats),
            track_ids=jnp.asarray(np.array([self.track_id(r[0]) for r in rows], np.int32)),
            first_frame=jnp.asarray(np.array([r[1] for r in rows], np.int32)),
            scores=jnp.asarray(scores),
            labels=labels,
        )


@dataclass(frozen=True)
class SimulatedFrontEnd:
    """The three simulated models over one source (sharing the image index)."""

    reconstructor: SimulatedReconstructor
    cue_encoder: SimulatedCueEncoder
    segmenter: SimulatedSegmenter
    simulated: bool = True


def make_simulated_frontend(source: GroundTruthSource, noise: SimulatedNoise = SimulatedNoise()) -> SimulatedFrontEnd:
    """Simulated reconstructor, cue encoder and segmenter for ``source``."""
    if not isinstance(source, GroundTruthSource):
        raise LexisgError("source: expected a GroundTruthSource (SyntheticSequence or Dataset)")
    index = _FrameIndex(source)
    return SimulatedFrontEnd(
        SimulatedReconstructor(source, noise, index),
        SimulatedCueEncoder(source, noise, index),
        SimulatedSegmenter(source, noise, index),
    )
