"""Things on the walls, on the floor and on the furniture: pictures, posters, windows,
rugs and clutter (books, cups, boxes, small plants), each a labelled object.

Pictures and posters are a frame (a thin box) and a canvas quad that shows one
catalogue image once (``"fit"`` mapping); windows are a painted frame with a
mullion cross around an outdoor view; rugs are a thin slab on the floor; clutter
stands on the tops of tables, desks and low cabinets. Everything is placed by
rejection sampling inside the room, clear of the openings, of the furniture and of
each other; the same seed gives the same decor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence, Tuple

import numpy as np

from .floorplan import FloorPlan, Room
from .groundtruth import class_id
from .meshes import Part, box_mesh, _exposed_floor_level
from .textures import Material, fit_uv

__all__ = ["Decor", "WallSpot", "clutter_spots", "rug_part", "wall_decor_parts", "wall_spots"]

_QUAD = np.array([[0, 1, 2], [0, 2, 3]])


@dataclass(frozen=True)
class WallSpot:
    """A free rectangle on the inner face of a wall: ``center`` (3,), ``right`` /
    ``inward`` unit vectors (as seen from inside the room), width and height (m)."""

    center: np.ndarray
    right: np.ndarray
    inward: np.ndarray
    width: float
    height: float


@dataclass
class Decor:
    """One decor object: its parts, label, and world-axis bounds ``(lo, hi)``."""

    label: str
    parts: List[Part]
    lo: np.ndarray
    hi: np.ndarray
    rotation: np.ndarray


def _sides(room: Room, plan: FloorPlan):
    """(axis of the wall line, inner face coordinate, inward normal, along range)."""
    h = plan.wall_thickness / 2
    return [
        (1, room.y0 + h, np.array([0.0, 1.0, 0.0]), (room.x0 + h, room.x1 - h), room.y0),
        (1, room.y1 - h, np.array([0.0, -1.0, 0.0]), (room.x0 + h, room.x1 - h), room.y1),
        (0, room.x0 + h, np.array([1.0, 0.0, 0.0]), (room.y0 + h, room.y1 - h), room.x0),
        (0, room.x1 - h, np.array([-1.0, 0.0, 0.0]), (room.y0 + h, room.y1 - h), room.x1),
    ]


def _aabb_overlap(lo1, hi1, lo2, hi2) -> bool:
    return bool(np.all(lo1 < hi2) and np.all(lo2 < hi1))


def wall_spots(rng: np.random.Generator, plan: FloorPlan, room: Room, sizes: Sequence[Tuple[float, float, float]],
               blockers: List[Tuple[np.ndarray, np.ndarray]]) -> List[WallSpot]:
    """Free wall rectangles for ``sizes`` = (width, height, centre height) each, clear
    of the openings (0.2 m), of ``blockers`` (AABBs, grown in place) and each other."""
    sides = _sides(room, plan)
    conns = [c for c in plan.connections if room.id in (c.room_a, c.room_b)]
    out: List[WallSpot] = []
    for w, hgt, zc in sizes:
        for _ in range(30):
            axis, coord, inward, (a0, a1), line = sides[int(rng.integers(4))]
            if a1 - a0 < w + 0.4:
                continue
            s = float(rng.uniform(a0 + w / 2 + 0.15, a1 - w / 2 - 0.15))
            if any(c.axis == axis and abs(c.wall - line) < 1e-9 and c.lo - 0.2 < s + w / 2 and s - w / 2 < c.hi + 0.2
                   for c in conns):
                continue
            center = np.array([s, coord, zc]) if axis == 1 else np.array([coord, s, zc])
            right = np.cross(-inward, [0.0, 0.0, 1.0])
            half = np.abs(right) * w / 2 + np.abs(inward) * 0.06 + np.array([0, 0, hgt / 2])
            lo, hi = center - half + inward * 0.06, center + half + inward * 0.06
            if any(_aabb_overlap(lo, hi, blo, bhi) for blo, bhi in blockers):
                continue
            blockers.append((lo - 0.05, hi + 0.05))
            out.append(WallSpot(center, right, inward, w, hgt))
            break
    return out


def _quad(center: np.ndarray, right: np.ndarray, up: np.ndarray, w: float, h: float) -> np.ndarray:
    c, r, u = center, right * w / 2, up * h / 2
    return np.array([c - r + u, c - r - u, c + r - u, c + r + u])


def wall_decor_parts(spot: WallSpot, label: str, canvas: Material, frame: Material, instance: int,
                     room: int, height: float, size: int) -> Decor:
    """A framed picture / poster or a window at ``spot``."""
    up = np.array([0.0, 0.0, 1.0])
    R = np.stack([spot.right, -spot.inward, up], axis=1)  # local x right, y into the wall
    depth = 0.025 if label != "window" else 0.04
    border = 0.03 if label != "window" else 0.06
    w, h = spot.width, spot.height
    c = spot.center
    pieces = []

    def bar(cx: float, cz: float, bw: float, bh: float, d: float):
        """A box in the spot's frame: x right, y proud of the wall, z up."""
        v, f = box_mesh((cx - bw / 2, 0.0, cz - bh / 2), (cx + bw / 2, d, cz + bh / 2))
        world = c + v[:, 0:1] * spot.right + v[:, 1:2] * spot.inward + v[:, 2:3] * up
        return world, f[:, ::-1]  # (right, inward, up) is left-handed: keep normals outward

    # frame: four bars proud of the wall by `depth`
    pieces.append(bar(0.0, h / 2 + border / 2, w + 2 * border, border, depth))
    pieces.append(bar(0.0, -h / 2 - border / 2, w + 2 * border, border, depth))
    pieces.append(bar(-w / 2 - border / 2, 0.0, border, h, depth))
    pieces.append(bar(w / 2 + border / 2, 0.0, border, h, depth))
    if label == "window":
        pieces.append(bar(0.0, 0.0, w, 0.03, depth * 0.7))
        pieces.append(bar(0.0, 0.0, 0.03, h, depth * 0.7))
    verts, faces, off = [], [], 0
    for v, f in pieces:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    fv, ff = np.concatenate(verts), np.concatenate(faces)
    cid = class_id(label)
    frame_part = Part(fv, ff, instance, cid, room, frame, _exposed_floor_level(fv, ff, height), R)
    # canvas: a quad 5 mm proud of the wall (behind the frame's front)
    qc = c + spot.inward * 0.005
    qv = _quad(qc, spot.right, up, w, h)
    # faces wound so the normal points into the room
    n = np.cross(qv[1] - qv[0], qv[2] - qv[0])
    qf = _QUAD if n @ spot.inward > 0 else _QUAD[:, ::-1]
    uv = fit_uv(2, qv[0], qv[3] - qv[0], qv[1] - qv[0], size)
    canvas_part = Part(qv, qf, instance, cid, room, canvas, np.ones(2, bool), R, uv)
    allv = np.concatenate([fv, qv])
    return Decor(label, [frame_part, canvas_part], allv.min(axis=0), allv.max(axis=0), R)


