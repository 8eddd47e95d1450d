"""A synthetic world: a floor plan turned into one labelled triangle mesh.

:func:`make_world` draws a :class:`~lexisg_jax.synthetic.floorplan.FloorPlan`, the
rooms' materials and furniture from one seed and assembles everything into a single
:class:`trimesh.Trimesh` (``process=False``: face order is the order the parts were
built) with per-face labels: instance id, semantic class, room, material and
whether the face is exposed (can be seen). Instance ids start at 1 (0 = nothing);
every room's floor, walls and ceiling, every door frame and every object has one.

Furniture is placed by rejection sampling: against a wall or free-standing, never
overlapping other furniture and never inside the *clear lanes* the walkthrough uses
(a disc around each room's hub and the straight lanes from the hub to each opening),
so the camera never passes through furniture.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
import trimesh

from ..errors import field_error

from .floorplan import FloorPlan, FloorPlanConfig, Room, generate_floorplan
from .groundtruth import CLASS_NAMES, InstanceInfo, OrientedBox, class_id
from .decor import clutter_spots, rug_part, wall_decor_parts, wall_spots
from .materials import RoomLight, decor_images, object_materials, room_light, room_materials
from .meshes import Part, door_frame_parts, furniture_parts, structure_parts
from .textures import TEXTURE_SIZE, Material, TextureAtlas, face_uv

__all__ = ["FURNISHING", "World", "WorldConfig", "make_world"]

#: Room kind -> furniture: (label, (w0, w1), (d0, d1), height, placement).
FURNISHING: Dict[str, List[Tuple[str, Tuple[float, float], Tuple[float, float], float, str]]] = {
    "bedroom": [("bed", (1.4, 1.8), (2.0, 2.1), 1.0, "wall"), ("cabinet", (0.45, 0.5), (0.4, 0.45), 0.55, "wall"),
                ("cabinet", (1.0, 1.6), (0.55, 0.6), 2.0, "wall"), ("plant", (0.5, 0.6), (0.5, 0.6), 1.1, "wall"),
                ("lamp", (0.4, 0.4), (0.4, 0.4), 1.6, "wall")],
    "bathroom": [("toilet", (0.4, 0.45), (0.65, 0.7), 0.8, "wall"), ("sink", (0.6, 0.8), (0.45, 0.5), 0.85, "wall"),
                 ("cabinet", (0.4, 0.6), (0.3, 0.35), 1.8, "wall")],
    "restroom": [("toilet", (0.4, 0.45), (0.65, 0.7), 0.8, "wall"), ("toilet", (0.4, 0.45), (0.65, 0.7), 0.8, "wall"),
                 ("sink", (0.6, 0.8), (0.45, 0.5), 0.85, "wall"), ("sink", (0.6, 0.8), (0.45, 0.5), 0.85, "wall")],
    "kitchen": [("cabinet", (1.6, 2.4), (0.6, 0.6), 0.9, "wall"), ("cabinet", (1.0, 1.6), (0.6, 0.6), 0.9, "wall"),
                ("cabinet", (0.6, 0.7), (0.65, 0.7), 1.9, "wall"), ("table", (0.8, 1.2), (0.7, 0.8), 0.75, "free"),
                ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table"), ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table")],
    "kitchenette": [("cabinet", (1.6, 2.4), (0.6, 0.6), 0.9, "wall"), ("table", (0.8, 1.2), (0.7, 0.8), 0.75, "free"),
                    ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table"), ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table"),
                    ("plant", (0.5, 0.6), (0.5, 0.6), 1.2, "wall")],
    "living_room": [("sofa", (1.8, 2.4), (0.85, 0.95), 0.85, "wall"), ("table", (0.9, 1.2), (0.5, 0.6), 0.45, "free"),
                    ("tv", (1.2, 1.5), (0.4, 0.45), 1.2, "wall"), ("shelf", (0.8, 1.2), (0.35, 0.4), 1.9, "wall"),
                    ("plant", (0.5, 0.7), (0.5, 0.7), 1.3, "wall"), ("lamp", (0.4, 0.45), (0.4, 0.45), 1.7, "wall"),
                    ("sofa", (0.9, 1.0), (0.85, 0.9), 0.85, "wall")],
    "dining_room": [("table", (1.4, 1.8), (0.9, 1.0), 0.75, "free"), ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table"),
                    ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table"), ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table"),
                    ("chair", (0.42, 0.45), (0.42, 0.45), 0.9, "near_table"), ("cabinet", (1.2, 1.6), (0.45, 0.5), 0.9, "wall"),
                    ("plant", (0.5, 0.6), (0.5, 0.6), 1.2, "wall")],
    "study": [("desk", (1.2, 1.4), (0.6, 0.7), 0.75, "wall"), ("chair", (0.45, 0.5), (0.45, 0.5), 1.0, "near_table"),
              ("shelf", (0.8, 1.0), (0.3, 0.35), 1.9, "wall"), ("plant", (0.4, 0.5), (0.4, 0.5), 1.0, "wall")],
    "office": [("desk", (1.4, 1.6), (0.7, 0.8), 0.75, "wall"), ("chair", (0.5, 0.55), (0.5, 0.55), 1.0, "near_table"),
               ("desk", (1.4, 1.6), (0.7, 0.8), 0.75, "wall"), ("chair", (0.5, 0.55), (0.5, 0.55), 1.0, "near_table"),
               ("cabinet", (0.8, 1.0), (0.45, 0.5), 1.2, "wall"), ("shelf", (0.8, 1.0), (0.35, 0.4), 1.9, "wall"),
               ("plant", (0.5, 0.6), (0.5, 0.6), 1.3, "wall")],
    "meeting_room": [("table", (2.4, 3.2), (1.1, 1.3), 0.75, "free")]
    + [("chair", (0.5, 0.55), (0.5, 0.55), 1.0, "near_table")] * 6
    + [("tv", (1.5, 1.8), (0.4, 0.45), 1.4, "wall"), ("plant", (0.5, 0.7), (0.5, 0.7), 1.4, "wall"),
       ("cabinet", (1.2, 1.6), (0.45, 0.5), 0.9, "wall")],
    "lounge": [("sofa", (1.8, 2.4), (0.85, 0.95), 0.85, "wall"), ("sofa", (1.8, 2.4), (0.85, 0.95), 0.85, "wall"),
               ("table", (0.9, 1.2), (0.5, 0.6), 0.45, "free"), ("plant", (0.5, 0.7), (0.5, 0.7), 1.3, "wall"),
               ("plant", (0.5, 0.7), (0.5, 0.7), 1.3, "wall")],
    "storage": [("shelf", (0.8, 1.2), (0.35, 0.45), 1.9, "wall"), ("shelf", (0.8, 1.2), (0.35, 0.45), 1.9, "wall"),
                ("cabinet", (0.6, 0.9), (0.45, 0.5), 1.2, "wall")],
    "corridor": [],
}

#: Walkthrough clearance: camera lanes keep furniture this far away (m).
LANE_CLEARANCE = 0.5
HUB_CLEARANCE = 0.65
#: How far into a room the walkthrough's approach point lies from an opening (m).
APPROACH_DISTANCE = 0.9
#: The walkthrough keeps the camera this far from a room's walls (inner faces), except
#: when it passes a door and in corridors (m).
WALL_CLEARANCE = 0.8


def approach(plan: FloorPlan, room: Room, conn) -> np.ndarray:
    """Walkthrough point inside ``room`` in front of opening ``conn``, ``(2,)``: at
    ``APPROACH_DISTANCE`` from the wall line, moved along the wall (if needed) to
    keep ``WALL_CLEARANCE`` from the side walls (rooms too narrow: their centre line)."""
    p = conn.center - conn.normal_from(room.id) * APPROACH_DISTANCE
    if room.is_corridor:
        return p
    h = plan.wall_thickness / 2
    lo = np.array([room.x0, room.y0]) + h + WALL_CLEARANCE
    hi = np.array([room.x1, room.y1]) - h - WALL_CLEARANCE
    return np.where(lo <= hi, np.clip(p, lo, hi), (np.array([room.x0, room.y0]) + [room.x1, room.y1]) / 2)


@dataclass(frozen=True)
class WorldConfig:
    """Seed and parameters of :func:`make_world`."""

    seed: int = 0
    plan: FloorPlanConfig = field(default_factory=FloorPlanConfig)
    furniture: bool = True
    decor: bool = True
    """Pictures, posters, windows, rugs and clutter (books, cups, boxes, small plants)."""
    texture_size: int = TEXTURE_SIZE
    """Texels per side of every texture (a power of two; 256 for quick tests)."""


@dataclass
class World:
    """The labelled scene mesh and its ground truth (built by :func:`make_world`)."""

    config: WorldConfig
    plan: FloorPlan
    mesh: trimesh.Trimesh
    face_instance: np.ndarray  # (F,) int32
    face_class: np.ndarray  # (F,) uint8
    face_room: np.ndarray  # (F,) int16, -1 for door frames
    face_exposed: np.ndarray  # (F,) bool
    face_texture: np.ndarray  # (F,) int32 index into ``atlas``
    face_uv: np.ndarray  # (F, 2, 4) float32 texture mapping (level-0 texels)
    face_tint: np.ndarray  # (F, 3) float32 colour multiplier
    face_density: np.ndarray  # (F,) float32 texels per metre
    atlas: TextureAtlas
    lights: Tuple[RoomLight, ...]  # one per room
    instances: Dict[int, InstanceInfo]
    hubs: np.ndarray  # (R, 2) walkthrough hub of each room

    def albedo(self, points: np.ndarray, faces: np.ndarray, footprint: Optional[np.ndarray] = None) -> np.ndarray:
        """Texture colour ``(N, 3)`` float32 in ``[0, 1]`` (unlit) of points on ``faces``."""
        p = np.asarray(points, np.float32)
        M = self.face_uv[faces]
        u = M[:, 0, 0] * p[:, 0] + M[:, 0, 1] * p[:, 1] + M[:, 0, 2] * p[:, 2] + M[:, 0, 3]
        v = M[:, 1, 0] * p[:, 0] + M[:, 1, 1] * p[:, 1] + M[:, 1, 2] * p[:, 2] + M[:, 1, 3]
        fp = None if footprint is None else footprint * self.face_density[faces]
        tex = self.atlas.sample(self.face_texture[faces], u, v, fp)
        return tex * np.float32(1 / 255) * self.face_tint[faces]

    @property
    def class_names(self) -> Tuple[str, ...]:
        return CLASS_NAMES

    def objects(self) -> List[InstanceInfo]:
        """Object instances (not floors, walls, ceilings or door frames)."""
        return [i for i in self.instances.values() if i.is_object]

    def approach_point(self, conn_id: int, room_id: int) -> np.ndarray:
        """The walkthrough's point inside ``room_id`` in front of the opening (:func:`approach`)."""
        return approach(self.plan, self.plan.rooms[room_id], self.plan.connections[conn_id])

    def sample_point_cloud(
        self, count: int, seed: int = 0
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Area-uniform samples of the exposed surfaces (a laser-scan stand-in).

        Returns points ``(N, 3)``, instance ids ``(N,)``, class ids ``(N,)`` and
        RGBA colours ``(N, 4)`` uint8 (texture albedo, unlit).
        """
        faces = np.flatnonzero(self.face_exposed)
        sub = self.mesh.submesh([faces], append=True)
        pts, idx = trimesh.sample.sample_surface(sub, count, seed=seed)
        src = faces[idx]
        pts = np.asarray(pts, dtype=np.float64)
        rgb = self.albedo(pts, src, np.full(len(src), 0.01))
        rgba = np.concatenate([np.rint(np.clip(rgb, 0, 1) * 255), np.full((len(src), 1), 255)], axis=1)
        return pts, self.face_instance[src], self.face_class[src], rgba.astype(np.uint8)

    def ground_truth_json(self) -> Tuple[dict, dict, dict]:
        """``(rooms.json, objects.json, meta source)`` records of the dataset format."""
        plan = self.plan
        rooms = {
            "rooms": [
                {"id": r.id, "name": r.name, "kind": r.kind,
                 "boxes": [r.box(plan.height).to_json()]}
                for r in plan.rooms
            ],
            "connections": [
                {"id": c.id, "room_a": c.room_a, "room_b": c.room_b, "kind": c.kind,
                 "center": [float(v) for v in c.center], "width": c.width, "top": c.top,
                 "normal": list(c.normal)}
                for c in plan.connections
            ],
            "room_boxes": {str(k): [b.to_json() for b in v] for k, v in plan.room_boxes().items()},
        }
        objects = {
            "instances": [
                {"id": i.id, "label": i.label, "class_id": i.class_id, "room_id": i.room_id,
                 "box": i.box.to_json()}
                for i in self.instances.values()
            ]
        }
        source = {"generator": "lexisg_jax.synthetic", "world_config": dataclasses.asdict(self.config)}
        return rooms, objects, source


def _segment_box_distance(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance (floor plane) between segment ``ab`` and the box ``[lo, hi]`` (sampled)."""
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.05)) + 1)
    pts = a + (b - a) * np.linspace(0, 1, n)[:, None]
    d = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    return float(np.sqrt((d**2).sum(axis=1)).min())


