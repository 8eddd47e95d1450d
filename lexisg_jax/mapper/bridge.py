"""The link over a failed room: what a failure leaves known, and no more.

When a room's reconstruction fails, the last live room before it (``a``) and the next
live room (``b``) are joined by a *bridge* edge whose uncertainty says what is known:

* **Pairs across the gap usable**: the pair model's fused edge (as any transition edge),
  but the two rooms share no frame, so the ratio of their units is not observed (a pair
  of images carries no room scale): :func:`release_scale` replaces the edge's log-scale
  information with the prior ``scale_sigma``.
* **No usable pair** (a *motion prior*, :func:`motion_prior`): the anchor camera of ``b``
  is placed where the last camera of ``a`` was, with a translation sigma of the path
  length ``a``'s camera covers per frame times the frames the failed room spans, a
  rotation sigma of ``a``'s turn per frame times those frames (at most pi), and the log-scale
  sigma of the unit ratios measured on the map's other transition edges
  (:func:`unit_ratio_sigma`).

Either way the graph stays connected (the optimiser's connectivity check holds), a later
loop closure outweighs the bridge, and without one the rooms after the failure sit where
the motion before it puts them rather than on top of room ``a``. A motion-prior bridge
joins two *components* of the map (:func:`map_components`): rooms no measurement links.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Iterable, List, Optional, Sequence, Tuple

import numpy as onp
from jax import numpy as jnp

from ..graph import sqrt_info_from_information
from ..sim3 import Sim3

if TYPE_CHECKING:
    from .state import EdgeRecord
    from .store import RoomFrames

__all__ = [
    "PRIOR_NOTE",
    "map_components",
    "motion_prior",
    "motion_rates",
    "release_scale",
    "unit_ratio_sigma",
    "weak_motion_prior",
]

PRIOR_NOTE = "motion prior over a failed room"
"""Start of the ``EdgeRecord.note`` of a motion-prior bridge."""

_MIN_SIGMA = 1e-3


def _angle(qa: onp.ndarray, qb: onp.ndarray) -> float:
    """Rotation angle (radians) between two unit wxyz quaternions."""
    return float(2.0 * onp.arccos(onp.clip(abs(float(onp.dot(qa, qb))), 0.0, 1.0)))


def motion_rates(frame_ids: onp.ndarray, local_poses: onp.ndarray) -> Optional[Tuple[float, float]]:
    """``(path length per frame, rotation per frame)`` of a room's keyframes (room units,
    radians), or None with fewer than two keyframes."""
    ids = onp.asarray(frame_ids, onp.int64)
    poses = onp.asarray(local_poses, onp.float64)
    if ids.size < 2 or not onp.isfinite(poses).all():
        return None
    order = onp.argsort(ids, kind="stable")
    ids, poses = ids[order], poses[order]
    span = float(ids[-1] - ids[0])
    if span <= 0:
        return None
    path = float(onp.linalg.norm(onp.diff(poses[:, 4:7], axis=0), axis=1).sum())
    turn = sum(_angle(poses[k, :4], poses[k + 1, :4]) for k in range(ids.size - 1))
    return path / span, turn / span


def unit_ratio_sigma(log_ratios: Sequence[float], default: float = float(onp.log(2.0)),
                     floor: float = 0.05) -> float:
    """Log-scale sigma of a bridge: the spread of the unit ratios measured between adjacent
    rooms (``log_ratios``), times sqrt(2) (two steps: into and out of the failed room), at
    least ``floor``; ``default`` with fewer than two measurements."""
    r = onp.asarray([x for x in log_ratios if onp.isfinite(x)], onp.float64)
    if r.size < 2:
        return float(default)
    return float(max(floor, onp.sqrt(2.0) * onp.std(r, ddof=1)))


def motion_prior(ids_a: onp.ndarray, poses_a: onp.ndarray, ids_b: onp.ndarray, poses_b: onp.ndarray,
                 scale_sigma: float, fallback_sigma: float) -> Tuple[onp.ndarray, onp.ndarray, str]:
    """``(measured (8,), sqrt_info (7, 7), description)`` of the motion-prior bridge
    ``a -> b``: ``b``'s first camera where ``a``'s last camera was; sigmas from the motion
    ``a`` (else ``b``) shows per frame times the frames between them, ``fallback_sigma``
    (translation; rotation at most pi) when neither room shows any."""
    ids_a, ids_b = onp.asarray(ids_a, onp.int64), onp.asarray(ids_b, onp.int64)
    last, first = int(onp.argmax(ids_a)), int(onp.argmin(ids_b))
    pa, pb = (Sim3(jnp.asarray(onp.asarray(p, onp.float64))) for p in (poses_a[last], poses_b[first]))
    measured = onp.asarray((pa @ pb.inverse()).wxyz_xyz_logs, onp.float64)
    gap = max(int(ids_b[first]) - int(ids_a[last]), 1)
    rates = motion_rates(ids_a, poses_a) or motion_rates(ids_b, poses_b)
    if rates is None:
        sigma_t, sigma_r, how = float(fallback_sigma), min(onp.pi, float(fallback_sigma)), "no motion measured"
    else:
        sigma_t = max(rates[0] * gap, _MIN_SIGMA)
        sigma_r = min(onp.pi, max(rates[1] * gap, _MIN_SIGMA))
        how = f"{rates[0]:.3g} units and {onp.degrees(rates[1]):.2g} deg per frame"
    sqrt_info = onp.diag([1.0 / sigma_t] * 3 + [1.0 / sigma_r] * 3 + [1.0 / scale_sigma])
    desc = (f"{PRIOR_NOTE}: {gap} frames ({how}); sigma translation {sigma_t:.3g}, rotation "
            f"{onp.degrees(sigma_r):.3g} deg, log-scale {scale_sigma:.3g}")
    return measured, sqrt_info, desc


def weak_motion_prior(a: "RoomFrames", b: "RoomFrames", ratio: Optional[float], scale_sigma: float,
                      fallback_sigma: float, turn: Optional[Tuple[onp.ndarray, float, int]] = None
                      ) -> Tuple[onp.ndarray, onp.ndarray, str]:
    """:func:`motion_prior` between two *consecutive* rooms whose pairs all failed: ``b``'s
    first keyframe where ``a``'s last one was, the cameras scaled by ``ratio`` (units of
    ``a`` per unit of ``b``, from the shared frames' depth) when it is known, with its
    log-scale sigma then ``0.5 * scale_sigma``. ``turn``: ``(R (3, 3), sigma, count)``,
    the rotation of ``b``'s first camera in ``a``'s last camera measured across the
    frames between them (``count`` chained turns), which then replaces the prior's
    rotation (that is, the two cameras' orientations are related by ``R``), with that
    rotation sigma."""
    measured, sqrt_info, desc = motion_prior(a.frame_ids, a.local_poses, b.frame_ids, b.local_poses,
                                             scale_sigma if ratio is None else 0.5 * scale_sigma,
                                             fallback_sigma)
    known_ratio = ratio is not None and onp.isfinite(ratio) and ratio > 0
    if known_ratio or turn is not None:
        last, first = int(onp.argmax(a.frame_ids)), int(onp.argmin(b.frame_ids))
        pa, pb = (Sim3(jnp.asarray(onp.asarray(p, onp.float64))) for p in (a.local_poses[last], b.local_poses[first]))
        link = onp.eye(4)
        link[:3, :3] = (float(ratio) if known_ratio else 1.0) * (onp.eye(3) if turn is None else turn[0])
        measured = onp.asarray((pa @ Sim3.from_matrix(jnp.asarray(link)) @ pb.inverse()).wxyz_xyz_logs, onp.float64)
    desc = desc.replace(PRIOR_NOTE, "motion prior between consecutive rooms")
    if turn is not None:
        sqrt_info = sqrt_info.copy()
        sqrt_info[3:6, 3:6] = onp.eye(3) / float(turn[1])
        desc += f"; rotation measured by {turn[2]} chained turns (sigma {onp.degrees(turn[1]):.2g} deg)"
    return measured, sqrt_info, desc


def release_scale(sqrt_info: onp.ndarray, sigma: float) -> onp.ndarray:
    """``sqrt_info`` (7, 7) with the log-scale unobserved: its covariance row and column
    replaced by ``sigma ** 2`` on the diagonal (the other six axes' covariance kept)."""
    s = onp.asarray(sqrt_info, onp.float64)
    cov = onp.linalg.inv(s.T @ s)
    cov[6, :] = 0.0
    cov[:, 6] = 0.0
    cov[6, 6] = float(sigma) ** 2
    info = onp.linalg.inv(cov)
    return onp.asarray(sqrt_info_from_information(0.5 * (info + info.T)), onp.float64)


def map_components(rooms: Iterable[int], edges: Iterable["EdgeRecord"]) -> List[List[int]]:
    """Room ids (``rooms``, live) grouped into components: rooms linked by live edges other
    than motion-prior bridges; in order of their first room."""
    parent = {int(r): int(r) for r in rooms}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for e in edges:
        if e.live and not e.note.startswith(PRIOR_NOTE) and e.a in parent and e.b in parent:
            ra, rb = find(e.a), find(e.b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict = {}
    for r in sorted(parent):
        groups.setdefault(find(r), []).append(r)
    return [groups[k] for k in sorted(groups)]
