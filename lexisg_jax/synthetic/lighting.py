"""Light and camera: how a rendered hit becomes an 8-bit pixel.

Per pixel (all numpy, float32 where it is hot):

1. *Albedo*: the texel of the hit at the mip level of its pixel footprint
   (:meth:`~lexisg_jax.synthetic.world.World.albedo`), times the face's tint,
   squared to linear (gamma 2).
2. *Light* (evaluated at half resolution and interpolated: it varies slowly): the
   ceiling light of the room the surface belongs to (door frames: the camera's
   room): ``power * max(n . l, 0) / max(d^2, 0.25)`` in the light's colour, plus the
   room's ambient level darkened towards the room's edges and corners
   (``1 - 0.45 exp(-d / 0.25 m)`` in the distance to the second-nearest room plane).
3. *Soft shadows*: a second Embree ray from each half-resolution hit towards a
   point of a 0.25 m disc around the light (a fixed per-pixel jitter); a hit before
   the light shadows the direct term; the light map is blurred (penumbrae).
4. *Camera* (:class:`CameraEffects`): auto exposure (the frame's mean brought to a
   target, gain clipped, so exposure changes from frame to frame with the content),
   vignetting ``1 - v r^2`` (``r = 1`` in the corners), a lens blur (Gaussian,
   0.4 px), shot noise
   ``shot * sqrt(level)`` and read noise (8-bit levels, Gaussian, seeded by the
   pose so a pose always gives the same image), gamma 2, rounding to uint8.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .camera import PinholeCamera

if TYPE_CHECKING:  # pragma: no cover
    from .render import Renderer

__all__ = ["CameraEffects", "shade"]


@dataclass(frozen=True)
class CameraEffects:
    """The camera's exposure, vignetting and noise (8-bit levels)."""

    exposure_target: float = 0.2
    """Mean linear intensity auto exposure aims for (0: fixed gain 1)."""
    max_gain: float = 4.0
    vignetting: float = 0.3
    read_noise: float = 0.8
    shot_noise: float = 0.12
    noise: bool = True
    blur: float = 0.4
    """Lens point spread, Gaussian sigma in pixels (0: none)."""


_LIGHT_RADIUS = 0.25


def _room_tables(renderer: "Renderer"):
    cache = getattr(renderer, "_light_tables", None)
    if cache is None:
        w = renderer.world
        plan = w.plan
        h = plan.wall_thickness / 2
        pos = np.array([l.position for l in w.lights], np.float32)
        col = np.array([l.color for l in w.lights], np.float32)
        power = np.array([l.power for l in w.lights], np.float32)
        amb = np.array([l.ambient for l in w.lights], np.float32)
        box = np.array([[r.x0 + h, r.y0 + h, r.x1 - h, r.y1 - h] for r in plan.rooms], np.float32)
        cache = (pos, col, power, amb, box)
        renderer._light_tables = cache
    return cache


def _camera_tables(renderer: "Renderer", camera: PinholeCamera):
    cache = getattr(renderer, "_camera_tables", None)
    if cache is None or cache[0] != camera:
        H, W = camera.height, camera.width
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((u - camera.cx) / (W / 2)) ** 2 + ((v - camera.cy) / (H / 2)) ** 2
        r2 /= r2.max()
        sub = (np.arange(0, H, 2)[:, None] * W + np.arange(0, W, 2)[None, :]).reshape(-1)
        rng = np.random.default_rng(0x5AD0)
        ang = rng.uniform(0, 2 * np.pi, sub.size)
        rad = _LIGHT_RADIUS * np.sqrt(rng.uniform(0, 1, sub.size))
        jitter = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.zeros_like(ang)], axis=1).astype(np.float64)
        rays = camera.pixel_rays().reshape(-1, 3)
        rlen = np.sqrt((rays**2).sum(axis=1)).astype(np.float32)
        cache = (camera, r2.reshape(-1).astype(np.float32), sub, jitter, rlen)
        renderer._camera_tables = cache
    return cache