def _rects_overlap(c1: np.ndarray, size1: Tuple[float, float], yaw1: float,
                   c2: np.ndarray, size2: Tuple[float, float], yaw2: float, margin: float) -> bool:
    """Do two rotated floor rectangles (centre, (w, d), yaw), each grown by ``margin``
    on every side, overlap? (Separating-axis test.)"""
    axes1 = np.array([[np.cos(yaw1), np.sin(yaw1)], [-np.sin(yaw1), np.cos(yaw1)]])
    axes2 = np.array([[np.cos(yaw2), np.sin(yaw2)], [-np.sin(yaw2), np.cos(yaw2)]])
    h1 = np.asarray(size1) / 2 + margin
    h2 = np.asarray(size2) / 2 + margin
    d = np.asarray(c2) - np.asarray(c1)
    for axis in np.concatenate([axes1, axes2]):
        r1 = np.abs(axes1 @ axis) @ h1
        r2 = np.abs(axes2 @ axis) @ h2
        if abs(d @ axis) > r1 + r2:
            return False
    return True


def _approaches(plan: FloorPlan, room: Room) -> List[Tuple[np.ndarray, np.ndarray]]:
    """(opening centre, approach point) of every opening of ``room``."""
    return [
        (c.center, approach(plan, room, c))
        for _, c in plan.neighbours(room.id)
    ]


