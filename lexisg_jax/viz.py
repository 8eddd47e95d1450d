"""Pictures of a map (matplotlib, PNG) and an optional rerun 3D view.

* :func:`plot_top_down`: room clouds coloured by room (x-y plane; each open-plan area
  of a split room coloured and labelled as a room, ``R3a``, ``R3b``, joined to its
  room's first area by a dotted purple line), the estimated
  keyframe trajectory and, if given, the ground-truth one; the room graph's edges
  between room centres (transition edges solid, loop-closure edges dashed); object
  centroids with their labels; failed rooms as red crosses where the scene graph
  places them, with their reasons below the map, and bridges that only a motion prior
  holds (:mod:`lexisg_jax.mapper.bridge`) as dotted orange lines.
* :func:`plot_timeline`: the transition score per frame, the hysteresis confidence,
  the triggers, the estimated room of each frame and, if given, the ground-truth room
  ids.
* :func:`log_rerun`: the same map as a rerun recording, when ``rerun-sdk`` is
  installed (returns False otherwise).

``align`` (Sim3 parameters ``(8,)``, e.g. the ATE alignment estimate -> ground
truth, whose z is up) is applied to every estimated position so both trajectories
share a frame. Without it the map is turned by :func:`top_down_rotation` so that its
estimated up (:attr:`MapResult.up`, the floor planes of the rooms, see
:mod:`lexisg_jax.rooms.gravity`) points out of the picture: the view is along gravity, a
floor plan, with or without ground truth; then about that axis by :func:`wall_yaw`, so
the walls run along the picture's axes.
"""

from __future__ import annotations

import textwrap
from os import PathLike
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as onp

from .graph import EdgeKind
from .rooms.gravity import quat_wxyz_to_matrix, top_down_rotation
from .mapper.bridge import PRIOR_NOTE
from .mapper.map_state import failed_room_poses
from .mapper.objects import apply_params
from .mapper.state import MapResult
from .rooms.open_plan import map_areas

__all__ = ["log_rerun", "plot_timeline", "plot_top_down", "top_down_axis", "wall_yaw"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _view(result: MapResult, align: Optional[onp.ndarray]) -> Callable[[onp.ndarray], onp.ndarray]:
    """World points -> picture frame (x, y drawn; z is up, out of the picture)."""
    if align is not None:
        return lambda pts: apply_params(align, pts)
    rot = _view_rotation(result)
    return lambda pts: onp.asarray(pts, onp.float64) @ rot.T


def _view_rotation(result: MapResult) -> onp.ndarray:
    """World -> picture rotation without ground truth: up to +z, then walls to the axes."""
    rot = top_down_rotation(result.up)
    rooms = [result.room_points_world(r) for r in result.live_rooms()]
    if rooms:
        rot = _yaw_matrix(wall_yaw(onp.concatenate(rooms) @ rot.T)) @ rot
    return rot


def _yaw_matrix(yaw: float) -> onp.ndarray:
    c, s = onp.cos(yaw), onp.sin(yaw)
    return onp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wall_yaw(points: onp.ndarray, cell: float = 0.05, max_points: int = 40000) -> float:
    """The turn about z (radians, in ``[0, pi/2)``) that lines walls up with the picture's
    axes: the angle whose x and y histograms of the (gravity-aligned) points are the most
    peaked (least entropy), searched in 1-degree steps. ``cell`` is relative to the
    cloud's size (a monocular map has no metric scale)."""
    p = onp.asarray(points, onp.float64)[:, :2]
    if p.shape[0] < 10:
        return 0.0
    if p.shape[0] > max_points:
        p = p[onp.random.default_rng(0).choice(p.shape[0], max_points, replace=False)]
    p = p - onp.median(p, axis=0)
    size = float(onp.percentile(onp.linalg.norm(p, axis=1), 95)) or 1.0
    width = cell * size / 5.0

    def entropy(v: onp.ndarray) -> float:
        counts = onp.bincount(onp.floor((v - v.min()) / width).astype(onp.int64)).astype(onp.float64)
        q = counts[counts > 0] / v.shape[0]
        return float(-(q * onp.log(q)).sum())

    angles = onp.radians(onp.arange(0.0, 90.0, 1.0))
    costs = []
    for a in angles:
        c, s = onp.cos(a), onp.sin(a)
        costs.append(entropy(c * p[:, 0] - s * p[:, 1]) + entropy(s * p[:, 0] + c * p[:, 1]))
    return float(angles[int(onp.argmin(costs))])


def top_down_axis(result: MapResult, align: Optional[onp.ndarray] = None) -> onp.ndarray:
    """``(3,)`` the world direction :func:`plot_top_down` shows pointing out of the
    picture (the picture looks along its negative): the map's estimated up, or with
    ``align`` the direction that alignment takes to ``+z``."""
    if align is not None:
        rot = quat_wxyz_to_matrix(onp.asarray(align, onp.float64)[:4])
    else:
        rot = _view_rotation(result)
    return rot.T @ onp.array([0.0, 0.0, 1.0])


def _room_colors(n: int):
    plt = _pyplot()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(k % cmap.N) for k in range(max(n, 1))]


