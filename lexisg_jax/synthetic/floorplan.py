"""Seeded floor plans: rooms along a corridor, doors, open-plan connections.

A :class:`FloorPlan` is a set of axis-aligned rectangular rooms (metres, world
frame: x east, y north, z up, floor at ``z = 0``) and the :class:`Connection` s
between rooms that share a wall: *doors* (an opening with a frame, ``door_height``
high) and *open-plan* connections (a wide opening to the ceiling with no frame: the
paper's known failure mode, section V, where no doorway cue separates two rooms).

Layout (:func:`generate_floorplan`): the rooms are split into one or two rows on
either side of a corridor (the corridor is a room of kind ``"corridor"`` in the
ground truth, as in the paper's office dataset). Every room has a door to the
corridor, except that the second room of an open-plan pair may be reachable only
through its partner; rooms adjacent within a row get an extra door with probability
``extra_door_prob`` (cycles in the room graph). Without a corridor (small
apartments) the rooms form one row joined by doors. Room sizes are drawn per room
kind, from 1.8 m bathrooms to 8 m meeting rooms.

Everything is a pure function of the seed and the config (``numpy.random.default_rng``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..errors import field_error
from .groundtruth import OrientedBox

__all__ = [
    "Connection",
    "FloorPlan",
    "FloorPlanConfig",
    "ROOM_SIZES",
    "Room",
    "generate_floorplan",
]

#: Room kind -> (min width, max width, min depth, max depth) in metres.
ROOM_SIZES: Dict[str, Tuple[float, float, float, float]] = {
    "living_room": (4.5, 6.5, 4.0, 5.5),
    "kitchen": (3.0, 4.0, 3.0, 4.0),
    "bedroom": (3.0, 4.0, 3.2, 4.2),
    "bathroom": (1.8, 2.4, 2.0, 2.6),
    "study": (2.6, 3.2, 2.8, 3.5),
    "dining_room": (3.5, 4.5, 3.5, 4.5),
    "storage": (1.8, 2.2, 1.8, 2.4),
    "office": (3.0, 4.5, 3.5, 4.5),
    "meeting_room": (5.5, 8.0, 5.0, 7.0),
    "kitchenette": (3.0, 4.0, 3.0, 3.8),
    "restroom": (2.2, 3.0, 2.5, 3.5),
    "lounge": (5.0, 6.5, 4.5, 5.5),
}

_FIRST_KINDS = {
    "apartment": ["living_room", "kitchen", "bathroom", "bedroom"],
    "office": ["meeting_room", "kitchenette", "restroom", "office"],
}
_MORE_KINDS = {
    "apartment": ["bedroom", "bedroom", "study", "dining_room", "bathroom", "storage"],
    "office": ["office", "office", "office", "meeting_room", "storage", "lounge"],
}
#: Kinds that may be joined open-plan (living/kitchen/dining; lounge/kitchenette).
_OPEN_KINDS = {"living_room", "kitchen", "dining_room", "lounge", "kitchenette"}


@dataclass(frozen=True)
class Room:
    """An axis-aligned rectangular room ``[x0, x1] x [y0, y1]`` (metres)."""

    id: int
    name: str
    kind: str
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def is_corridor(self) -> bool:
        return self.kind == "corridor"

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])

    @property
    def size(self) -> np.ndarray:
        return np.array([self.x1 - self.x0, self.y1 - self.y0])

    def contains(self, xy: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Boolean ``(...,)``: is each ``(..., 2)`` point inside (closed, with ``tol``)."""
        xy = np.asarray(xy, dtype=float)
        return (
            (xy[..., 0] >= self.x0 - tol)
            & (xy[..., 0] <= self.x1 + tol)
            & (xy[..., 1] >= self.y0 - tol)
            & (xy[..., 1] <= self.y1 + tol)
        )

    def box(self, height: float) -> OrientedBox:
        """The room volume as an (axis-aligned) oriented box."""
        c = self.center
        return OrientedBox(
            center=(float(c[0]), float(c[1]), height / 2),
            extents=(self.x1 - self.x0, self.y1 - self.y0, height),
            rotation=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        )