def _find_hub(plan: FloorPlan, room: Room, boxes: List[Tuple[np.ndarray, np.ndarray]]) -> Optional[np.ndarray]:
    """A point with ``HUB_CLEARANCE`` from all furniture, reachable from every approach
    point along a straight lane with ``LANE_CLEARANCE``; closest to the room centre."""
    if room.is_corridor:
        return room.center
    h = plan.wall_thickness / 2
    m = h + max(HUB_CLEARANCE, WALL_CLEARANCE)
    xs = np.arange(room.x0 + m, room.x1 - m + 1e-9, 0.1)
    ys = np.arange(room.y0 + m, room.y1 - m + 1e-9, 0.1)
    if len(xs) == 0:
        xs = np.array([room.center[0]])
    if len(ys) == 0:
        ys = np.array([room.center[1]])
    cand = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    cand = cand[np.argsort(np.linalg.norm(cand - room.center, axis=1), kind="stable")]
    if not boxes:
        return cand[0]
    lo = np.array([b[0] for b in boxes])[None, None]  # (1, 1, B, 2)
    hi = np.array([b[1] for b in boxes])[None, None]

    def dist(pts: np.ndarray) -> np.ndarray:  # (C, S, 2) -> (C,) nearest box distance
        d = np.maximum(np.maximum(lo - pts[:, :, None], pts[:, :, None] - hi), 0.0)
        return np.sqrt((d**2).sum(-1)).min(axis=(1, 2))

    ok = dist(cand[:, None]) >= HUB_CLEARANCE
    for _, appr in _approaches(plan, room):
        idx = np.flatnonzero(ok)
        if not len(idx):
            break
        n = int(np.ceil(np.linalg.norm(cand[idx] - appr, axis=1).max() / 0.05)) + 1
        t = np.linspace(0.0, 1.0, max(n, 2))[None, :, None]
        seg = appr[None, None] + (cand[idx][:, None] - appr[None, None]) * t  # sampled lanes
        ok[idx] &= dist(seg) >= LANE_CLEARANCE
    hit = np.flatnonzero(ok)
    return cand[hit[0]] if len(hit) else None