def _light(renderer: "Renderer", camera: PinholeCamera, pose: np.ndarray, pts: np.ndarray, n_f: np.ndarray,
           room: np.ndarray, miss: np.ndarray) -> np.ndarray:
    """Linear RGB irradiance ``(n, 3)`` float32 at the half-resolution pixels."""
    w = renderer.world
    lpos, lcol, power, amb, box = _room_tables(renderer)
    p32 = pts.astype(np.float32)
    lp = lpos[room]
    L = lp - p32
    d2 = np.einsum("ij,ij->i", L, L)
    ndl = np.maximum(np.einsum("ij,ij->i", n_f, L), 0) / np.sqrt(d2)
    direct = power[room] * ndl / np.maximum(d2, np.float32(0.25))
    if renderer.shadows:
        _, _, _, jitter, _ = _camera_tables(renderer, camera)
        o = pts + n_f * 0.01
        keep = ~miss
        if keep.any():
            t = renderer.first_hit(o[keep], (lp.astype(np.float64) + jitter - o)[keep])
            lit = np.ones(len(pts), np.float32)
            lit[keep] = (t >= 0.999).astype(np.float32)
            direct *= lit
    b = box[room]
    dx = np.minimum(p32[:, 0] - b[:, 0], b[:, 2] - p32[:, 0])
    dy = np.minimum(p32[:, 1] - b[:, 1], b[:, 3] - p32[:, 1])
    dz = np.minimum(p32[:, 2], np.float32(w.plan.height) - p32[:, 2])
    ax, ay, az = np.abs(dx), np.abs(dy), np.abs(dz)
    mid = ax + ay + az - np.maximum(np.maximum(ax, ay), az) - np.minimum(np.minimum(ax, ay), az)
    ao = 1 - np.float32(0.45) * np.exp(-mid / np.float32(0.25))
    return (amb[room] * ao + direct)[:, None] * lcol[room]


def shade(renderer: "Renderer", camera: PinholeCamera, pose: np.ndarray, pts: np.ndarray, dirs: np.ndarray,
          normals: np.ndarray, faces: np.ndarray, depth: np.ndarray, miss: np.ndarray) -> np.ndarray:
    """uint8 RGB ``(N, 3)`` of the hits ``pts`` (see the module docstring)."""
    w = renderer.world
    H, W = camera.height, camera.width
    _, r2, sub, _, rlen = _camera_tables(renderer, camera)
    ndd = np.einsum("ij,ij->i", normals, dirs).astype(np.float32)
    cos = np.abs(ndd) / rlen
    footprint = depth.astype(np.float32) * rlen / (np.float32(camera.fx) * np.maximum(cos, np.float32(0.3)))
    alb = w.albedo(pts, faces, footprint)
    alb *= alb  # to linear
    # Light varies slowly: evaluated at half resolution, interpolated.
    fs = faces[sub]
    room = w.face_room[fs].astype(np.int64)
    if (room < 0).any():
        cam_room = int(w.plan.room_at(pose[None, :2, 3])[0])
        room = np.where(room < 0, max(cam_room, 0), room)
    n_f = normals[sub] * -np.sign(ndd[sub])[:, None]
    E = _light(renderer, camera, pose, pts[sub], n_f, room, miss[sub])
    E = E.reshape((H + 1) // 2, (W + 1) // 2, 3)
    if renderer.shadows:  # penumbrae
        E = cv2.blur(E, (3, 3))
    E = cv2.resize(E, (W, H), interpolation=cv2.INTER_LINEAR).reshape(-1, 3)
    lin = alb * E
    fx_ = renderer.effects
    gain = np.float32(1.0)
    if fx_.exposure_target > 0:
        m = float(lin.mean()) if lin.size else 1.0
        gain = np.float32(np.clip(fx_.exposure_target / max(m, 1e-6), 1.0 / fx_.max_gain, fx_.max_gain))
    lin *= (gain * (1 - np.float32(fx_.vignetting) * r2))[:, None]
    out = np.sqrt(np.clip(lin, 0, 1)) * np.float32(255)
    if fx_.blur > 0:  # the lens: a small Gaussian point spread (also anti-aliasing)
        img = cv2.GaussianBlur(out.reshape(camera.height, camera.width, 3), (0, 0), fx_.blur)
        out = img.reshape(-1, 3)
    if fx_.noise:
        seed = int.from_bytes(hashlib.blake2b(np.ascontiguousarray(pose).tobytes(), digest_size=8).digest(), "little")
        z = np.random.default_rng(seed).standard_normal(out.shape, dtype=np.float32)
        out += z * (np.float32(fx_.read_noise) + np.float32(fx_.shot_noise) * np.sqrt(out))
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
