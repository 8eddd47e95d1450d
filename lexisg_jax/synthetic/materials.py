"""Which texture, tint and density each surface gets: room palettes, object
materials, decor images and room lights (all drawn from the world's generator).

Densities are texels per metre at the default texture size
(:data:`~lexisg_jax.synthetic.textures.TEXTURE_SIZE`): about 1 cm per texel on
walls, so a wall 1.5 m away shows about one texel per pixel at 320x240 / 90 deg.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from typing import Dict, List, Tuple

import numpy as np

from .textures import PHOTOS, Material, catalogue_names

__all__ = ["RoomLight", "decor_images", "object_materials", "room_light", "room_materials"]

_WET = ("bathroom", "restroom", "kitchen", "kitchenette")


def _tint(rng: np.random.Generator, s: Tuple[float, float], v: Tuple[float, float], hue=None) -> Tuple[float, float, float]:
    h = float(rng.uniform(0, 1)) if hue is None else float(hue) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, float(rng.uniform(*s)), float(rng.uniform(*v)))
    return (r, g, b)


def _pick(rng: np.random.Generator, prefix: str) -> str:
    names = catalogue_names(prefix)
    return names[int(rng.integers(len(names)))]


def room_materials(rng: np.random.Generator, kind: str) -> Dict[str, Material]:
    """Wall, floor and ceiling materials of one room."""
    hue = float(rng.uniform(0, 1))
    if kind in _WET and rng.random() < 0.6:
        wall = Material(_pick(rng, "tiles/"), _tint(rng, (0.0, 0.25), (0.85, 1.0), hue), 180.0)
    elif rng.random() < 0.5:
        wall = Material(_pick(rng, "wallpaper/"), _tint(rng, (0.05, 0.35), (0.8, 1.0), hue), 200.0)
    else:
        wall = Material(_pick(rng, "plaster/"), _tint(rng, (0.1, 0.45), (0.8, 1.0), hue), 130.0)
    if kind in _WET:
        floor = Material(_pick(rng, "tiles/"), _tint(rng, (0.05, 0.4), (0.6, 0.95)), 200.0)
    elif kind == "corridor":
        floor = Material(_pick(rng, "tiles/" if rng.random() < 0.5 else "wood/"), _tint(rng, (0.0, 0.3), (0.7, 1.0)), 180.0)
    elif kind in ("bedroom", "office", "meeting_room") and rng.random() < 0.4:
        floor = Material(_pick(rng, "carpet/"), _tint(rng, (0.1, 0.5), (0.6, 1.0)), 110.0)
    else:
        floor = Material(_pick(rng, "wood/"), _tint(rng, (0.0, 0.25), (0.75, 1.0), 0.08), 170.0)
    ceiling = Material(_pick(rng, "plaster/"), _tint(rng, (0.0, 0.08), (0.95, 1.0), hue), 90.0)
    return {"wall": wall, "floor": floor, "ceiling": ceiling}


_WOODEN = ("table", "desk", "chair", "cabinet", "shelf", "bed")


def object_materials(rng: np.random.Generator, label: str) -> Dict[str, Material]:
    """Material slots of one object: ``main`` and the tags its template uses."""
    if label in _WOODEN:
        main = (Material(_pick(rng, "wood/"), _tint(rng, (0.0, 0.3), (0.6, 1.0), 0.08), 300.0)
                if rng.random() < 0.6 else Material(_pick(rng, "painted/"), _tint(rng, (0.0, 0.6), (0.5, 1.0)), 250.0))
    elif label in ("sofa",):
        main = Material(_pick(rng, "fabric/"), _tint(rng, (0.2, 0.7), (0.4, 1.0)), 300.0)
    elif label in ("toilet", "sink"):
        main = Material(_pick(rng, "painted/"), _tint(rng, (0.0, 0.05), (0.95, 1.0)), 250.0)
    elif label in ("tv", "lamp"):
        main = Material(_pick(rng, "metal/"), _tint(rng, (0.0, 0.2), (0.2, 0.9)), 300.0)
    elif label == "box":
        main = Material(_pick(rng, "carpet/"), _tint(rng, (0.4, 0.6), (0.75, 0.95), 0.09), 400.0)
    elif label == "cup":
        main = Material(_pick(rng, "painted/"), _tint(rng, (0.0, 0.8), (0.6, 1.0)), 600.0)
    else:  # plant pot and the rest
        main = Material(_pick(rng, "painted/"), _tint(rng, (0.2, 0.7), (0.4, 0.9)), 300.0)
    return {
        "main": main,
        "books": Material(_pick(rng, "spines/"), _tint(rng, (0.0, 0.15), (0.9, 1.0)), 420.0),
        "fabric": Material(_pick(rng, "fabric/"), _tint(rng, (0.0, 0.6), (0.6, 1.0)), 300.0),
        "accent": Material(_pick(rng, "fabric/"), _tint(rng, (0.3, 0.9), (0.5, 1.0)), 400.0),
        "leaves": Material(_pick(rng, "leaves/"), _tint(rng, (0.0, 0.3), (0.8, 1.0), 0.3), 450.0),
        "screen": Material(_pick(rng, "photo/"), (0.45, 0.45, 0.5), 500.0),
    }


def decor_images(rng: np.random.Generator, count: int, shared: List[str]) -> List[str]:
    """Canvas textures for ``count`` pictures: the room's own draws from the posters
    and photographs, plus (with probability 0.3 each) one of the ``shared`` images
    that recur in several rooms (aliasing)."""
    pool = catalogue_names("poster/") + [f"photo/{p}" for p in PHOTOS]
    out = []
    for _ in range(count):
        if shared and rng.random() < 0.3:
            out.append(shared[int(rng.integers(len(shared)))])
        else:
            out.append(pool[int(rng.integers(len(pool)))])
    return out


@dataclass(frozen=True)
class RoomLight:
    """A ceiling light: position (3,), linear RGB colour, power and ambient level."""

    position: Tuple[float, float, float]
    color: Tuple[float, float, float]
    power: float
    ambient: float


def room_light(rng: np.random.Generator, center: np.ndarray, height: float, size: Tuple[float, float]) -> RoomLight:
    """Warm to cool white, brighter in bigger rooms, slightly off the room centre."""
    temp = float(rng.uniform(0, 1))
    color = (1.0, 0.86 + 0.12 * temp, 0.68 + 0.3 * temp)
    area = float(size[0] * size[1])
    off = rng.uniform(-0.2, 0.2, 2) * np.asarray(size)
    pos = (float(center[0] + off[0]), float(center[1] + off[1]), float(height - 0.35))
    return RoomLight(pos, color, float(rng.uniform(1.6, 2.6)) * (1.0 + area / 25.0), float(rng.uniform(0.22, 0.36)))