def _place_furniture(rng: np.random.Generator, plan: FloorPlan, room: Room):
    """Yield (label, size, center, yaw) of the furniture of ``room``."""
    h = plan.wall_thickness / 2 + 0.01
    inner_lo = np.array([room.x0 + h, room.y0 + h])
    inner_hi = np.array([room.x1 - h, room.y1 - h])
    lanes = [(c, a, LANE_CLEARANCE) for c, a in _approaches(plan, room)]
    placed: List[Tuple[np.ndarray, np.ndarray, str, np.ndarray, float, Tuple[float, float]]] = []
    out = []
    for label, (w0, w1), (d0, d1), height, mode in FURNISHING[room.kind]:
        w, d = float(rng.uniform(w0, w1)), float(rng.uniform(d0, d1))
        for _ in range(40):
            if mode == "wall":
                side = int(rng.integers(4))
                yaw = [np.pi, 0.0, np.pi / 2, -np.pi / 2][side]
                if side < 2:
                    x = float(rng.uniform(inner_lo[0] + w / 2, inner_hi[0] - w / 2)) if inner_hi[0] - inner_lo[0] > w else None
                    y = inner_lo[1] + d / 2 if side == 0 else inner_hi[1] - d / 2
                else:
                    y = float(rng.uniform(inner_lo[1] + w / 2, inner_hi[1] - w / 2)) if inner_hi[1] - inner_lo[1] > w else None
                    x = inner_lo[0] + d / 2 if side == 2 else inner_hi[0] - d / 2
                if x is None or y is None:
                    continue
                center = np.array([x, y])
            elif mode == "near_table":
                tables = [p for p in placed if p[2] in ("table", "desk")]
                if not tables:
                    break
                tlo, thi, _, tc, tyaw, (tw, td) = tables[int(rng.integers(len(tables)))]
                side = int(rng.integers(4))
                gap = 0.12
                local = [np.array([0, -td / 2 - d / 2 - gap]), np.array([0, td / 2 + d / 2 + gap]),
                         np.array([-tw / 2 - d / 2 - gap, 0]), np.array([tw / 2 + d / 2 + gap, 0])][side]
                local[0 if side < 2 else 1] += float(rng.uniform(-0.35, 0.35)) * (tw if side < 2 else td) / 2
                c, s = np.cos(tyaw), np.sin(tyaw)
                center = tc + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
                # The chair's back faces away from the table.
                yaw = tyaw + [np.pi, 0.0, np.pi / 2, -np.pi / 2][side] + np.pi
            else:
                yaw = float(rng.integers(4)) * np.pi / 2 + float(rng.uniform(-0.25, 0.25))
                center = rng.uniform(inner_lo + 0.3, inner_hi - 0.3)
            c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
            half = np.array([c * w / 2 + s * d / 2, s * w / 2 + c * d / 2])
            if np.any(center - half < inner_lo - 1e-6) or np.any(center + half > inner_hi + 1e-6):
                continue
            lo, hi = center - half - 0.03, center + half + 0.03
            if any(_rects_overlap(center, (w, d), yaw, p[3], p[5], p[4], margin=0.05) for p in placed):
                continue
            if any(_segment_box_distance(a, b, lo, hi) < r for a, b, r in lanes):
                continue
            placed.append((lo, hi, label, center, float(yaw), (w, d)))
            out.append((label, (w, d, height), center, float(yaw)))
            break
    # Drop the last-placed pieces until the room has a hub with clear lanes.
    while True:
        hub = _find_hub(plan, room, [(p[0], p[1]) for p in placed])
        if hub is not None or not placed:
            return out, (hub if hub is not None else room.center)
        placed.pop()
        out.pop()


