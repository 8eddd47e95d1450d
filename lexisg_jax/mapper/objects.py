"""Object nodes of a finalised room (paper III.F): mask tracklets lifted into 3D.

Input: a room's :class:`~lexisg_jax.protocols.RoomReconstruction` (poses in the room
frame, depth, intrinsics, confidence) and the segmenter's
:class:`~lexisg_jax.protocols.InstanceMasks` for (a superset or subset of) the same
frames. Output: :class:`RoomObjects`, every object in the **room frame**, so objects
follow the optimised room pose without being rewritten.

Steps
-----
1. **Association in image space** (:func:`associate_tracklets`). The segmenter's
   instances are tracklets (a tracker propagated each seed mask). A tracklet that was
   lost and re-seeded becomes a second instance of the same object. As the paper does,
   tracklets are merged by mask overlap in image space: for every pair of frames at
   most ``max_frame_gap`` apart, the IoU of each instance's mask in one frame with each
   other instance's mask in the other is computed (one joint histogram per frame
   pair); pairs above ``iou_threshold`` are joined (union-find). Two instances seen in
   the *same* frame are distinct objects and are never joined (a join that would put
   two co-visible instances in one group is refused).
2. **Lifting** (:func:`lift_objects`): each masked pixel with finite positive depth
   and confidence at least ``min_confidence`` becomes the room-frame point
   ``T_rf (d K^-1 [u, v, 1])``. Masks at a resolution other than the depth's are
   resampled by nearest neighbour.
3. Per object: voxel downsampling (centroid per voxel, ``voxel_size``), a robust
   outlier cut (points farther from the median than ``outlier_mad`` median absolute
   deviations of the distance), then the **pose** ``T_ro``: translation = centroid,
   rotation = principal axes (eigenvectors of the covariance, by decreasing variance,
   signs fixed so each axis' largest component is positive and the third axis is the
   cross product: a proper rotation), scale 1. Also the room-frame AABB, the
   object-frame extents, the **feature** (the point-count weighted mean of the unit
   tracklet features, renormalised) and the **label** (majority by lifted pixel count;
   ties go to the alphabetically first label).

Objects seen from several rooms or on several visits are fused into one at the end
of mapping by :mod:`lexisg_jax.mapper.object_fusion` (``fuse_*`` options below).

Everything here is numpy on the host: object clouds have data-dependent sizes.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Sequence, Tuple

import numpy as onp

from ..errors import field_error
from ..metrics.geometry import voxel_downsample as _geometry_voxel_downsample
from ..protocols import InstanceMasks, RoomReconstruction
from ..sim3 import Sim3

__all__ = [
    "ObjectConfig",
    "ObjectEntry",
    "apply_params",
    "RoomObjects",
    "associate_tracklets",
    "empty_room_objects",
    "lift_objects",
    "majority_label",
    "mask_iou",
    "pack_objects",
    "principal_pose",
    "voxel_downsample",
    "weighted_feature",
]


@dataclasses.dataclass(frozen=True)
class ObjectConfig:
    """Parameters of object lifting (defaults chosen for indoor rooms, metres)."""

    iou_threshold: float = 0.5
    """Join two tracklets when their masks overlap at least this much (IoU)."""
    max_frame_gap: int = 3
    """Compare masks of frames at most this many batch frames apart."""
    min_confidence: float = 0.0
    """Drop pixels whose depth confidence is below this."""
    voxel_size: float = 0.03
    """Voxel edge (room units) for downsampling object clouds."""
    min_points: int = 10
    """Objects with fewer voxels after downsampling are dropped."""
    min_frames: int = 1
    """Objects lifted from fewer frames are dropped."""
    outlier_mad: float = 4.0
    """Outlier cut in median absolute deviations of the distance to the median."""
    max_depth: float = float("inf")
    """Ignore pixels deeper than this (room units)."""
    fuse_across_rooms: bool = True
    """After the final optimisation, fuse objects seen from several rooms or visits
    (:mod:`lexisg_jax.mapper.object_fusion`)."""
    fuse_radius: float = 0.1
    """Two objects overlap where their points come within this distance (map units)."""
    fuse_overlap: float = 0.3
    """Fuse two same-label objects when this fraction of either one's points lies
    within ``fuse_radius`` of the other's."""

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_threshold <= 1.0:
            raise field_error("iou_threshold", None, f"{self.iou_threshold} not in (0, 1]")
        if int(self.max_frame_gap) < 1:
            raise field_error("max_frame_gap", None, f"{self.max_frame_gap} must be >= 1")
        if not self.voxel_size > 0:
            raise field_error("voxel_size", None, f"{self.voxel_size} must be positive")
        if int(self.min_points) < 1:
            raise field_error("min_points", None, f"{self.min_points} must be >= 1")
        if int(self.min_frames) < 1:
            raise field_error("min_frames", None, f"{self.min_frames} must be >= 1")
        if not self.outlier_mad > 0:
            raise field_error("outlier_mad", None, f"{self.outlier_mad} must be positive")
        if not self.max_depth > 0:
            raise field_error("max_depth", None, f"{self.max_depth} must be positive")
        if not self.fuse_radius > 0:
            raise field_error("fuse_radius", None, f"{self.fuse_radius} must be positive")
        if not 0.0 < self.fuse_overlap <= 1.0:
            raise field_error("fuse_overlap", None, f"{self.fuse_overlap} not in (0, 1]")