def plot_top_down(
    result: MapResult,
    path: str | PathLike,
    gt_positions: Optional[onp.ndarray] = None,
    align: Optional[onp.ndarray] = None,
    title: str = "LEXI-SG map (top-down)",
    max_points_per_room: int = 4000,
) -> Path:
    """Write the top-down map PNG; returns the path."""
    plt = _pyplot()
    view = _view(result, align)
    rooms = result.live_rooms()
    areas = map_areas(result)
    colors = _room_colors(len(areas))
    fig, ax = plt.subplots(figsize=(11, 8), dpi=110)
    centres = {}
    rng = onp.random.default_rng(0)
    drawn = set()
    for c, area in zip(colors, areas):
        pts = view(result.room_points_world(area.room)[area.rows])
        if pts.shape[0] > max_points_per_room:
            pts = pts[rng.choice(pts.shape[0], max_points_per_room, replace=False)]
        if pts.shape[0]:
            ax.scatter(pts[:, 0], pts[:, 1], s=1.0, color=c, alpha=0.35, linewidths=0)
            centre = onp.median(pts, axis=0)
            if area.area == 0:
                centres[area.room.id] = centre
            elif area.room.id in centres:  # an open-plan area: a dotted line from its room's first area
                a = centres[area.room.id]
                label = "open-plan area of the same room"
                ax.plot([a[0], centre[0]], [a[1], centre[1]], ls=":", lw=1.6, color="tab:purple",
                        label=None if label in drawn else label)
                drawn.add(label)
            ax.annotate(area.name, centre[:2], fontsize=9, weight="bold", color="k", ha="center", va="center",
                        bbox=dict(boxstyle="round,pad=0.2", fc=c, alpha=0.8, lw=0))
    for e in result.live_edges():
        if e.a not in centres or e.b not in centres:
            continue
        a, b = centres[e.a], centres[e.b]
        loop = e.kind == EdgeKind.LOOP_CLOSURE
        label = "loop-closure edge" if loop else "transition edge"
        ax.plot([a[0], b[0]], [a[1], b[1]], ls="--" if loop else "-", lw=2.0 if not loop else 1.6,
                color="crimson" if loop else "k", alpha=0.8, label=None if label in drawn else label)
        drawn.add(label)
    extent = [onp.concatenate([view(result.room_points_world(r)) for r in rooms])
              if rooms else onp.zeros((0, 3))]
    if gt_positions is not None and len(gt_positions):
        gt = onp.asarray(gt_positions)
        ax.plot(gt[:, 0], gt[:, 1], color="0.55", lw=2.5, alpha=0.6, label="ground-truth trajectory", zorder=3)
        extent.append(gt)
    kf_ids, _, poses = result.keyframes()
    if poses.shape[0]:
        est = view(poses[:, 4:7])
        extent.append(est)
        # Break the line where frames are missing (a failed room), rather than jump.
        gap = onp.flatnonzero(onp.diff(kf_ids) > 2 * max(result.config.overlap, 5)) + 1
        line = onp.insert(est, gap, onp.nan, axis=0)
        ax.plot(line[:, 0], line[:, 1], color="tab:blue", lw=0.9, label="estimated keyframes", zorder=4)
    first = True
    for room in rooms:
        for k in range(room.objects.count):
            c = view(result.object_pose_world(room, k)[None, 4:7])[0]
            ax.scatter([c[0]], [c[1]], marker="^", s=28, color="darkgreen", zorder=5,
                       label="object centroid" if first else None)
            ax.annotate(room.objects.labels[k], c[:2], fontsize=6, color="darkgreen",
                        xytext=(3, 3), textcoords="offset points")
            first = False
    failed = result.failed_rooms()
    _draw_failures(ax, result, view, centres)
    bottom = 0.0
    if failed:
        note = "\n".join(textwrap.fill(f"failed room R{r.id}: {r.reason}", 110, subsequent_indent="    ")
                         for r in failed)
        fig.text(0.01, 0.005, note, fontsize=7, color="crimson", va="bottom", ha="left")
        bottom = min(0.4, 0.01 + 0.016 * (note.count("\n") + 1))
    allxy = onp.concatenate([e[:, :2] for e in extent if e.shape[0]]) if any(e.shape[0] for e in extent) else None
    if allxy is not None:
        lo, hi = onp.percentile(allxy, 0.5, axis=0), onp.percentile(allxy, 99.5, axis=0)
        pad = 0.05 * float(onp.max(hi - lo)) + 0.2
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    unit = "m" if align is not None else "map units; up = estimated gravity"
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"y ({unit})")
    ax.set_title(title)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, markerscale=2, borderaxespad=0.0)
    ax.grid(alpha=0.3)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout(rect=(0.0, bottom, 1.0, 1.0))
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_timeline(
    result: MapResult,
    path: str | PathLike,
    gt_room_ids: Optional[Sequence[int]] = None,
    title: str = "Room segmentation timeline",
) -> Path:
    """Write the segmentation timeline PNG; returns the path."""
    plt = _pyplot()
    log = result.log
    t = log["frame_id"]
    n_rows = 3 if gt_room_ids is not None else 2
    fig, axes = plt.subplots(n_rows, 1, figsize=(11, 2.2 * n_rows + 1), dpi=110, sharex=True,
                             gridspec_kw=dict(height_ratios=[3] + [1] * (n_rows - 1)))
    ax = axes[0]
    ax.plot(t, log["score"], lw=0.8, color="tab:blue", label="transition score")
    cfg = result.config
    ax.axhline(cfg.threshold, color="tab:blue", ls=":", lw=0.8, label=f"threshold {cfg.threshold:g}")
    ax.plot(t, log["confidence"] / max(cfg.persistence, 1), lw=1.0, color="tab:orange",
            label=f"hysteresis confidence / {cfg.persistence}")
    trig = t[log["trigger"]]
    for k, x in enumerate(trig):
        ax.axvline(x, color="crimson", lw=1.0, alpha=0.7, label="trigger (room closed)" if k == 0 else None)
    ax.set_ylim(-0.05, 1.1)
    ax.set_ylabel("score")
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    ax.set_title(title)
    rooms = result.frame_rooms()
    live = sorted({int(r) for r in rooms if r >= 0})
    colors = _room_colors(len(live))
    cmap = {r: colors[k] for k, r in enumerate(live)}
    ax = axes[1]
    _band(ax, t, rooms, cmap)
    ax.set_ylabel("estimated\nroom", fontsize=8)
    if gt_room_ids is not None:
        gt = onp.asarray(gt_room_ids)[: t.shape[0]]
        uniq = sorted(set(gt.tolist()))
        gcol = _room_colors(len(uniq))
        _band(axes[2], t[: gt.shape[0]], gt, {r: gcol[k] for k, r in enumerate(uniq)}, prefix="GT ")
        axes[2].set_ylabel("ground-truth\nroom", fontsize=8)
    axes[-1].set_xlabel("frame")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def _draw_failures(ax, result: MapResult, view: Callable, centres: dict) -> None:
    """Failed rooms as red crosses where the scene graph places them (labelled with the
    room id), and bridges that only a motion prior holds as dotted orange lines."""
    first = True
    for rid, pose in failed_room_poses(result).items():
        c = view(pose[None, 4:7])[0]
        ax.scatter([c[0]], [c[1]], marker="X", s=110, color="red", edgecolors="k", linewidths=0.6, zorder=6,
                   label="failed room (no reconstruction)" if first else None)
        ax.annotate(f"R{rid} failed", c[:2], fontsize=8, color="red", weight="bold",
                    xytext=(5, -10), textcoords="offset points")
        first = False
    first = True
    for e in result.live_edges():
        if e.note.startswith(PRIOR_NOTE) and e.a in centres and e.b in centres:
            a, b = centres[e.a], centres[e.b]
            ax.plot([a[0], b[0]], [a[1], b[1]], ls=":", lw=2.4, color="darkorange", zorder=5,
                    label="bridge over a failed room (motion prior)" if first else None)
            first = False