def _add_box_furniture() -> None:
    """Cardboard boxes on the floor of rooms that collect them."""
    for kind, n in (("storage", 3), ("study", 1), ("bedroom", 1), ("office", 1), ("living_room", 1)):
        FURNISHING[kind] = FURNISHING[kind] + [("box", (0.3, 0.5), (0.3, 0.45), 0.35, "wall")] * n


_add_box_furniture()


def make_world(config: WorldConfig = WorldConfig()) -> World:
    """Build the world of ``config``; the same config gives the same world, bit for bit."""
    size = int(config.texture_size)
    if size < 32 or size & (size - 1):
        raise field_error("WorldConfig.texture_size", None, f"{size} is not a power of two >= 32")
    plan = generate_floorplan(config.seed, config.plan)
    rng = np.random.default_rng([int(config.seed), 0x3D])
    parts: List[Part] = []
    instances: Dict[int, InstanceInfo] = {}
    next_id = 1

    def new_instance(label: str, room: int, box: OrientedBox) -> int:
        nonlocal next_id
        iid = next_id
        next_id += 1
        instances[iid] = InstanceInfo(iid, label, class_id(label), room, box)
        return iid

    def add_object(label: str, room: int, lo: np.ndarray, hi: np.ndarray, R: np.ndarray, center: np.ndarray) -> None:
        mid = R @ ((lo + hi) / 2) + center
        box = OrientedBox(tuple(mid.tolist()), tuple((hi - lo).tolist()), tuple(map(tuple, R.tolist())))
        new_instance(label, room, box)

    hubs = np.array([r.center for r in plan.rooms])
    eye = np.eye(3).tolist()
    lights = []
    for room in plan.rooms:
        mats = room_materials(rng, room.kind)
        lights.append(room_light(rng, room.center, plan.height, room.size))
        rb = room.box(plan.height)
        ids = {}
        for surf in ("floor", "wall", "ceiling"):
            ids[surf] = new_instance(surf, room.id, rb)
        parts += structure_parts(room, plan, mats, ids)
    for conn in plan.connections:
        if conn.kind != "door":
            continue
        c = conn.center
        t = plan.wall_thickness + 2 * 0.02
        ext = (conn.width, t, conn.top) if conn.axis == 1 else (t, conn.width, conn.top)
        box = OrientedBox((float(c[0]), float(c[1]), conn.top / 2), ext, tuple(map(tuple, eye)))
        parts += door_frame_parts(conn, plan, new_instance("door_frame", -1, box))
    shared_images = decor_images(rng, 3, [])
    if config.furniture:
        for room in plan.rooms:
            furniture, hubs[room.id] = _place_furniture(rng, plan, room)
            blockers = []
            for label, fsize, center, yaw in furniture:
                mats = object_materials(rng, label)
                iid = next_id
                fparts, lo, hi = furniture_parts(label, fsize, center, yaw, iid, room.id, mats, plan.height)
                R = fparts[0].rotation
                c3 = np.array([center[0], center[1], 0.0])
                add_object(label, room.id, lo, hi, R, c3)
                parts += fparts
                corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
                wc = corners @ R.T + c3
                blockers.append((wc.min(axis=0) - 0.02, wc.max(axis=0) + 0.02))
                if not config.decor:
                    continue
                for clabel, csize, cxy, cyaw, base in clutter_spots(rng, label, fsize, center, yaw):
                    cm = object_materials(rng, clabel)
                    cparts, clo, chi = furniture_parts(clabel, csize, cxy, cyaw, next_id, room.id, cm, plan.height, base)
                    add_object(clabel, room.id, clo, chi, cparts[0].rotation, np.array([cxy[0], cxy[1], 0.0]))
                    parts += cparts
            if not config.decor:
                continue
            _add_room_decor(rng, plan, room, blockers, shared_images, size, parts, new_instance, next_id_ref=lambda: next_id)
    return _assemble(config, plan, parts, instances, hubs, tuple(lights), size)