@dataclasses.dataclass(frozen=True)
class RoomObjects:
    """The objects of one room, in the room frame; ``K`` objects, ``P`` points in all.

    Object ``k``'s points are ``points[point_object == k]``.
    """

    poses: onp.ndarray
    """``(K, 8)`` Sim3 parameters of ``T_ro`` (object-to-room; scale 1)."""
    features: onp.ndarray
    """``(K, D)`` unit-norm mean features."""
    labels: Tuple[str, ...]
    """``K`` labels."""
    aabb: onp.ndarray
    """``(K, 2, 3)`` room-frame axis-aligned box (min, max)."""
    extents: onp.ndarray
    """``(K, 3)`` full side lengths along the object's principal axes."""
    num_frames: onp.ndarray
    """``(K,)`` int, frames the object was lifted from."""
    track_ids: Tuple[Tuple[int, ...], ...]
    """``K`` tuples: the segmenter track ids merged into each object."""
    points: onp.ndarray
    """``(P, 3)`` voxel-downsampled points, room frame."""
    point_object: onp.ndarray
    """``(P,)`` int, object of each point."""

    @property
    def count(self) -> int:
        return int(self.poses.shape[0])

    def __repr__(self) -> str:
        return f"RoomObjects({self.count} objects: {', '.join(self.labels)}; {self.points.shape[0]} points)"

    def object_points(self, k: int) -> onp.ndarray:
        """``(P_k, 3)`` points of object ``k`` (room frame)."""
        return self.points[self.point_object == k]


def empty_room_objects(feature_dim: int = 0) -> RoomObjects:
    """A room without objects."""
    return RoomObjects(
        poses=onp.zeros((0, 8)),
        features=onp.zeros((0, feature_dim)),
        labels=(),
        aabb=onp.zeros((0, 2, 3)),
        extents=onp.zeros((0, 3)),
        num_frames=onp.zeros((0,), onp.int64),
        track_ids=(),
        points=onp.zeros((0, 3)),
        point_object=onp.zeros((0,), onp.int64),
    )


def voxel_downsample(points: onp.ndarray, voxel_size: float) -> Tuple[onp.ndarray, onp.ndarray]:
    """:func:`lexisg_jax.metrics.geometry.voxel_downsample` (same grid, same order, same
    centroids) with the voxel keys packed into one int64, so the unique is 1-D (about
    10x faster than ``numpy.unique(axis=0)`` on room-sized clouds)."""
    p = onp.asarray(points, dtype=onp.float64)
    if p.shape[0] == 0:
        return p.reshape(0, 3), onp.zeros(0, dtype=onp.int64)
    if not voxel_size > 0:
        raise field_error("voxel_size", None, f"{voxel_size} must be positive")
    origin = p.min(axis=0) - 0.5 * voxel_size
    keys = onp.floor((p - origin) / voxel_size).astype(onp.int64)
    span = keys.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
        return _geometry_voxel_downsample(p, voxel_size)
    packed = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse = onp.unique(packed, return_inverse=True)
    inverse = inverse.reshape(-1)
    v = int(inverse.max()) + 1
    counts = onp.bincount(inverse, minlength=v).astype(onp.float64)
    sums = onp.stack([onp.bincount(inverse, weights=p[:, k], minlength=v) for k in range(3)], axis=1)
    return sums / counts[:, None], inverse


