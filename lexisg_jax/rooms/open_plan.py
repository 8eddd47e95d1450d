"""Open-plan rooms: split a reconstructed room batch that spans two functional areas.

Room cuts come from doorway cues (:mod:`lexisg_jax.rooms.hysteresis`). Two areas joined by a
wide opening with no frame (a living room open to its kitchen) give no cue, so one
room batch covers both: the paper's stated limitation. This check looks at the
geometry of one reconstructed room, after reconstruction, with no ground truth:

1. **Up and floor.** The room's up comes from :func:`lexisg_jax.rooms.gravity.estimate_room_up`
   (floor plane, or the cameras' mean down axis). The floor and ceiling heights are
   low and high percentiles of the point heights; their difference ``H`` is the
   unit of every threshold below, so the test is scale-free (a monocular room has
   an arbitrary scale; a storey's floor-to-ceiling height is about 2.6 m).
2. **Floor occupancy.** Points near the floor, projected on the floor plane, mark
   cells of a grid of ``cell * H``; small holes are closed (:mod:`scipy.ndimage`)
   and connections narrower than a doorway are opened (binary opening with a disc of
   ``door * H``), then the largest connected region is kept. Its principal axes give the room's
   extent (length ``L``, width ``W``, robust percentiles of the cells).
3. **Extent test.** A room is split in two only if ``L > max_extent * H`` (longer
   than one functional room is deep) and ``W > min_width * H`` (not a corridor).
4. **Where.** Along the long axis, the occupied width of each slice of the grid is
   a profile; the cut is its free-space bottleneck or its step (two areas of
   different depths): the position in the central band that best fits the profile
   with two constant widths, with a bonus for narrow slices. Points are labelled by
   the side of the cut they lie on (``0`` and ``1``).

Everything is host-side numpy and scipy: room clouds have data-dependent sizes. The
result names why a room was or was not split (``reason``).

In the map's output each area is a room: :func:`order_by_area` orders a split room's
cloud by area (the mapper stores it so, with ``RoomRecord.areas``); the scene graph
gives every further area a node of its own on its room's pose
(:mod:`lexisg_jax.scene_graph.areas`); :func:`map_areas` lists the rooms of the output
(an unsplit room, or one area of a split room) for scores, exports and pictures.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, List, Optional, Tuple

import numpy as onp
from scipy import ndimage

from ..errors import field_error
from ..scene_graph.areas import nearest_area
from .gravity import estimate_room_up

if TYPE_CHECKING:
    from ..mapper.state import MapResult

__all__ = ["MapArea", "OpenPlanConfig", "OpenPlanSplit", "map_areas", "order_by_area", "split_open_plan"]


@dataclasses.dataclass(frozen=True)
class OpenPlanConfig:
    """Thresholds of :func:`split_open_plan`, in floor-to-ceiling heights ``H``."""

    max_extent: float = 2.75
    """Split only footprints longer than this (2.75 H is about 7.2 m at 2.6 m ceilings;
    the largest single apartment room of the synthetic generator is 6.5 m)."""
    min_width: float = 1.0
    """Never split footprints narrower than this (corridors)."""
    cell: float = 0.08
    """Occupancy grid cell."""
    floor_band: float = 0.08
    """Points within this height above the floor mark floor cells."""
    door: float = 0.4
    """Floor connections narrower than this (doorways, about 1 m) are cut before the
    extent is measured, so floor seen through a door does not count."""
    band: Tuple[float, float] = (0.3, 0.7)
    """The cut lies in this fraction of the long axis."""
    min_points: int = 200
    """Rooms with fewer points are left whole."""

    def __post_init__(self) -> None:
        for name in ("max_extent", "min_width", "cell", "floor_band", "door"):
            if not getattr(self, name) > 0:
                raise field_error(f"OpenPlanConfig.{name}", None, f"{getattr(self, name)} must be positive")
        lo, hi = self.band
        if not 0.0 < lo < hi < 1.0:
            raise field_error("OpenPlanConfig.band", None, f"{self.band} must satisfy 0 < lo < hi < 1")


@dataclasses.dataclass(frozen=True)
class OpenPlanSplit:
    """One room's verdict: ``labels[k]`` is the area of point ``k`` (all 0 when not split)."""

    labels: onp.ndarray
    """``(P,)`` int32 area per point."""
    areas: int
    """1 (left whole) or 2 (split)."""
    extent: float
    """Footprint length along its long axis, in floor-to-ceiling heights (nan if unknown)."""
    width: float
    """Footprint width across it, in floor-to-ceiling heights (nan if unknown)."""
    reason: str
    """Why it was or was not split."""
    up: Optional[onp.ndarray] = None
    """``(3,)`` up used (room frame)."""
    cut: Optional[Tuple[onp.ndarray, float]] = None
    """``(axis (3,), offset)``: points with ``p @ axis > offset`` are area 1."""