def _add_room_decor(rng, plan, room, blockers, shared_images, size, parts, new_instance, next_id_ref) -> None:
    """Pictures and posters, a window, a rug."""
    n_pics = int(rng.integers(2, 5)) + (2 if room.is_corridor else 0)
    sizes = []
    for _ in range(n_pics):
        w = float(rng.uniform(0.35, 1.0))
        sizes.append((w, w * float(rng.uniform(0.7, 1.3)), float(rng.uniform(1.35, 1.7))))
    window = not room.is_corridor and rng.random() < 0.7
    if window:
        sizes.insert(0, (float(rng.uniform(0.9, 1.5)), 1.2, 1.5))
    spots = wall_spots(rng, plan, room, sizes, blockers)
    images = decor_images(rng, len(spots), shared_images)
    frame_mats = [Material("wood/0", (0.5, 0.35, 0.25), 400.0), Material("painted/1", (0.95, 0.95, 0.95), 400.0),
                  Material("metal/0", (0.3, 0.3, 0.3), 400.0)]
    for k, spot in enumerate(spots):
        is_window = window and abs(spot.height - 1.2) < 1e-12 and k == 0
        label = "window" if is_window else "picture"
        canvas = Material(f"window/{int(rng.integers(4))}" if is_window else images[k], (1.0, 1.0, 1.0), 0.0, "fit")
        frame = Material("painted/0", (0.97, 0.97, 0.95), 400.0) if is_window else frame_mats[int(rng.integers(3))]
        iid = next_id_ref()
        d = wall_decor_parts(spot, label, canvas, frame, iid, room.id, plan.height, size)
        _decor_instance(new_instance, d, room.id)
        parts += d.parts
    if room.kind in ("living_room", "bedroom", "study", "dining_room", "lounge", "office") and rng.random() < 0.8:
        mat = Material(f"rug/{int(rng.integers(5))}", (1.0, 1.0, 1.0), 0.0, "fit")
        d = rug_part(rng, plan, room, mat, next_id_ref(), size)
        _decor_instance(new_instance, d, room.id)
        parts += d.parts