def _band(ax, t: onp.ndarray, ids: onp.ndarray, cmap: dict, prefix: str = "R") -> None:
    """Coloured spans of constant id along ``t`` with the id written in each span."""
    if t.shape[0] == 0:
        return
    change = onp.flatnonzero(onp.diff(ids) != 0) + 1
    starts = onp.r_[0, change]
    ends = onp.r_[change, ids.shape[0]]
    for s, e in zip(starts, ends):
        r = int(ids[s])
        x0, x1 = float(t[s]) - 0.5, float(t[e - 1]) + 0.5
        color = cmap.get(r, (0.85, 0.85, 0.85, 1.0)) if r >= 0 else (1.0, 1.0, 1.0, 1.0)
        ax.axvspan(x0, x1, color=color, alpha=0.85 if r >= 0 else 0.0, lw=0)
        if x1 - x0 > 0.03 * (float(t[-1]) - float(t[0]) + 1):
            ax.text((x0 + x1) / 2, 0.5, f"{prefix}{r}" if r >= 0 else "failed", ha="center", va="center",
                    fontsize=7)
    ax.set_yticks([])


def log_rerun(result: MapResult, application_id: str = "lexisg", save_path: Optional[str] = None) -> bool:
    """Log rooms, objects, edges and the trajectory to rerun (``rerun-sdk``).

    Returns False (and does nothing) when rerun is not installed. With ``save_path``
    the recording is written to that ``.rrd`` file instead of spawning a viewer.
    """
    try:
        import rerun as rr  # noqa: PLC0415
    except ImportError:
        return False
    rr.init(application_id, spawn=save_path is None)
    for area in map_areas(result):  # a room, or one open-plan area of a split room (R3a, R3b)
        room = area.room
        pts = result.room_points_world(room)[area.rows]
        rgb = onp.clip(room.colors[area.rows] * 255, 0, 255).astype(onp.uint8)
        rr.log(f"world/rooms/{area.name}", rr.Points3D(pts, colors=rgb))
        for k in area.objects.tolist():
            op = result.object_points_world(room, k)
            rr.log(f"world/objects/R{room.id}_{k}", rr.Points3D(op, labels=room.objects.labels[k]))
    _, _, poses = result.keyframes()
    if poses.shape[0]:
        rr.log("world/trajectory", rr.LineStrips3D([poses[:, 4:7]]))
    if save_path is not None:
        rr.save(save_path)
    return True