# --- association ------------------------------------------------------------------


def mask_iou(mask_a: onp.ndarray, mask_b: onp.ndarray, count: int) -> onp.ndarray:
    """IoU of every instance of ``mask_a`` with every instance of ``mask_b``.

    ``mask_*`` are ``(H, W)`` int instance maps with values in ``0..count`` (0 =
    none); returns ``(count, count)``: entry ``[a, b]`` is the IoU of instance ``a``'s
    pixels in ``mask_a`` with instance ``b``'s pixels in ``mask_b`` (0 where either is
    empty).
    """
    n = count + 1
    joint = onp.bincount(
        (mask_a.astype(onp.int64) * n + mask_b.astype(onp.int64)).ravel(), minlength=n * n
    ).reshape(n, n)[1:, 1:].astype(onp.float64)
    area_a = onp.bincount(mask_a.ravel(), minlength=n)[1:].astype(onp.float64)
    area_b = onp.bincount(mask_b.ravel(), minlength=n)[1:].astype(onp.float64)
    union = area_a[:, None] + area_b[None, :] - joint
    return onp.where(union > 0, joint / onp.maximum(union, 1.0), 0.0)


def _find(parent: List[int], x: int) -> int:
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


def associate_tracklets(
    masks: onp.ndarray, config: ObjectConfig = ObjectConfig()
) -> onp.ndarray:
    """Group instances whose masks overlap in image space; returns ``(K,)`` group ids.

    ``masks`` is ``(F, H, W)`` (values ``0..K``, frames in stream order). Group ids are
    ``0..G-1``, numbered by each group's smallest instance index. See the module
    docstring for the rule.
    """
    masks = onp.asarray(masks)
    f = masks.shape[0]
    count = int(masks.max(initial=0))
    if count == 0:
        return onp.zeros((0,), onp.int64)
    present = onp.zeros((f, count), bool)
    for t in range(f):
        ids = onp.unique(masks[t])
        present[t, ids[ids > 0] - 1] = True
    # Co-visible instances can never be the same object.
    covisible = (present.T.astype(onp.int64) @ present.astype(onp.int64)) > 0
    candidates: List[Tuple[float, int, int]] = []
    for t in range(f):
        for g in range(1, int(config.max_frame_gap) + 1):
            if t + g >= f:
                break
            iou = mask_iou(masks[t], masks[t + g], count)
            a, b = onp.nonzero(iou >= config.iou_threshold)
            for ai, bi in zip(a.tolist(), b.tolist()):
                if ai != bi and not covisible[ai, bi]:
                    candidates.append((-float(iou[ai, bi]), min(ai, bi), max(ai, bi)))
    parent = list(range(count))
    members: Dict[int, onp.ndarray] = {k: present[:, k].copy() for k in range(count)}
    for _, a, b in sorted(candidates):  # strongest overlaps first
        ra, rb = _find(parent, a), _find(parent, b)
        if ra == rb or (members[ra] & members[rb]).any():
            continue  # already joined, or the joined groups are co-visible somewhere
        keep, drop = min(ra, rb), max(ra, rb)
        parent[drop] = keep
        members[keep] = members[keep] | members.pop(drop)
    roots = [_find(parent, k) for k in range(count)]
    order = {r: i for i, r in enumerate(sorted(set(roots)))}
    return onp.asarray([order[r] for r in roots], onp.int64)


# --- geometry -------------------------------------------------------------------


def principal_pose(points: onp.ndarray) -> Tuple[onp.ndarray, onp.ndarray, onp.ndarray]:
    """Centroid, principal-axes rotation (proper, columns = axes) and extents.

    Axes are sorted by decreasing variance; axes 0 and 1 are signed so that their
    largest-magnitude component is positive and axis 2 is ``axis0 x axis1``.
    Returns ``(centroid (3,), R (3, 3), extents (3,))`` with extents the full side
    lengths of the points' box in that frame.
    """
    p = onp.asarray(points, onp.float64)
    centroid = p.mean(axis=0)
    d = p - centroid
    if p.shape[0] < 2:
        return centroid, onp.eye(3), onp.zeros(3)
    cov = d.T @ d / p.shape[0]
    w, v = onp.linalg.eigh(cov)
    v = v[:, onp.argsort(-w, kind="stable")]
    for k in (0, 1):
        big = int(onp.argmax(onp.abs(v[:, k])))
        if v[big, k] < 0:
            v[:, k] = -v[:, k]
    v[:, 2] = onp.cross(v[:, 0], v[:, 1])
    local = d @ v
    extents = local.max(axis=0) - local.min(axis=0)
    return centroid, v, extents