def _whole(n: int, reason: str, extent: float = float("nan"), width: float = float("nan"),
           up: Optional[onp.ndarray] = None) -> OpenPlanSplit:
    return OpenPlanSplit(onp.zeros(n, onp.int32), 1, extent, width, reason, up)


def _floor_basis(up: onp.ndarray) -> onp.ndarray:
    """``(2, 3)`` orthonormal axes of the floor plane."""
    a = onp.eye(3)[int(onp.argmin(onp.abs(up)))]
    e1 = onp.cross(up, a)
    e1 /= onp.linalg.norm(e1)
    return onp.stack([e1, onp.cross(up, e1)])


def _floor_region(xy: onp.ndarray, cell: float, opening: float) -> Tuple[onp.ndarray, onp.ndarray]:
    """Centres ``(C, 2)`` of the largest closed region of occupied cells, and its grid."""
    lo = xy.min(axis=0)
    ij = onp.floor((xy - lo) / cell).astype(onp.int64)
    grid = onp.zeros(tuple(ij.max(axis=0) + 1), bool)
    grid[ij[:, 0], ij[:, 1]] = True
    grid = ndimage.binary_closing(grid, structure=onp.ones((3, 3), bool), border_value=0) | grid
    grid = ndimage.binary_fill_holes(grid)
    r = max(1, int(onp.ceil(opening / 2)))  # a disc wider than a door: floor seen through doors drops off
    yy, xx = onp.mgrid[-r:r + 1, -r:r + 1]
    opened = ndimage.binary_opening(grid, structure=xx ** 2 + yy ** 2 <= r * r)
    grid = opened if opened.any() else grid
    lab, n = ndimage.label(grid)
    if n > 1:
        sizes = ndimage.sum(onp.ones_like(lab), lab, index=onp.arange(1, n + 1))
        grid = lab == 1 + int(onp.argmax(sizes))
    cells = onp.argwhere(grid)
    return lo + (cells + 0.5) * cell, grid


def _cut_position(s: onp.ndarray, t: onp.ndarray, cell: float, band: Tuple[float, float]) -> float:
    """Offset along ``s`` of the bottleneck / step of the width profile (see module doc)."""
    lo, hi = onp.percentile(s, [1.0, 99.0])
    edges = onp.arange(lo, hi + cell, cell)
    k = onp.clip(onp.searchsorted(edges, s, side="right") - 1, 0, edges.size - 2)
    width = onp.zeros(edges.size - 1)
    for b in range(edges.size - 1):  # occupied width: cells of the slice (gaps count as free)
        width[b] = onp.count_nonzero(k == b)
    width = ndimage.uniform_filter1d(width * cell, size=3, mode="nearest")
    m = width.size
    best, best_cost = (lo + hi) / 2, onp.inf
    for c in range(max(1, int(band[0] * m)), min(m - 1, int(onp.ceil(band[1] * m)))):
        left, right = width[:c], width[c:]
        fit = ((left - left.mean()) ** 2).sum() + ((right - right.mean()) ** 2).sum()
        cost = fit / max(width.var() * m, 1e-12) + width[c] / max(width.max(), 1e-12)
        if cost < best_cost:
            best, best_cost = float(edges[c]), cost
    return best


