"""Triangle-mesh pieces of the world: walls with openings, floors, ceilings, door
frames and furniture composed of boxes, cylinders and spheres (trimesh primitives).

A :class:`Part` is one triangle soup with the labels every face of it carries
(instance id, semantic class, room, material). :func:`structure_parts` builds a
room's shell; :func:`furniture_parts` builds one object from a template in its
local frame (footprint centred on the origin, width along x, depth along y with the
back at ``+y``, standing on ``z = 0``).

Walls are *half walls* inset in each room: the wall between two rooms is two slabs
of ``wall_thickness / 2`` back to back, each textured by its own room. The slab
faces that lie on the room's boundary (the backs, never visible) and the faces at
floor and ceiling height are marked not *exposed*; the ground-truth point cloud
samples exposed faces only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import trimesh

from .floorplan import Connection, FloorPlan, Room
from .groundtruth import class_id
from .textures import DOOR_FRAME_MATERIAL, Material

__all__ = ["FURNITURE", "Part", "door_frame_parts", "furniture_parts", "structure_parts"]

#: Width of a door frame's jambs and head (m) and how far it stands proud of the wall.
FRAME_WIDTH = 0.06
FRAME_PROUD = 0.02


@dataclass
class Part:
    vertices: np.ndarray
    faces: np.ndarray
    instance: int
    class_id: int
    room: int
    material: Material
    exposed: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    """The part's local axes (world from local): the planar texture mapping follows them."""
    uv: Optional[np.ndarray] = None
    """``(F, 2, 4)`` texture mapping of a ``"fit"`` material (None: planar)."""


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_mesh(lo: Sequence[float], hi: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box ``[lo, hi]`` as (vertices, faces)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    return np.asarray(m.vertices) + (lo + hi) / 2, np.asarray(m.faces)


def cylinder_mesh(center_xy: Sequence[float], radius: float, z0: float, z1: float, sections: int = 14):
    m = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=sections)
    v = np.asarray(m.vertices) + np.array([center_xy[0], center_xy[1], (z0 + z1) / 2])
    return v, np.asarray(m.faces)


def sphere_mesh(center: Sequence[float], radii: Sequence[float]):
    m = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    return np.asarray(m.vertices) * np.asarray(radii) + np.asarray(center), np.asarray(m.faces)


def _tag(piece: Tuple[np.ndarray, np.ndarray], tag: str) -> Tuple[np.ndarray, np.ndarray, str]:
    """A piece drawn with the object's ``tag`` material instead of its main one."""
    return piece[0], piece[1], tag


def _merge(pieces: Sequence[Tuple]) -> Tuple[np.ndarray, np.ndarray]:
    verts, faces, off = [], [], 0
    for v, f, *_ in pieces:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _exposed_floor_level(v: np.ndarray, f: np.ndarray, height: float) -> np.ndarray:
    """False for horizontal faces at floor (and ceiling) height: never visible."""
    c = v[f].mean(axis=1)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    horizontal = np.abs(n[:, 2]) > 0.5 * np.linalg.norm(n, axis=1)
    at = (np.abs(c[:, 2]) < 1e-6) | (np.abs(c[:, 2] - height) < 1e-6)
    return ~(horizontal & at)


# --- room shell -----------------------------------------------------------------


def _side_openings(room: Room, conns: Sequence[Connection], axis: int, wall: float):
    out = []
    for c in conns:
        if c.axis == axis and abs(c.wall - wall) < 1e-9:
            out.append(c)
    return sorted(out, key=lambda c: c.lo)


