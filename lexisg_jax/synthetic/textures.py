"""Procedural textures: colour as a function of world position, per room and object.

Every face carries a :class:`Material` (two colours, a pattern kind, a period).
:func:`shade` evaluates ``pattern(position)`` to mix the two colours, adds a fine
multi-frequency detail term (so image features have texture to hold on to), and
multiplies by a Lambert term from the face normal and a fixed sun direction plus an
ambient term. Rooms draw their own palette (hue, saturation, value) and patterns,
so rooms look different from one another; door frames share one dark wood colour
in every room, like real door frames.

Pattern kinds (``Material.pattern``):

====  ======================================================================
0     plain
1     vertical stripes along the wall (coordinate ``x + y``)
2     horizontal bands (coordinate ``z``)
3     checks on walls (``x + y`` and ``z``)
4     floor tiles (checks in ``x`` and ``y``)
5     planks along x (``y`` stripes with per-plank shift in ``x``)
6     planks along y
====  ======================================================================
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np

__all__ = ["DOOR_FRAME_MATERIAL", "Material", "object_material", "room_materials", "shade"]

#: Sun direction for the Lambert term (unit, world frame).
LIGHT_DIR = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
AMBIENT = 0.45


@dataclass(frozen=True)
class Material:
    color_a: Tuple[float, float, float]
    color_b: Tuple[float, float, float]
    pattern: int
    period: float


def _hsv(h: float, s: float, v: float) -> Tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0))
    return (r, g, b)


DOOR_FRAME_MATERIAL = Material(_hsv(0.07, 0.7, 0.35), _hsv(0.07, 0.6, 0.28), 2, 0.05)


def room_materials(rng: np.random.Generator, kind: str) -> Dict[str, Material]:
    """Wall, floor and ceiling materials of one room, drawn from ``rng``."""
    hue = float(rng.uniform(0, 1))
    s = float(rng.uniform(0.2, 0.55))
    v = float(rng.uniform(0.65, 0.9))
    wall_pattern = int(rng.choice([0, 1, 2, 3]))
    wall = Material(
        _hsv(hue, s, v),
        _hsv(hue + rng.uniform(-0.08, 0.08), s + 0.2, v - 0.25),
        wall_pattern,
        float(rng.uniform(0.15, 0.6)),
    )
    if kind in ("bathroom", "restroom", "kitchen", "kitchenette"):
        floor_pattern, period = 4, float(rng.uniform(0.2, 0.45))
        fh = hue + 0.5
    elif kind == "corridor":
        floor_pattern, period = 4, float(rng.uniform(0.5, 0.9))
        fh = hue + 0.25
    else:
        floor_pattern, period = int(rng.choice([5, 6])), float(rng.uniform(0.12, 0.25))
        fh = float(rng.uniform(0.05, 0.12))  # wood tones
    floor = Material(
        _hsv(fh, rng.uniform(0.3, 0.6), rng.uniform(0.45, 0.7)),
        _hsv(fh + 0.02, rng.uniform(0.4, 0.7), rng.uniform(0.3, 0.5)),
        floor_pattern,
        period,
    )
    ceiling = Material(_hsv(hue, 0.05, 0.95), _hsv(hue, 0.1, 0.85), 4, float(rng.uniform(0.5, 1.2)))
    return {"wall": wall, "floor": floor, "ceiling": ceiling}


_OBJECT_HUES = {
    "table": 0.08, "chair": 0.6, "bed": 0.62, "sofa": 0.95, "cabinet": 0.1, "shelf": 0.09,
    "plant": 0.33, "toilet": 0.55, "sink": 0.55, "desk": 0.07, "tv": 0.65, "lamp": 0.14,
}


def object_material(rng: np.random.Generator, label: str) -> Material:
    """A class-typical colour with a per-instance jitter and pattern."""
    h = _OBJECT_HUES.get(label, 0.0) + float(rng.uniform(-0.05, 0.05))
    if label in ("toilet", "sink"):
        a, b = _hsv(h, 0.05, 0.95), _hsv(h, 0.1, 0.8)
    elif label == "tv":
        a, b = _hsv(h, 0.3, 0.15), _hsv(h, 0.3, 0.3)
    else:
        a = _hsv(h, rng.uniform(0.4, 0.8), rng.uniform(0.4, 0.8))
        b = _hsv(h + 0.04, rng.uniform(0.4, 0.8), rng.uniform(0.25, 0.5))
    return Material(a, b, int(rng.choice([0, 1, 2, 4])), float(rng.uniform(0.05, 0.2)))


def _stripes(coord: np.ndarray, period: np.ndarray) -> np.ndarray:
    return np.floor(coord / period) % np.float32(2.0)


def pattern_value(points: np.ndarray, pattern: np.ndarray, period: np.ndarray) -> np.ndarray:
    """Mixing weight in ``{0, 1}`` of ``color_b`` at ``(N, 3)`` points (float32)."""
    out = np.zeros(len(points), dtype=np.float32)
    for kind in np.unique(pattern):
        if kind == 0:
            continue
        sel = np.flatnonzero(pattern == kind)
        p = points[sel]
        per = period[sel]
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        if kind == 1:
            v = _stripes(x + y, per)
        elif kind == 2:
            v = _stripes(z, per)
        elif kind == 3:
            v = (_stripes(x + y, per) + _stripes(z, per)) % 2
        elif kind == 4:
            v = (_stripes(x, per) + _stripes(y, per)) % 2
        elif kind == 5:
            v = _stripes(y + np.float32(0.37) * np.floor(x / np.float32(1.1)), per)
        else:
            v = _stripes(x + np.float32(0.37) * np.floor(y / np.float32(1.1)), per)
        out[sel] = v
    return out


def detail(points: np.ndarray) -> np.ndarray:
    """Fine deterministic texture in ``[-1, 1]`` (sum of oblique sinusoids)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    d = np.sin(np.float32(17.3) * x + np.float32(11.1) * y + np.float32(7.7) * z)
    d += np.sin(np.float32(-9.1) * x + np.float32(23.7) * y + np.float32(13.3) * z)
    d += np.sin(np.float32(31.1) * x - np.float32(5.3) * y + np.float32(29.9) * z)
    return d / np.float32(3.0)


def shade(
    points: np.ndarray,
    normals: np.ndarray,
    color_a: np.ndarray,
    color_b: np.ndarray,
    pattern: np.ndarray,
    period: np.ndarray,
    depth: np.ndarray,
) -> np.ndarray:
    """RGB in ``[0, 1]``, ``(N, 3)`` float32, of surface points with per-point materials."""
    points = points.astype(np.float32)
    m = pattern_value(points, pattern, period.astype(np.float32))[:, None]
    albedo = color_a + (color_b - color_a) * m
    albedo *= (np.float32(1.0) + np.float32(0.12) * detail(points))[:, None]
    lambert = np.abs(np.einsum("ij,j->i", normals.astype(np.float32), LIGHT_DIR.astype(np.float32)))
    light = (np.float32(AMBIENT) + np.float32(1.0 - AMBIENT) * lambert) / (
        np.float32(1.0) + np.float32(0.04) * depth.astype(np.float32)
    )
    albedo *= light[:, None]
    return np.clip(albedo, 0.0, 1.0, out=albedo)
