"""Camera walkthroughs: room tours through doors, with look-arounds and revisits.

:func:`plan_walkthrough` plans a tour on the room graph of the floor plan: a
depth-first traversal from a start room that returns along the way it came (so the
corridor and rooms are re-entered: loop closures), then ``revisits`` extra trips to
earlier rooms along shortest paths. Inside a room the camera walks from the opening
it entered by to the room's hub, looks around (yaw sweep with pitch variation), and
walks to the next opening; in a corridor it walks along the centre line. Openings
are crossed perpendicular to the wall, through their centre.

Motion: a list of key poses (position, yaw, pitch) joined by segments; a segment
either rotates in place or moves along a straight line, with eased (smoothstep)
progress, so position and heading are continuous and velocity is continuous (zero
at key poses). Each segment's duration follows ``speed`` and ``turn_rate``; the
whole path is sampled at ``fps`` (or at exactly ``n_frames`` uniform times).

Per-frame ground truth: camera-to-world pose (OpenCV axes, camera looking along its
yaw), the room containing the camera, and the passages (frame index and connection
at which the camera changes room).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from ..errors import field_error
from .floorplan import FloorPlan
from .world import World

__all__ = ["Passage", "Walkthrough", "WalkthroughConfig", "camera_poses", "plan_walkthrough", "room_tour"]


@dataclass(frozen=True)
class WalkthroughConfig:
    """Motion parameters (metres, seconds, degrees)."""

    seed: int = 0
    eye_height: float = 1.5
    speed: float = 0.8
    """Peak walking speed, m/s."""
    turn_rate: float = 60.0
    """Peak yaw rate, deg/s."""
    fps: float = 30.0
    pitch: float = -10.0
    """Mean pitch (negative looks down), degrees."""
    pitch_amplitude: float = 6.0
    """Amplitude of a slow pitch oscillation (period 7 s), degrees."""
    look_around: float = 360.0
    """Yaw sweep at a room's hub on the first visit (half of it, there and back, on
    revisits), degrees."""
    bob_amplitude: float = 0.012
    """Vertical step bob while walking, metres."""
    roll_amplitude: float = 0.8
    """Roll sway while walking, degrees."""
    step_rate: float = 1.8
    """Steps per second."""
    revisits: int = 2
    """Extra trips to earlier rooms after the depth-first tour."""
    n_frames: Optional[int] = None
    """If set, sample exactly this many frames (uniform in time) instead of ``fps``."""
    start_room: Optional[int] = None
    """Room to start in; ``None``: a seeded choice among non-corridor rooms."""


@dataclass(frozen=True)
class Passage:
    """The camera moves from ``from_room`` to ``to_room`` through ``connection``
    between frames ``frame - 1`` and ``frame``."""

    frame: int
    connection: int
    from_room: int
    to_room: int


@dataclass(frozen=True)
class Walkthrough:
    poses_c2w: np.ndarray  # (N, 4, 4)
    timestamps: np.ndarray  # (N,) seconds
    room_ids: np.ndarray  # (N,) int
    room_sequence: Tuple[int, ...]
    """Rooms in visiting order (consecutive entries share a connection)."""
    passages: Tuple[Passage, ...]

    @property
    def num_frames(self) -> int:
        return int(self.poses_c2w.shape[0])


def camera_poses(positions: np.ndarray, yaw: np.ndarray, pitch: np.ndarray,
                 roll: Optional[np.ndarray] = None) -> np.ndarray:
    """Camera-to-world ``(N, 4, 4)`` (OpenCV axes) at ``(N, 3)`` positions, looking
    along heading ``yaw`` (about +z, from +x) tilted up by ``pitch``, rolled by
    ``roll`` about the optical axis (radians)."""
    yaw, pitch = np.asarray(yaw, float), np.asarray(pitch, float)
    cp, sp = np.cos(pitch), np.sin(pitch)
    f = np.stack([np.cos(yaw) * cp, np.sin(yaw) * cp, sp], axis=-1)
    r = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=-1)
    d = np.cross(f, r)
    if roll is not None:
        cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
        r, d = cr * r + sr * d, cr * d - sr * r
    T = np.tile(np.eye(4), (len(yaw), 1, 1))
    T[:, :3, :3] = np.stack([r, d, f], axis=-1)
    T[:, :3, 3] = positions
    return T


def _shortest_path(plan: FloorPlan, a: int, b: int) -> List[int]:
    prev = {a: a}
    q = deque([a])
    while q:
        r = q.popleft()
        if r == b:
            break
        for o, _ in sorted(plan.neighbours(r), key=lambda t: t[0]):
            if o not in prev:
                prev[o] = r
                q.append(o)
    path = [b]
    while path[-1] != a:
        path.append(prev[path[-1]])
    return path[::-1]


def room_tour(plan: FloorPlan, rng: np.random.Generator, start: int, revisits: int) -> List[int]:
    """Room visiting order: depth-first tour returning to ``start``, then revisits."""
    seen = {start}
    tour = [start]

    def dfs(r: int) -> None:
        nbrs = sorted({o for o, _ in plan.neighbours(r)})
        for i in rng.permutation(len(nbrs)):
            o = nbrs[int(i)]
            if o not in seen:
                seen.add(o)
                tour.append(o)
                dfs(o)
                tour.append(r)

    dfs(start)
    candidates = [r.id for r in plan.rooms if not r.is_corridor]
    for _ in range(revisits):
        options = [c for c in candidates if c != tour[-1]]
        if not options:
            break
        target = options[int(rng.integers(len(options)))]
        tour += _shortest_path(plan, tour[-1], target)[1:]
    return tour


def _connection_between(plan: FloorPlan, a: int, b: int):
    conns = plan.connections_between(a, b)
    doors = [c for c in conns if c.kind == "door"]
    return (doors or conns)[0]


def _smoothstep(x: np.ndarray) -> np.ndarray:
    return x * x * (3.0 - 2.0 * x)


def plan_walkthrough(world: World, config: WalkthroughConfig = WalkthroughConfig()) -> Walkthrough:
    """Plan and sample a walkthrough of ``world`` (deterministic in ``config.seed``)."""
    plan = world.plan
    if config.n_frames is not None and config.n_frames < 2:
        raise field_error("WalkthroughConfig.n_frames", None, f"{config.n_frames} < 2")
    if config.speed <= 0 or config.turn_rate <= 0 or config.fps <= 0:
        raise field_error("WalkthroughConfig", None, "speed, turn_rate and fps must be positive")
    rng = np.random.default_rng([int(config.seed), int(world.config.seed), 0x3A1C])
    rooms = [r.id for r in plan.rooms if not r.is_corridor]
    start = config.start_room if config.start_room is not None else rooms[int(rng.integers(len(rooms)))]
    if not 0 <= start < len(plan.rooms):
        raise field_error("WalkthroughConfig.start_room", None, f"no room {start}")
    tour = room_tour(plan, rng, start, config.revisits)

    # Key points: (x, y) with the room each leg is in and a look-around flag.
    keys: List[Tuple[np.ndarray, int, float]] = []  # point, room, sweep (deg) at that point
    visited = set()

    def add(p: np.ndarray, room: int, sweep: float = 0.0) -> None:
        keys.append((np.asarray(p, float), room, sweep))

    conns = [_connection_between(plan, a, b) for a, b in zip(tour[:-1], tour[1:])]
    for k, room in enumerate(tour):
        r = plan.rooms[room]
        c_in = conns[k - 1] if k > 0 else None
        c_out = conns[k] if k < len(conns) else None
        if c_in is not None:
            add(c_in.center, room)  # door centre (boundary), then inside
            add(world.approach_point(c_in.id, room), room)
        if r.is_corridor:
            axis = 0 if r.size[0] >= r.size[1] else 1
            mid = r.center[1 - axis]
            for c in (c_in, c_out):
                if c is not None:
                    p = world.approach_point(c.id, room).copy()
                    p[1 - axis] = mid
                    add(p, room)
            if c_in is None and c_out is None:
                add(r.center, room)
        else:
            sweep = config.look_around if room not in visited else config.look_around / 2
            add(world.hubs[room], room, sweep)
        visited.add(room)
        if c_out is not None:
            add(world.approach_point(c_out.id, room), room)

    # Key poses: the camera looks where it goes next (the yaw at a key point is the
    # heading of the leg leaving it) and turns while it walks; a look-around turns in
    # place at the hub.
    pts: List[np.ndarray] = []
    krooms: List[int] = []
    sweeps: List[float] = []
    for p, room, sweep in keys:
        if pts and np.linalg.norm(p - pts[-1]) < 1e-6 and not sweep:
            continue
        pts.append(np.asarray(p, float))
        krooms.append(room)
        sweeps.append(sweep)
    if len(pts) < 2:
        raise field_error("walkthrough", None, "the tour has no motion (a single room without openings?)")
    head = []
    for i in range(len(pts)):
        j = i + 1
        while j < len(pts) and np.linalg.norm(pts[j] - pts[i]) < 1e-6:
            j += 1
        if j < len(pts):
            d = pts[j] - pts[i]
            head.append(float(np.arctan2(d[1], d[0])))
        else:
            head.append(head[-1] if head else 0.0)
    P: List[np.ndarray] = []
    Y: List[float] = []
    R: List[int] = []
    yaw = head[0]
    for i, p in enumerate(pts):
        yaw += (head[i] - yaw + np.pi) % (2 * np.pi) - np.pi
        P.append(p)
        Y.append(yaw)
        R.append(krooms[i])
        if sweeps[i] > 0:
            direction = 1.0 if rng.random() < 0.5 else -1.0
            if sweeps[i] >= 359.0:
                turns = [direction * np.radians(sweeps[i]) / 4] * 4
            else:  # there and back
                half = direction * np.radians(sweeps[i]) / 2
                turns = [half, -half]
            for t in turns:
                yaw += t
                P.append(p)
                Y.append(yaw)
                R.append(krooms[i])
    P = np.array(P)
    Y = np.array(Y)
    seg_len = np.linalg.norm(np.diff(P, axis=0), axis=1)
    seg_turn = np.abs(np.diff(Y))
    # Smoothstep peaks at 1.5x the mean rate: durations keep the peak within the limits.
    dur = np.maximum(1.5 * seg_len / config.speed, 1.5 * np.degrees(seg_turn) / config.turn_rate)
    dur = np.maximum(dur, 1e-3)
    tk = np.concatenate([[0.0], np.cumsum(dur)])
    total = tk[-1]
    n = config.n_frames if config.n_frames is not None else int(np.floor(total * config.fps)) + 1
    times = np.linspace(0.0, total, n)
    seg = np.clip(np.searchsorted(tk, times, side="right") - 1, 0, len(dur) - 1)
    x = np.clip((times - tk[seg]) / dur[seg], 0.0, 1.0)
    s = _smoothstep(x)
    pos = P[seg] + (P[seg + 1] - P[seg]) * s[:, None]
    yaw_t = Y[seg] + (Y[seg + 1] - Y[seg]) * s
    # Walking: a step bob (vertical, ~2 steps/s) and a slight roll, scaled by speed.
    gait = np.clip(seg_len[seg] * 6 * x * (1 - x) / dur[seg] / config.speed, 0.0, 1.0)
    bob = config.bob_amplitude * gait * np.sin(2 * np.pi * config.step_rate * times)
    roll = np.radians(config.roll_amplitude) * gait * np.sin(np.pi * config.step_rate * times)
    pitch_t = np.radians(config.pitch + config.pitch_amplitude * np.sin(2 * np.pi * times / 7.0))
    poses = camera_poses(np.column_stack([pos, config.eye_height + bob]), yaw_t, pitch_t, roll)
    krooms = R

    # Room of each frame: geometric containment; on a shared wall line, the leg's room.
    key_room = np.array(krooms)
    room_ids = plan.room_at(pos)
    on_line = np.zeros(n, bool)
    for r in plan.rooms:
        on_line |= r.contains(pos, tol=1e-9) & (room_ids != r.id)
    seg_room = key_room[seg + 1]
    room_ids = np.where(on_line, seg_room, room_ids)
    passages = []
    for i in np.flatnonzero(room_ids[1:] != room_ids[:-1]) + 1:
        a, b = int(room_ids[i - 1]), int(room_ids[i])
        passages.append(Passage(int(i), _connection_between(plan, a, b).id, a, b))
    return Walkthrough(
        poses_c2w=poses,
        timestamps=times,
        room_ids=room_ids.astype(np.int64),
        room_sequence=tuple(tour),
        passages=tuple(passages),
    )

