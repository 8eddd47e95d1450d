"""Ray-cast renderer: RGB, metric z-depth, instance id and semantic class per pixel.

One primary ray per pixel, cast with trimesh's Embree intersector
(:class:`trimesh.ray.ray_pyembree.RayMeshIntersector`, backed by ``embreex``).
Embree reports the first triangle hit; the hit distance is then recomputed in
float64 by intersecting the ray with that triangle's plane, so depth is exact to
float64 round-off (Embree works in float32) and the same pose always gives the
same image bit for bit.

Depth is **z-depth** (distance along the camera's optical axis, the value a depth
camera reports), not the length of the ray: the camera-frame ray of pixel
``(row, col)`` is ``K^-1 [col, row, 1]`` (z = 1, see
:mod:`lexisg_jax.synthetic.camera`), and the point it hits is ``depth`` times that
ray. Pixels whose ray hits nothing get depth 0, instance 0 and class 0 (void).

Shading (:mod:`lexisg_jax.synthetic.lighting`): the texel of each hit at the mip
level of its pixel footprint, lit by its room's ceiling light (colour, power,
inverse-square fall-off, Lambert term), soft shadows from a second set of Embree
rays cast at half resolution towards jittered points of the light, ambient light
darkened in the room's corners; then the camera: auto exposure, vignetting, shot
and read noise, gamma. ``Renderer(world, shadows=False, noise=False)`` turns the
extra rays and the noise off.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import warnings

import numpy as np

try:
    from trimesh.ray.ray_pyembree import RayMeshIntersector
except ImportError:  # embreex missing: trimesh's pure-numpy caster (slow, same results)
    from trimesh.ray.ray_triangle import RayMeshIntersector

    warnings.warn("embreex is not installed: rendering falls back to trimesh's slow ray caster", stacklevel=1)

from ..errors import field_error
from .camera import PinholeCamera
from .lighting import CameraEffects, shade
from .world import World

__all__ = ["Frame", "Renderer", "look_at"]


@dataclass(frozen=True)
class Frame:
    """One rendered view."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float64 z-depth, metres, 0 = no hit
    instance: np.ndarray  # (H, W) int32, 0 = none
    semantic: np.ndarray  # (H, W) uint8 class id, 0 = void
    face: np.ndarray  # (H, W) int64 triangle index, -1 = no hit
    room: np.ndarray  # (H, W) int16 room of the surface seen (-1 door frame / none)


def look_at(eye: np.ndarray, target: np.ndarray, up: Tuple[float, float, float] = (0, 0, 1)) -> np.ndarray:
    """Camera-to-world 4x4 pose (OpenCV axes) at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, float))
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f], axis=1)
    T[:3, 3] = eye
    return T


def _rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for ``(N, 3)`` rows, without BLAS (whose threads stall on a busy CPU)."""
    return v[:, 0:1] * R[:, 0] + v[:, 1:2] * R[:, 1] + v[:, 2:3] * R[:, 2]


def _check_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise field_error("pose_c2w", None, f"shape {pose.shape}, expected (4, 4)")
    if not np.isfinite(pose).all():
        raise field_error("pose_c2w", None, "not finite")
    R = pose[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise field_error("pose_c2w", None, "rotation block is not a rotation matrix")
    return pose


class Renderer:
    """Renders views of one :class:`~lexisg_jax.synthetic.world.World`."""

    def __init__(self, world: World, shadows: bool = True, effects: CameraEffects = CameraEffects()) -> None:
        self.world = world
        self.shadows = bool(shadows)
        self.effects = effects
        self._intersector = RayMeshIntersector(world.mesh)
        tris = np.asarray(world.mesh.triangles, dtype=np.float64)
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        self._normals = n / np.linalg.norm(n, axis=1, keepdims=True)
        self._offsets = np.einsum("ij,ij->i", self._normals, tris[:, 0])
        self._ray_cache: Optional[Tuple[PinholeCamera, np.ndarray]] = None

    def _rays(self, camera: PinholeCamera) -> np.ndarray:
        if self._ray_cache is None or self._ray_cache[0] != camera:
            self._ray_cache = (camera, camera.pixel_rays().reshape(-1, 3))
        return self._ray_cache[1]

    def cast(self, pose_c2w: np.ndarray, rays_cam: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Cast camera-frame rays ``(N, 3)`` with ``z = 1`` from ``pose_c2w``.

        Returns the triangle hit ``(N,)`` (-1 for none) and the z-depth ``(N,)``
        (0 for none): the hit point is ``depth * ray`` in the camera frame.
        """
        pose = _check_pose(pose_c2w)
        tri, depth, _ = self._cast(pose, np.asarray(rays_cam, dtype=np.float64))
        return tri, depth

    def _cast(self, pose: np.ndarray, rays_cam: np.ndarray):
        R, t = pose[:3, :3], pose[:3, 3]
        dirs = _rotate(rays_cam, R)
        origins = np.broadcast_to(t, dirs.shape)
        tri = np.asarray(self._intersector.intersects_first(origins, dirs), dtype=np.int64)
        safe = np.maximum(tri, 0)
        n = np.take(self._normals, safe, axis=0)
        denom = np.einsum("ij,ij->i", n, dirs)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (np.take(self._offsets, safe) - np.einsum("ij,j->i", n, t)) / denom
        miss = (tri < 0) | ~(depth > 0)
        if miss.any():
            tri[miss] = -1
            depth[miss] = 0.0
        return tri, depth, (dirs, n, miss)

    def render(self, camera: PinholeCamera, pose_c2w: np.ndarray) -> Frame:
        """Render one view; ``pose_c2w`` is camera-to-world (OpenCV axes)."""
        pose = _check_pose(pose_c2w)
        rays = self._rays(camera)
        tri, depth, (dirs, normals, miss) = self._cast(pose, rays)
        w = self.world
        safe = np.maximum(tri, 0)
        pts = dirs * depth[:, None] + pose[:3, 3]
        rgb = shade(self, camera, pose, pts, dirs, normals, safe, depth, miss)
        instance = np.take(w.face_instance, safe)
        semantic = np.take(w.face_class, safe)
        room = np.take(w.face_room, safe)
        if miss.any():
            rgb[miss] = 0
            instance[miss] = 0
            semantic[miss] = 0
            room[miss] = -1
        H, W = camera.height, camera.width
        return Frame(
            rgb=rgb.reshape(H, W, 3),
            depth=depth.reshape(H, W),
            instance=instance.reshape(H, W),
            semantic=semantic.reshape(H, W),
            face=tri.reshape(H, W),
            room=room.reshape(H, W),
        )

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter ``t`` of the first hit of ``origins + t dirs`` (inf: none)."""
        tri = np.asarray(self._intersector.intersects_first(origins, dirs), dtype=np.int64)
        safe = np.maximum(tri, 0)
        n = np.take(self._normals, safe, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (np.take(self._offsets, safe) - np.einsum("ij,ij->i", n, origins)) / np.einsum("ij,ij->i", n, dirs)
        return np.where((tri >= 0) & (t > 0), t, np.inf)

    def plane_of(self, tri: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Unit normals ``(N, 3)`` and offsets ``(N,)`` (``n . x = offset``) of triangles."""
        return self._normals[tri], self._offsets[tri]