def _resample_nearest(masks: onp.ndarray, height: int, width: int) -> onp.ndarray:
    """Nearest-neighbour resampling of ``(F, h, w)`` masks to ``(F, height, width)``."""
    h, w = masks.shape[-2:]
    if (h, w) == (height, width):
        return masks
    rows = onp.minimum(((onp.arange(height) + 0.5) * h / height).astype(onp.int64), h - 1)
    cols = onp.minimum(((onp.arange(width) + 0.5) * w / width).astype(onp.int64), w - 1)
    return masks[:, rows][:, :, cols]


def _sim3_params_np(poses: Sim3) -> onp.ndarray:
    return onp.asarray(poses.wxyz_xyz_logs, onp.float64).reshape(-1, 8)


def apply_params(params: onp.ndarray, pts: onp.ndarray, inverse: bool = False) -> onp.ndarray:
    """``s R p + t`` for one Sim3 parameter vector (wxyz, xyz, log s) on the host
    (float64 numpy: no JAX dispatch or per-shape compile); ``inverse``: its inverse
    ``R^T (p - t) / s``."""
    from scipy.spatial.transform import Rotation

    params = onp.asarray(params, onp.float64)
    pts = onp.asarray(pts, onp.float64).reshape(-1, 3)
    rot = Rotation.from_quat(params[[1, 2, 3, 0]]).as_matrix()
    if inverse:
        return ((pts - params[4:7]) @ rot) * onp.exp(-params[7])
    return onp.exp(params[7]) * pts @ rot.T + params[4:7]


def _rotation_to_wxyz(rot: onp.ndarray) -> onp.ndarray:
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(rot).as_quat()
    wxyz = onp.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return wxyz if wxyz[0] >= 0 else -wxyz


def _robust_inliers(points: onp.ndarray, k: float) -> onp.ndarray:
    med = onp.median(points, axis=0)
    dist = onp.linalg.norm(points - med, axis=1)
    mdist = onp.median(dist)
    mad = onp.median(onp.abs(dist - mdist))
    return dist <= mdist + k * max(mad, 1e-9) * 1.4826


