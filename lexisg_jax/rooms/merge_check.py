"""Geometric verification of a loop-closure merge (numpy, outside jit).

A merge of rooms ``old`` and ``new`` is proposed when their image features match
(:func:`lexisg_jax.rooms.loop_closure.detect_loop_closure`); the union of their frames is
reconstructed again (:func:`lexisg_jax.rooms.loop_merge.merge_loop_closure`). The merged
reconstruction is accepted only if

1. **it agrees with each room**: for the frames it shares with a room, the relative
   rotations between consecutive shared frames differ by at most
   ``merge_max_rotation`` degrees (median) from that room's own reconstruction, and the
   distances between shared camera centres keep one ratio (the two reconstructions'
   unit ratio) within ``merge_max_scale_spread`` (median absolute deviation over
   median);
2. **the two visits overlap in it**: at least ``merge_min_overlap`` of the points the
   new room's frames see (a grid of 6 or more pixels on the short side of the merged
   depth maps) project into one of
   the old room's frames with a depth within 5 % of that frame's depth and a colour
   within 0.06 (mean absolute RGB difference, in ``[0, 1]``) of that frame's pixel.

Two visits that share nothing, or that the reconstruction registered
inconsistently, fail the second check; a reconstruction that distorted one room
fails the first.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as onp
from scipy.spatial.transform import Rotation

__all__ = ["merge_disagreement"]

DEPTH_TOL = 0.05
"""Relative depth agreement of a reprojected point (overlap check)."""
COLOUR_TOL = 0.06
"""Mean absolute RGB difference (in [0, 1]) of a reprojected point (overlap check)."""


def _mats(params: onp.ndarray) -> onp.ndarray:
    """(N, 8) Sim3 parameters (wxyz, xyz, log s) -> (N, 4, 4) [[sR, t], [0, 1]]."""
    p = onp.asarray(params, onp.float64)
    T = onp.tile(onp.eye(4), (len(p), 1, 1))
    R = Rotation.from_quat(p[:, [1, 2, 3, 0]]).as_matrix()
    T[:, :3, :3] = R * onp.exp(p[:, 7])[:, None, None]
    T[:, :3, 3] = p[:, 4:7]
    return T


def _rot(T: onp.ndarray) -> onp.ndarray:
    s = onp.cbrt(onp.linalg.det(T[:, :3, :3]))
    return T[:, :3, :3] / s[:, None, None]


def _room_agreement(room_params: onp.ndarray, merged: onp.ndarray, max_rot: float, max_spread: float) -> Optional[str]:
    A, B = _mats(room_params), merged
    if len(A) < 2:
        return None
    Ra, Rb = _rot(A), _rot(B)
    rel_a = onp.einsum("nji,njk->nik", Ra[:-1], Ra[1:])
    rel_b = onp.einsum("nji,njk->nik", Rb[:-1], Rb[1:])
    diff = onp.einsum("nji,njk->nik", rel_a, rel_b)
    ang = onp.degrees(onp.arccos(onp.clip((onp.trace(diff, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    if float(onp.median(ang)) > max_rot:
        return f"relative rotations differ by {float(onp.median(ang)):.1f} deg (median; limit {max_rot})"
    ca, cb = A[:, :3, 3], B[:, :3, 3]
    da = onp.linalg.norm(ca[:, None] - ca[None], axis=-1)
    db = onp.linalg.norm(cb[:, None] - cb[None], axis=-1)
    ok = da > 0.05 * max(float(da.max()), 1e-12)
    if ok.sum() >= 2:
        ratio = db[ok] / da[ok]
        med = float(onp.median(ratio))
        spread = float(onp.median(onp.abs(ratio - med))) / max(med, 1e-12)
        if spread > max_spread:
            return f"camera distances keep no common scale (spread {spread:.2f}, limit {max_spread})"
    return None


def _overlap(T: onp.ndarray, depth: onp.ndarray, K: onp.ndarray, images: onp.ndarray, src: Sequence[int],
             dst: Sequence[int]) -> float:
    H, W = depth.shape[1:]
    stride = max(1, min(H, W) // 6)
    v, u = onp.mgrid[0:H:stride, 0:W:stride]
    pts, cols = [], []
    for k in src:
        d = depth[k, ::stride, ::stride]
        keep = onp.isfinite(d) & (d > 0)
        cols.append(images[k, ::stride, ::stride][keep].astype(onp.float64) / 255.0)
        x = (u[keep] - K[k, 0, 2]) / K[k, 0, 0] * d[keep]
        y = (v[keep] - K[k, 1, 2]) / K[k, 1, 1] * d[keep]
        pc = onp.stack([x, y, d[keep]], axis=1)
        pts.append(pc @ T[k, :3, :3].T + T[k, :3, 3])
    if not pts or not sum(len(p) for p in pts):
        return 0.0
    P = onp.concatenate(pts)
    C = onp.concatenate(cols)
    seen = onp.zeros(len(P), bool)
    for j in dst:
        Tinv = onp.linalg.inv(T[j])
        pc = P @ Tinv[:3, :3].T + Tinv[:3, 3]
        z = pc[:, 2]
        ok = z > 1e-9
        with onp.errstate(divide="ignore", invalid="ignore"):
            uu = onp.rint(K[j, 0, 0] * pc[:, 0] / z + K[j, 0, 2])
            vv = onp.rint(K[j, 1, 1] * pc[:, 1] / z + K[j, 1, 2])
        ok &= (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
        ui, vi = uu[ok].astype(int), vv[ok].astype(int)
        dj = depth[j][vi, ui]
        cj = images[j][vi, ui].astype(onp.float64) / 255.0
        good = (onp.isfinite(dj) & (onp.abs(dj - z[ok]) <= DEPTH_TOL * z[ok])
                & (onp.abs(cj - C[ok]).mean(axis=1) <= COLOUR_TOL))
        idx = onp.flatnonzero(ok)
        seen[idx[good]] = True
    return float(seen.mean())


def merge_disagreement(merged_ids: onp.ndarray, merged_params: onp.ndarray, merged_depth: onp.ndarray,
                       merged_K: onp.ndarray, merged_images: onp.ndarray, old_ids: onp.ndarray, old_params: onp.ndarray,
                       new_ids: onp.ndarray, new_params: onp.ndarray, max_rotation: float,
                       max_scale_spread: float, min_overlap: float) -> Optional[str]:
    """Why the merged reconstruction must be rejected, or ``None`` (see the module docstring)."""
    T = _mats(merged_params)
    if not onp.isfinite(T).all() or not onp.isfinite(merged_depth).any():
        return "the merged reconstruction is not finite"
    pos = {int(f): k for k, f in enumerate(merged_ids)}
    for name, ids, params in (("old", old_ids, old_params), ("new", new_ids, new_params)):
        common = [(k, pos[int(f)]) for k, f in enumerate(ids) if int(f) in pos]
        if len(common) < 2:
            return f"{name} room: fewer than 2 of its frames in the merged batch"
        a = onp.asarray(params)[[c[0] for c in common]]
        why = _room_agreement(a, T[[c[1] for c in common]], max_rotation, max_scale_spread)
        if why:
            return f"{name} room: {why}"
    old_set = {int(f) for f in old_ids}
    src = [k for k, f in enumerate(merged_ids) if int(f) not in old_set]
    dst = [k for k, f in enumerate(merged_ids) if int(f) in old_set]
    if not src:
        return None
    ov = _overlap(T, onp.asarray(merged_depth, onp.float64), onp.asarray(merged_K, onp.float64),
                  onp.asarray(merged_images), src, dst)
    if ov < min_overlap:
        return f"the two visits overlap on {ov:.1%} of the new room's points (at least {min_overlap:.0%} needed)"
    return None