def structure_parts(
    room: Room,
    plan: FloorPlan,
    materials: Dict[str, Material],
    instance_ids: Dict[str, int],
) -> List[Part]:
    """Floor, ceiling and half walls (with openings) of ``room``."""
    H, h = plan.height, plan.wall_thickness / 2
    conns = [c for c in plan.connections if room.id in (c.room_a, c.room_b)]
    rid = room.id
    floor_v = np.array(
        [[room.x0, room.y0, 0], [room.x1, room.y0, 0], [room.x1, room.y1, 0], [room.x0, room.y1, 0]],
        float,
    )
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    parts = [
        Part(floor_v, quad, instance_ids["floor"], class_id("floor"), rid, materials["floor"], np.ones(2, bool)),
        Part(
            floor_v + [0, 0, H], quad, instance_ids["ceiling"], class_id("ceiling"), rid,
            materials["ceiling"], np.ones(2, bool),
        ),
    ]
    pieces: List[Tuple[np.ndarray, np.ndarray]] = []
    # (axis of the wall line, wall coordinate, along-range, slab range across)
    sides = [
        (1, room.y0, (room.x0, room.x1), (room.y0, room.y0 + h)),
        (1, room.y1, (room.x0, room.x1), (room.y1 - h, room.y1)),
        (0, room.x0, (room.y0 + h, room.y1 - h), (room.x0, room.x0 + h)),
        (0, room.x1, (room.y0 + h, room.y1 - h), (room.x1 - h, room.x1)),
    ]
    for axis, wall, (a0, a1), (c0, c1) in sides:
        openings = _side_openings(room, conns, axis, wall)
        cursor = a0
        spans: List[Tuple[float, float, float, float]] = []  # along lo, hi, z lo, z hi
        for c in openings:
            lo, hi = max(c.lo, a0), min(c.hi, a1)
            if lo > cursor:
                spans.append((cursor, lo, 0.0, H))
            if c.top < H:
                spans.append((lo, hi, c.top, H))
            cursor = max(cursor, hi)
        if cursor < a1:
            spans.append((cursor, a1, 0.0, H))
        for s0, s1, z0, z1 in spans:
            if s1 - s0 < 1e-9:
                continue
            if axis == 1:
                pieces.append(box_mesh((s0, c0, z0), (s1, c1, z1)))
            else:
                pieces.append(box_mesh((c0, s0, z0), (c1, s1, z1)))
    v, f = _merge(pieces)
    exposed = _exposed_floor_level(v, f, H)
    # Slab backs lie on the room boundary: hidden.
    c = v[f].mean(axis=1)
    on_x = (np.abs(c[:, 0] - room.x0) < 1e-9) | (np.abs(c[:, 0] - room.x1) < 1e-9)
    on_y = (np.abs(c[:, 1] - room.y0) < 1e-9) | (np.abs(c[:, 1] - room.y1) < 1e-9)
    exposed &= ~(on_x | on_y)
    parts.append(Part(v, f, instance_ids["wall"], class_id("wall"), rid, materials["wall"], exposed))
    return parts


def door_frame_parts(conn: Connection, plan: FloorPlan, instance: int) -> List[Part]:
    """Two jambs and a head filling the edges of a door opening, proud of both walls."""
    t = plan.wall_thickness / 2 + FRAME_PROUD
    fw, top = FRAME_WIDTH, conn.top
    boxes = [
        ((conn.lo, conn.lo + fw), (0.0, top)),
        ((conn.hi - fw, conn.hi), (0.0, top)),
        ((conn.lo + fw, conn.hi - fw), (top - fw, top)),
    ]
    pieces = []
    for (s0, s1), (z0, z1) in boxes:
        if conn.axis == 1:
            pieces.append(box_mesh((s0, conn.wall - t, z0), (s1, conn.wall + t, z1)))
        else:
            pieces.append(box_mesh((conn.wall - t, s0, z0), (conn.wall + t, s1, z1)))
    v, f = _merge(pieces)
    return [
        Part(v, f, instance, class_id("door_frame"), -1, DOOR_FRAME_MATERIAL,
             _exposed_floor_level(v, f, plan.height))
    ]


# --- furniture ------------------------------------------------------------------

Pieces = List[Tuple[np.ndarray, np.ndarray]]