def split_open_plan(points: onp.ndarray, camera_poses: onp.ndarray,
                    config: OpenPlanConfig = OpenPlanConfig()) -> OpenPlanSplit:
    """Split one room's cloud ``(P, 3)`` (room frame) into areas, from its geometry and
    its camera-to-room Sim3 parameters ``(F, 8)`` (wxyz, xyz, log-scale)."""
    pts = onp.asarray(points, onp.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise field_error("points", None, f"shape {pts.shape}, expected (P, 3)")
    poses = onp.asarray(camera_poses, onp.float64)
    if poses.ndim != 2 or poses.shape[1] != 8:
        raise field_error("camera_poses", None, f"shape {poses.shape}, expected (F, 8)")
    n = pts.shape[0]
    finite = onp.isfinite(pts).all(axis=1)
    if int(finite.sum()) < config.min_points or poses.shape[0] == 0:
        return _whole(n, f"too few points ({int(finite.sum())}) or no cameras")
    room_up = estimate_room_up(pts[finite], poses)
    if room_up is None:
        return _whole(n, "no up direction")
    up = room_up.up
    h = pts[finite] @ up
    floor, ceiling = onp.percentile(h, [2.0, 98.0])
    height = float(ceiling - floor)
    if not height > 0:
        return _whole(n, "flat cloud", up=up)
    basis = _floor_basis(up)
    near = onp.abs(h - floor) < config.floor_band * height
    if int(near.sum()) < config.min_points // 4:
        return _whole(n, f"floor barely seen ({int(near.sum())} points)", up=up)
    xy = pts[finite][near] @ basis.T
    cell = config.cell * height
    cells, _ = _floor_region(xy, cell, config.door / config.cell)
    centre = cells.mean(axis=0)
    _, _, vt = onp.linalg.svd(cells - centre, full_matrices=False)
    st = (cells - centre) @ vt.T
    lo, hi = onp.percentile(st, [1.0, 99.0], axis=0)
    extent, width = float((hi[0] - lo[0]) / height), float((hi[1] - lo[1]) / height)
    if extent <= config.max_extent:
        return _whole(n, f"extent {extent:.2f} H <= {config.max_extent} H", extent, width, up)
    if width <= config.min_width:
        return _whole(n, f"width {width:.2f} H <= {config.min_width} H (corridor)", extent, width, up)
    offset = _cut_position(st[:, 0], st[:, 1], cell, config.band)
    axis = vt[0] @ basis  # (3,) in the room frame
    offset3 = float(offset + centre @ vt[0])
    labels = onp.zeros(n, onp.int32)
    labels[finite] = (pts[finite] @ axis > offset3).astype(onp.int32)
    return OpenPlanSplit(labels, 2, extent, width, f"extent {extent:.2f} H > {config.max_extent} H", up,
                         (axis, offset3))


def order_by_area(points: onp.ndarray, colors: onp.ndarray, camera_poses: onp.ndarray,
                  config: OpenPlanConfig = OpenPlanConfig()
                  ) -> Tuple[onp.ndarray, onp.ndarray, Optional[onp.ndarray]]:
    """:func:`split_open_plan` on a room's cloud ``(P, 3)`` and colours ``(P, 3)``; returns
    ``(points, colors, areas)`` ordered by area (stable), ``areas`` ``(P,)`` int32, or the
    inputs and None when the room is left whole."""
    split = split_open_plan(points, camera_poses, config)
    if split.areas < 2:
        return points, colors, None
    order = onp.argsort(split.labels, kind="stable")
    return onp.asarray(points)[order], onp.asarray(colors)[order], split.labels[order]


@dataclasses.dataclass(frozen=True)
class MapArea:
    """One room of a map's output: a live room, or one area of a room the split divided."""

    room: Any
    """The :class:`~lexisg_jax.mapper.state.RoomRecord` it belongs to."""
    area: int
    """0 for an unsplit room; else the area index (``RoomRecord.areas``)."""
    areas: int
    """How many areas its room has (1: unsplit)."""
    node: int
    """Its node in ``MapResult.scene_graph``."""
    rows: slice
    """Its rows of ``room.points`` / ``room.colors`` (and of ``MapResult.room_points_world(room)``)."""
    objects: onp.ndarray
    """Indices of its objects in ``room.objects``."""

    @property
    def name(self) -> str:
        """``R<id>`` for an unsplit room, ``R<id>a``, ``R<id>b``, ... for its areas."""
        return f"R{self.room.id}" + ("" if self.areas < 2 else chr(ord("a") + self.area))


def map_areas(result: "MapResult") -> List[MapArea]:
    """The rooms of the map's output, in live-room order (a split room's areas in order)."""
    sg = result.scene_graph
    area_of = onp.asarray(sg.room_attrs.area_of)
    live = onp.asarray(sg.rooms.node_mask)
    out: List[MapArea] = []
    for room in result.live_rooms():
        n = room.points.shape[0]
        m = room.objects.count
        if room.areas is None:
            out.append(MapArea(room, 0, 1, room.node, slice(0, n), onp.arange(m)))
            continue
        lab = onp.asarray(room.areas)
        nodes = [room.node] + onp.flatnonzero(live & (area_of == room.node)).tolist()
        starts = onp.searchsorted(lab, onp.arange(len(nodes) + 1))
        where = nearest_area(room.points, lab, onp.asarray(room.objects.poses)[:m, 4:7])
        for a, node in enumerate(nodes):
            out.append(MapArea(room, a, len(nodes), int(node), slice(int(starts[a]), int(starts[a + 1])),
                               onp.flatnonzero(where == a)))
    return out