def rug_part(rng: np.random.Generator, plan: FloorPlan, room: Room, material: Material, instance: int,
             size: int) -> Decor:
    """A rug near the middle of the room (a 1 cm slab)."""
    h = plan.wall_thickness / 2
    W, D = room.x1 - room.x0 - 2 * h, room.y1 - room.y0 - 2 * h
    w, d = float(rng.uniform(0.4, 0.6)) * W, float(rng.uniform(0.4, 0.6)) * D
    cx = float(rng.uniform(room.x0 + h + w / 2 + 0.2, room.x1 - h - w / 2 - 0.2)) if W > w + 0.4 else room.center[0]
    cy = float(rng.uniform(room.y0 + h + d / 2 + 0.2, room.y1 - h - d / 2 - 0.2)) if D > d + 0.4 else room.center[1]
    v, f = box_mesh((cx - w / 2, cy - d / 2, 0.0), (cx + w / 2, cy + d / 2, 0.01))
    uv = fit_uv(len(f), (cx - w / 2, cy - d / 2, 0.01), (w, 0, 0), (0, d, 0), size)
    part = Part(v, f, instance, class_id("rug"), room.id, material, _exposed_floor_level(v, f, plan.height),
                np.eye(3), uv)
    return Decor("rug", [part], v.min(axis=0), v.max(axis=0), np.eye(3))


#: Clutter kinds: label -> ((w0, w1), (d0, d1), (h0, h1)).
CLUTTER = {
    "book": ((0.15, 0.24), (0.2, 0.3), (0.03, 0.09)),
    "cup": ((0.08, 0.1), (0.08, 0.1), (0.09, 0.12)),
    "box": ((0.15, 0.35), (0.15, 0.3), (0.1, 0.25)),
    "plant": ((0.2, 0.28), (0.2, 0.28), (0.45, 0.6)),
}

#: Furniture whose top holds clutter.
SURFACES = {"table": 3, "desk": 3, "cabinet": 2}


def clutter_spots(rng: np.random.Generator, label: str, size: Tuple[float, float, float], center: np.ndarray,
                  yaw: float) -> List[Tuple[str, Tuple[float, float, float], np.ndarray, float, float]]:
    """Clutter on top of one piece of furniture: (label, size, centre xy, yaw, base z)."""
    w, d, h = size
    if label not in SURFACES or (label == "cabinet" and h > 1.3):
        return []
    out = []
    taken: List[Tuple[np.ndarray, float]] = []
    c, s = np.cos(yaw), np.sin(yaw)
    for _ in range(int(rng.integers(1, SURFACES[label] + 1))):
        kind = str(rng.choice(list(CLUTTER)))
        (w0, w1), (d0, d1), (h0, h1) = CLUTTER[kind]
        cw, cd, ch = float(rng.uniform(w0, w1)), float(rng.uniform(d0, d1)), float(rng.uniform(h0, h1))
        r = 0.5 * np.hypot(cw, cd)
        if w < 2 * r + 0.1 or d < 2 * r + 0.1:
            continue
        for _ in range(10):
            local = np.array([rng.uniform(-w / 2 + r + 0.05, w / 2 - r - 0.05), rng.uniform(-d / 2 + r + 0.05, d / 2 - r - 0.05)])
            if all(np.linalg.norm(local - p) > r + q + 0.02 for p, q in taken):
                taken.append((local, r))
                xy = center + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
                out.append((kind, (cw, cd, ch), xy, float(yaw + rng.uniform(-0.6, 0.6)), float(h)))
                break
    return out