def _decor_instance(new_instance, d, room: int) -> None:
    c = (d.lo + d.hi) / 2
    new_instance(d.label, room, OrientedBox(tuple(c.tolist()), tuple((d.hi - d.lo).tolist()),
                                            tuple(map(tuple, np.eye(3).tolist()))))


def _assemble(config, plan, parts, instances, hubs, lights, size) -> World:
    names = sorted({p.material.texture for p in parts})
    atlas = TextureAtlas(names, size)
    scale = size / TEXTURE_SIZE
    rng = np.random.default_rng([int(config.seed), 0x7E])
    verts, faces, off = [], [], 0
    per_face: Dict[str, List[np.ndarray]] = {k: [] for k in ("inst", "cls", "room", "exp", "tex", "uv", "tint")}
    for p in parts:
        n = len(p.faces)
        verts.append(p.vertices)
        faces.append(p.faces + off)
        off += len(p.vertices)
        m: Material = p.material
        per_face["inst"].append(np.full(n, p.instance, np.int32))
        per_face["cls"].append(np.full(n, p.class_id, np.uint8))
        per_face["room"].append(np.full(n, p.room, np.int16))
        per_face["exp"].append(np.asarray(p.exposed, bool))
        per_face["tex"].append(np.full(n, atlas.index(m.texture), np.int32))
        if p.uv is not None:
            uv = p.uv
        else:
            uv = face_uv(p.vertices, p.faces, m.density * scale, p.rotation, rng.uniform(0, size, 2))
        per_face["uv"].append(uv.astype(np.float32))
        per_face["tint"].append(np.tile(np.asarray(m.tint, np.float32), (n, 1)))
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    cat = {k: np.concatenate(v) for k, v in per_face.items()}
    return World(
        config=config,
        plan=plan,
        mesh=mesh,
        face_instance=cat["inst"],
        face_class=cat["cls"],
        face_room=cat["room"],
        face_exposed=cat["exp"],
        face_texture=cat["tex"],
        face_uv=cat["uv"],
        face_tint=cat["tint"],
        face_density=np.linalg.norm(cat["uv"][:, 0, :3], axis=1).astype(np.float32),
        atlas=atlas,
        lights=lights,
        instances=instances,
        hubs=hubs,
    )
