"""Pinhole camera model (OpenCV axes: x right, y down, z forward).

Pixel ``(row, col)`` has its centre at image coordinates ``(u, v) = (col, row)``
(the OpenCV convention: integer coordinates are pixel centres), so the ray of
pixel ``(row, col)`` is ``K^-1 [col, row, 1]`` in the camera frame. Depth is
*z-depth* (distance along the optical axis), not ray length.

Optional radial / tangential distortion in OpenCV's model (``distortion`` =
``(k1, k2, p1, p2[, k3])``, as ``cv2.projectPoints`` takes it): :meth:`project`
distorts, :meth:`rays_at` undistorts (``cv2.undistortPoints``), so a renderer that
casts :meth:`pixel_rays` produces distorted images, and ``K`` plus the coefficients
describe them exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

import cv2
import numpy as np

from ..errors import field_error

__all__ = ["PinholeCamera"]


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics ``fx, fy, cx, cy`` (pixels) and the resolution ``width x height``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: Tuple[float, ...] = ()
    """OpenCV ``(k1, k2, p1, p2[, k3])``; empty: an ideal pinhole."""

    def __post_init__(self) -> None:
        d = tuple(float(v) for v in self.distortion)
        if len(d) not in (0, 4, 5) or not all(math.isfinite(v) for v in d):
            raise field_error("PinholeCamera.distortion", None, f"{self.distortion}: expected 4 or 5 finite OpenCV coefficients")
        object.__setattr__(self, "distortion", d)
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise field_error(f"PinholeCamera.{name}", None, f"{v} is not a positive integer")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise field_error(f"PinholeCamera.{name}", None, f"{v} is not a positive number")
        for name in ("cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise field_error(f"PinholeCamera.{name}", None, "not finite")

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float = 90.0) -> "PinholeCamera":
        """Square pixels, principal point at the image centre, horizontal FoV in degrees."""
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return PinholeCamera(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def pixel_rays(self) -> np.ndarray:
        """``(H, W, 3)`` camera-frame rays ``K^-1 [col, row, 1]`` (z = 1)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return self.rays_at(np.stack([u, v], axis=-1))

    def rays_at(self, uv: np.ndarray) -> np.ndarray:
        """Camera-frame rays (z = 1) through image points ``(..., 2)`` = ``(u, v)``."""
        uv = np.asarray(uv, dtype=np.float64)
        if any(self.distortion):
            flat = uv.reshape(-1, 1, 2)
            xy = cv2.undistortPoints(flat, self.K, np.asarray(self.distortion), None, None, None,
                                         (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
            xy = xy.reshape(uv.shape)
            return np.concatenate([xy, np.ones(uv.shape[:-1] + (1,))], axis=-1)
        x = (uv[..., 0] - self.cx) / self.fx
        y = (uv[..., 1] - self.cy) / self.fy
        return np.stack([x, y, np.ones_like(x)], axis=-1)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """``(..., 3)`` camera-frame points -> ``(..., 2)`` image points ``(u, v)``."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[..., 2]
        x, y = p[..., 0] / z, p[..., 1] / z
        if any(self.distortion):
            k1, k2, p1, p2, k3 = (list(self.distortion) + [0.0])[:5]
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                    y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], -1)

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera at ``factor`` times the resolution (pixel-centre convention kept)."""
        w, h = int(round(self.width * factor)), int(round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return PinholeCamera(
            w, h, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            self.distortion,
        )

    def to_json(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            **({"distortion": list(self.distortion)} if self.distortion else {}),
        }