@dataclass(frozen=True)
class Connection:
    """An opening in the wall shared by rooms ``room_a`` and ``room_b``.

    The wall is the line ``axis_coord = wall`` (``axis = 1``: a wall of constant y,
    running along x; ``axis = 0``: constant x, running along y). The opening spans
    ``[lo, hi]`` along the wall, from the floor to ``top``. ``normal`` is the unit
    vector (in the floor plane) pointing from ``room_a`` into ``room_b``.
    For doors the clear passage is narrower than ``[lo, hi]`` by the frame's jambs.
    """

    id: int
    room_a: int
    room_b: int
    kind: str  # "door" or "open"
    axis: int
    wall: float
    lo: float
    hi: float
    top: float
    normal: Tuple[float, float]

    @property
    def center(self) -> np.ndarray:
        """Midpoint of the opening on the wall line, ``(2,)``."""
        mid = (self.lo + self.hi) / 2
        return np.array([mid, self.wall]) if self.axis == 1 else np.array([self.wall, mid])

    @property
    def width(self) -> float:
        return self.hi - self.lo

    def other(self, room: int) -> int:
        return self.room_b if room == self.room_a else self.room_a

    def normal_from(self, room: int) -> np.ndarray:
        """Unit floor-plane vector pointing out of ``room`` through the opening."""
        n = np.array(self.normal)
        return n if room == self.room_a else -n


@dataclass(frozen=True)
class FloorPlanConfig:
    """Parameters of :func:`generate_floorplan` (metres, probabilities)."""

    n_rooms: int = 6
    """Rooms besides corridors, 3 to 12."""
    style: str = "apartment"
    """``"apartment"`` or ``"office"`` (room kinds, sizes, heights)."""
    corridor: Optional[bool] = None
    """Lay rooms along a corridor; ``None``: yes when ``n_rooms >= 4``."""
    open_plan_prob: float = 0.0
    """Chance that an adjacent living/kitchen/dining pair is joined open-plan."""
    extra_door_prob: float = 0.3
    """Chance of a door between rooms adjacent within a row (room-graph cycles)."""
    wall_thickness: float = 0.12
    door_width: float = 0.9
    door_height: float = 2.1
    height: Optional[float] = None
    """Ceiling height; ``None``: 2.6 m (apartment) or 2.8 m (office)."""
    corridor_width: Optional[float] = None
    """``None``: 1.4 m (apartment) or 2.0 m (office)."""


@dataclass(frozen=True)
class FloorPlan:
    """Rooms, connections and the storey's dimensions."""

    rooms: Tuple[Room, ...]
    connections: Tuple[Connection, ...]
    height: float
    wall_thickness: float
    door_height: float
    style: str
    seed: int

    def room(self, room_id: int) -> Room:
        return self.rooms[room_id]

    def neighbours(self, room_id: int) -> List[Tuple[int, Connection]]:
        """``(other room, connection)`` for every connection of ``room_id``."""
        out = []
        for c in self.connections:
            if room_id in (c.room_a, c.room_b):
                out.append((c.other(room_id), c))
        return out

    def connections_between(self, a: int, b: int) -> List[Connection]:
        return [c for c in self.connections if {c.room_a, c.room_b} == {a, b}]

    def room_at(self, xy: np.ndarray) -> np.ndarray:
        """Room id containing each ``(..., 2)`` point (lowest id on shared walls; -1 outside)."""
        xy = np.asarray(xy, dtype=float)
        out = np.full(xy.shape[:-1], -1, dtype=np.int64)
        for r in reversed(self.rooms):
            out = np.where(r.contains(xy), r.id, out)
        return out

    def room_boxes(self) -> Dict[int, List[OrientedBox]]:
        """Hydra-style ground truth: room id -> list of oriented boxes."""
        return {r.id: [r.box(self.height)] for r in self.rooms}

    def is_connected(self) -> bool:
        seen = {0}
        todo = [0]
        while todo:
            r = todo.pop()
            for o, _ in self.neighbours(r):
                if o not in seen:
                    seen.add(o)
                    todo.append(o)
        return len(seen) == len(self.rooms)


def _check_config(cfg: FloorPlanConfig) -> None:
    if not 3 <= cfg.n_rooms <= 12:
        raise field_error("FloorPlanConfig.n_rooms", None, f"{cfg.n_rooms} outside [3, 12]")
    if cfg.style not in _FIRST_KINDS:
        raise field_error("FloorPlanConfig.style", None, f"unknown style {cfg.style!r}")
    for name in ("open_plan_prob", "extra_door_prob"):
        p = getattr(cfg, name)
        if not 0.0 <= p <= 1.0:
            raise field_error(f"FloorPlanConfig.{name}", None, f"{p} outside [0, 1]")
    if cfg.door_height >= (cfg.height or 2.6):
        raise field_error("FloorPlanConfig.door_height", None, "must be below the ceiling")