def lift_objects(
    recon: RoomReconstruction,
    masks: InstanceMasks,
    config: ObjectConfig = ObjectConfig(),
) -> RoomObjects:
    """Object nodes of one room from its reconstruction and instance masks.

    Tracklets are associated over all frames of ``masks``; points are lifted from the
    frames present in both ``masks.frame_ids`` and ``recon.frame_ids``.

    Raises
    ------
    LexisgError
        If the two share no frame, or the reconstruction is not finite.
    """
    recon.check_finite()
    masks.check_finite()
    m_ids = onp.asarray(masks.frame_ids).tolist()
    r_ids = onp.asarray(recon.frame_ids).tolist()
    shared = sorted(set(m_ids) & set(r_ids))
    if not shared:
        raise field_error(
            "masks.frame_ids", None, "no frame in common with the reconstruction's frame_ids"
        )
    inst = onp.asarray(masks.masks)
    order = onp.argsort(onp.asarray(m_ids), kind="stable")
    group = associate_tracklets(inst[order], config)
    feats = onp.asarray(masks.features, onp.float64)
    dim = feats.shape[1]
    if group.size == 0:
        return empty_room_objects(dim)
    feats = feats / onp.maximum(onp.linalg.norm(feats, axis=1, keepdims=True), 1e-12)
    n_groups = int(group.max()) + 1

    depth = onp.asarray(recon.depth, onp.float64)
    conf = onp.asarray(recon.confidence, onp.float64)
    intr = onp.asarray(recon.intrinsics, onp.float64)
    poses = _sim3_params_np(recon.poses)
    h, w = depth.shape[1:]
    m_index = {fid: k for k, fid in enumerate(m_ids)}
    r_index = {fid: k for k, fid in enumerate(r_ids)}
    lifted = _resample_nearest(inst[[m_index[s] for s in shared]], h, w)
    cols, rows = onp.meshgrid(onp.arange(w, dtype=onp.float64), onp.arange(h, dtype=onp.float64))

    pts_all: List[onp.ndarray] = []
    inst_all: List[onp.ndarray] = []
    frame_all: List[onp.ndarray] = []
    for s_i, fid in enumerate(shared):
        r = r_index[fid]
        m = lifted[s_i]
        d = depth[r]
        ok = (m > 0) & onp.isfinite(d) & (d > 0) & (d <= config.max_depth)
        ok &= conf[r] >= config.min_confidence
        if not ok.any():
            continue
        k_inv = onp.linalg.inv(intr[r])
        uv1 = onp.stack([cols[ok], rows[ok], onp.ones(int(ok.sum()))], axis=1)
        cam = (uv1 @ k_inv.T) * d[ok][:, None]
        pts_all.append(apply_params(poses[r], cam))
        inst_all.append(m[ok].astype(onp.int64) - 1)
        frame_all.append(onp.full(int(ok.sum()), s_i, onp.int64))
    if not pts_all:
        return empty_room_objects(dim)
    pts = onp.concatenate(pts_all)
    inst_of = onp.concatenate(inst_all)
    frame_of = onp.concatenate(frame_all)
    group_of = group[inst_of]
    track_ids = onp.asarray(masks.track_ids).tolist()

    entries: List[ObjectEntry] = []
    for g in range(n_groups):
        sel = group_of == g
        if not sel.any():
            continue
        nf = int(onp.unique(frame_of[sel]).size)
        if nf < config.min_frames:
            continue
        cloud, _ = voxel_downsample(pts[sel], config.voxel_size)
        if cloud.shape[0] >= 4:
            cloud = cloud[_robust_inliers(cloud, config.outlier_mad)]
        if cloud.shape[0] < config.min_points:
            continue
        members = onp.flatnonzero(group == g)
        pix = onp.bincount(inst_of[sel], minlength=feats.shape[0])[members].astype(onp.float64)
        votes: Dict[str, float] = {}
        for k, c in zip(members.tolist(), pix.tolist()):
            votes[masks.labels[k]] = votes.get(masks.labels[k], 0.0) + c
        entries.append(ObjectEntry(
            cloud=cloud, feature=weighted_feature(feats[members], pix), label=majority_label(votes),
            num_frames=nf, track_ids=tuple(int(track_ids[k]) for k in members)))
    return pack_objects(entries, dim)


@dataclasses.dataclass(frozen=True)
class ObjectEntry:
    """One object before packing: its cloud (room frame) and attributes."""

    cloud: onp.ndarray
    feature: onp.ndarray
    label: str
    num_frames: int
    track_ids: Tuple[int, ...]


def weighted_feature(features: onp.ndarray, weights: onp.ndarray) -> onp.ndarray:
    """The ``weights``-weighted mean of unit ``features`` ``(n, D)``, renormalised."""
    w = onp.asarray(weights, onp.float64)
    mean = (w[:, None] * onp.asarray(features, onp.float64)).sum(axis=0) / max(w.sum(), 1.0)
    return mean / max(onp.linalg.norm(mean), 1e-12)


def majority_label(votes: Dict[str, float]) -> str:
    """The label with the most votes (ties: alphabetically first)."""
    return sorted(votes.items(), key=lambda kv: (-kv[1], kv[0]))[0][0]


def pack_objects(entries: Sequence[ObjectEntry], feature_dim: int) -> RoomObjects:
    """:class:`RoomObjects` of ``entries`` (pose = centroid + principal axes, scale 1)."""
    if not entries:
        return empty_room_objects(feature_dim)
    poses, aabb, ext = [], [], []
    for e in entries:
        centroid, rot, extent = principal_pose(e.cloud)
        poses.append(onp.concatenate([_rotation_to_wxyz(rot), centroid, [0.0]]))
        aabb.append(onp.stack([e.cloud.min(axis=0), e.cloud.max(axis=0)]))
        ext.append(extent)
    return RoomObjects(
        poses=onp.asarray(poses),
        features=onp.asarray([e.feature for e in entries]),
        labels=tuple(e.label for e in entries),
        aabb=onp.asarray(aabb),
        extents=onp.asarray(ext),
        num_frames=onp.asarray([e.num_frames for e in entries], onp.int64),
        track_ids=tuple(e.track_ids for e in entries),
        points=onp.concatenate([e.cloud for e in entries]),
        point_object=onp.concatenate([onp.full(e.cloud.shape[0], k, onp.int64) for k, e in enumerate(entries)]),
    )