def _table(w: float, d: float, h: float) -> Pieces:
    legs = [
        box_mesh((sx * (w / 2 - 0.05) - 0.025, sy * (d / 2 - 0.05) - 0.025, 0), (sx * (w / 2 - 0.05) + 0.025, sy * (d / 2 - 0.05) + 0.025, h - 0.04))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return [box_mesh((-w / 2, -d / 2, h - 0.04), (w / 2, d / 2, h))] + legs


def _desk(w: float, d: float, h: float) -> Pieces:
    return _table(w, d, h) + [box_mesh((w / 2 - 0.45, -d / 2 + 0.05, 0.1), (w / 2 - 0.05, d / 2 - 0.05, h - 0.04))]


def _chair(w: float, d: float, h: float) -> Pieces:
    seat = 0.46
    legs = [
        box_mesh((sx * (w / 2 - 0.03) - 0.02, sy * (d / 2 - 0.03) - 0.02, 0), (sx * (w / 2 - 0.03) + 0.02, sy * (d / 2 - 0.03) + 0.02, seat))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return legs + [
        box_mesh((-w / 2, -d / 2, seat), (w / 2, d / 2, seat + 0.05)),
        box_mesh((-w / 2, d / 2 - 0.05, seat + 0.05), (w / 2, d / 2, h)),
    ]


def _bed(w: float, d: float, h: float) -> Pieces:
    return [
        box_mesh((-w / 2, -d / 2, 0), (w / 2, d / 2, 0.3)),
        _tag(box_mesh((-w / 2 + 0.03, -d / 2 + 0.03, 0.3), (w / 2 - 0.03, d / 2 - 0.1, 0.5)), "fabric"),
        box_mesh((-w / 2, d / 2 - 0.08, 0), (w / 2, d / 2, h)),
        _tag(box_mesh((-w / 2 + 0.15, d / 2 - 0.55, 0.5), (w / 2 - 0.15, d / 2 - 0.15, 0.62)), "accent"),
    ]


def _sofa(w: float, d: float, h: float) -> Pieces:
    return [
        box_mesh((-w / 2, -d / 2, 0), (w / 2, d / 2, 0.42)),
        box_mesh((-w / 2, d / 2 - 0.2, 0.42), (w / 2, d / 2, h)),
        box_mesh((-w / 2, -d / 2, 0.42), (-w / 2 + 0.18, d / 2 - 0.2, 0.62)),
        box_mesh((w / 2 - 0.18, -d / 2, 0.42), (w / 2, d / 2 - 0.2, 0.62)),
        _tag(box_mesh((-w / 4 - 0.2, d / 2 - 0.35, 0.42), (-w / 4 + 0.2, d / 2 - 0.2, 0.78)), "accent"),
        _tag(box_mesh((w / 4 - 0.2, d / 2 - 0.35, 0.42), (w / 4 + 0.2, d / 2 - 0.2, 0.78)), "accent"),
    ]


def _cabinet(w: float, d: float, h: float) -> Pieces:
    return [
        box_mesh((-w / 2, -d / 2 + 0.02, 0), (w / 2, d / 2, h)),
        box_mesh((-w / 2 + 0.02, -d / 2, 0.05), (-0.01, -d / 2 + 0.02, h - 0.05)),
        box_mesh((0.01, -d / 2, 0.05), (w / 2 - 0.02, -d / 2 + 0.02, h - 0.05)),
    ]


def _shelf(w: float, d: float, h: float) -> Pieces:
    out = [
        box_mesh((-w / 2, -d / 2, 0), (-w / 2 + 0.03, d / 2, h)),
        box_mesh((w / 2 - 0.03, -d / 2, 0), (w / 2, d / 2, h)),
        box_mesh((-w / 2, d / 2 - 0.02, 0), (w / 2, d / 2, h)),
    ]
    levels = np.linspace(0.05, h - 0.03, 5)
    for z in levels:
        out.append(box_mesh((-w / 2 + 0.03, -d / 2, z - 0.015), (w / 2 - 0.03, d / 2 - 0.02, z + 0.015)))
    for z0, z1 in zip(levels[:-1], levels[1:]):  # a row of books on every shelf
        top = z0 + 0.015 + 0.85 * (z1 - z0 - 0.03)
        out.append(_tag(box_mesh((-w / 2 + 0.04, -d / 2 + 0.03, z0 + 0.015), (w / 2 - 0.04, d / 2 - 0.03, top)), "books"))
    return out


def _plant(w: float, d: float, h: float) -> Pieces:
    r = min(w, d) / 2
    return [
        cylinder_mesh((0, 0), 0.45 * r, 0.0, 0.35),
        _tag(sphere_mesh((0, 0, 0.35 + (h - 0.35) / 2), (r, r, (h - 0.35) / 2)), "leaves"),
    ]


def _toilet(w: float, d: float, h: float) -> Pieces:
    return [
        cylinder_mesh((0, -0.05), min(w, d) / 2 - 0.02, 0.0, 0.42),
        box_mesh((-w / 2, d / 2 - 0.2, 0), (w / 2, d / 2, h)),
    ]


def _sink(w: float, d: float, h: float) -> Pieces:
    return [
        box_mesh((-w / 2, -d / 2, 0), (w / 2, d / 2, h - 0.1)),
        box_mesh((-w / 2 + 0.05, -d / 2 + 0.05, h - 0.1), (w / 2 - 0.05, d / 2 - 0.05, h)),
        box_mesh((-w / 2, d / 2 - 0.03, h), (w / 2, d / 2, h + 0.5)),
    ]


def _tv(w: float, d: float, h: float) -> Pieces:
    return [
        box_mesh((-w / 2, -d / 2, 0), (w / 2, d / 2, 0.5)),
        box_mesh((-w / 2 + 0.05, d / 2 - 0.08, 0.55), (w / 2 - 0.05, d / 2 - 0.03, h)),
        _tag(box_mesh((-w / 2 + 0.08, d / 2 - 0.085, 0.58), (w / 2 - 0.08, d / 2 - 0.08, h - 0.03)), "screen"),
        box_mesh((-0.05, d / 2 - 0.08, 0.5), (0.05, d / 2 - 0.03, 0.55)),
    ]


def _lamp(w: float, d: float, h: float) -> Pieces:
    r = min(w, d) / 2
    return [
        cylinder_mesh((0, 0), r * 0.8, 0.0, 0.03),
        cylinder_mesh((0, 0), 0.02, 0.03, h - 0.3, sections=8),
        _tag(cylinder_mesh((0, 0), r, h - 0.3, h), "fabric"),
    ]


#: label -> template(width, depth, height) building the pieces in the local frame.
FURNITURE: Dict[str, Callable[[float, float, float], Pieces]] = {
    "table": _table,
    "desk": _desk,
    "chair": _chair,
    "bed": _bed,
    "sofa": _sofa,
    "cabinet": _cabinet,
    "shelf": _shelf,
    "plant": _plant,
    "toilet": _toilet,
    "sink": _sink,
    "tv": _tv,
    "lamp": _lamp,
}


def _book(w: float, d: float, h: float) -> Pieces:
    return [_tag(box_mesh((-w / 2, -d / 2, 0), (w / 2, d / 2, h)), "books")]


def _cup(w: float, d: float, h: float) -> Pieces:
    return [cylinder_mesh((0, 0), min(w, d) / 2, 0.0, h, sections=12)]


def _box(w: float, d: float, h: float) -> Pieces:
    return [box_mesh((-w / 2, -d / 2, 0), (w / 2, d / 2, h))]


FURNITURE.update({"book": _book, "cup": _cup, "box": _box})


def furniture_parts(
    label: str,
    size: Tuple[float, float, float],
    center_xy: Sequence[float],
    yaw: float,
    instance: int,
    room: int,
    materials: Dict[str, Material],
    height: float,
    base: float = 0.0,
) -> Tuple[List[Part], np.ndarray, np.ndarray]:
    """One object standing at height ``base``; returns its parts (one per material
    tag: ``materials["main"]`` and any tagged pieces) and its local bounds ``(lo, hi)``."""
    pieces = FURNITURE[label](*size)
    v, f = _merge(pieces)
    lo, hi = v.min(axis=0), v.max(axis=0)
    R = _rz(yaw)
    shift = np.array([center_xy[0], center_xy[1], base])
    groups: Dict[str, list] = {}
    for p in pieces:
        groups.setdefault(p[2] if len(p) > 2 else "main", []).append(p)
    parts = []
    for tag, group in groups.items():
        gv, gf = _merge(group)
        wv = gv @ R.T + shift
        mat = materials.get(tag, materials["main"])
        parts.append(Part(wv, gf, instance, class_id(label), room, mat, _exposed_floor_level(wv, gf, height), R))
    lo = lo + np.array([0, 0, base])
    hi = hi + np.array([0, 0, base])
    return parts, lo, hi