def generate_floorplan(seed: int, config: FloorPlanConfig = FloorPlanConfig()) -> FloorPlan:
    """Generate a floor plan; the same ``seed`` and ``config`` give the same plan."""
    _check_config(config)
    rng = np.random.default_rng([int(seed), 0xF100])
    style = config.style
    height = config.height or (2.6 if style == "apartment" else 2.8)
    cw = config.corridor_width or (1.4 if style == "apartment" else 2.0)
    door_w = config.door_width if style == "apartment" else max(config.door_width, 1.0)
    n = config.n_rooms
    use_corridor = config.corridor if config.corridor is not None else n >= 4

    first = list(_FIRST_KINDS[style])
    more = list(_MORE_KINDS[style])
    kinds = first[:n] + [more[int(rng.integers(len(more)))] for _ in range(max(0, n - 4))]
    order = rng.permutation(len(kinds))
    kinds = [kinds[i] for i in order]
    # Keep one open-plan-capable pair adjacent so open_plan_prob can act on it.
    open_idx = [i for i, k in enumerate(kinds) if k in _OPEN_KINDS]
    if len(open_idx) >= 2 and open_idx[1] != open_idx[0] + 1:
        j = open_idx[0] + 1 if open_idx[0] + 1 < len(kinds) else open_idx[0] - 1
        kinds[j], kinds[open_idx[1]] = kinds[open_idx[1]], kinds[j]

    sizes = []
    for k in kinds:
        w0, w1, d0, d1 = ROOM_SIZES[k]
        sizes.append((round(float(rng.uniform(w0, w1)), 2), round(float(rng.uniform(d0, d1)), 2)))

    if use_corridor:
        n_top = (n + 1) // 2
        rows = [list(range(n_top)), list(range(n_top, n))]
    else:
        rows = [list(range(n))]

    rooms: List[Room] = []
    row_of: Dict[int, int] = {}
    counts: Dict[str, int] = {}
    for row_index, row in enumerate(rows):
        x = 0.0
        for k in row:
            w, d = sizes[k]
            if use_corridor and row_index == 0:
                y0, y1 = cw, cw + d
            elif use_corridor:
                y0, y1 = -d, 0.0
            else:
                y0, y1 = 0.0, d
            counts[kinds[k]] = counts.get(kinds[k], 0) + 1
            name = f"{kinds[k]}_{counts[kinds[k]]}"
            rid = len(rooms)
            rooms.append(Room(rid, name, kinds[k], x, y0, round(x + w, 6), y1))
            row_of[rid] = row_index
            x = round(x + w, 6)
    connections: List[Connection] = []

    def add(a: int, b: int, kind: str, axis: int, wall: float, lo: float, hi: float) -> None:
        ra, rb = rooms[a], rooms[b]
        d = rb.center - ra.center
        normal = (0.0, float(np.sign(d[1]))) if axis == 1 else (float(np.sign(d[0])), 0.0)
        top = config.door_height if kind == "door" else height
        connections.append(
            Connection(len(connections), a, b, kind, axis, wall, round(lo, 6), round(hi, 6), top, normal)
        )

    def door_span(lo: float, hi: float, width: float) -> Optional[Tuple[float, float]]:
        margin = 0.25
        if hi - lo < width + 2 * margin:
            return None
        c = float(rng.uniform(lo + margin + width / 2, hi - margin - width / 2))
        return c - width / 2, c + width / 2

    # Open-plan pairs and extra doors between rooms adjacent within a row.
    no_corridor_door = set()
    for row in range(len(rows)):
        ids = [r.id for r in rooms if row_of[r.id] == row]
        for a, b in zip(ids[:-1], ids[1:]):
            ra, rb = rooms[a], rooms[b]
            lo, hi = max(ra.y0, rb.y0), min(ra.y1, rb.y1)
            wall = ra.x1
            pair_open = ra.kind in _OPEN_KINDS and rb.kind in _OPEN_KINDS
            if pair_open and hi - lo > 2.0 and rng.random() < config.open_plan_prob:
                add(a, b, "open", 0, wall, lo + 0.3, hi - 0.3)
                if use_corridor and rng.random() < 0.5:
                    no_corridor_door.add(b)
            elif not use_corridor or rng.random() < config.extra_door_prob:
                span = door_span(lo, hi, door_w)
                if span is not None:
                    add(a, b, "door", 0, wall, *span)

    if use_corridor:
        length = max(r.x1 for r in rooms)
        cid = len(rooms)
        rooms.append(Room(cid, "corridor_1", "corridor", 0.0, 0.0, length, cw))
        row_of[cid] = -1
        for r in rooms[:-1]:
            if r.id in no_corridor_door:
                continue
            span = door_span(r.x0, r.x1, door_w)
            assert span is not None  # rooms are at least 1.8 m wide
            wall = cw if row_of[r.id] == 0 else 0.0
            add(cid, r.id, "door", 1, wall, *span)

    plan = FloorPlan(
        rooms=tuple(rooms),
        connections=tuple(connections),
        height=float(height),
        wall_thickness=float(config.wall_thickness),
        door_height=float(config.door_height),
        style=style,
        seed=int(seed),
    )
    assert plan.is_connected()
    return plan

