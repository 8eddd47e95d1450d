"""What every simulated model shares: the frame an image is (by pixel hash), the
protocol's input checks in numpy, and Sim(3) parameters from matrices."""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any, Dict, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from lexisg_jax.errors import field_error
from lexisg_jax.protocols import check_frame_ids
from lexisg_jax.synthetic.groundtruth import GroundTruthSource

from .noise import GROUND_TRUTH_USE, SimulatedNoise


def _params_from_matrices(T: np.ndarray, log_scale: Optional[np.ndarray] = None) -> np.ndarray:
    """(N, 4, 4) rigid matrices -> (N, 8) Sim3 parameters (wxyz, xyz, log s)."""
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # xyzw
    logs = np.zeros((len(T), 1)) if log_scale is None else np.asarray(log_scale).reshape(-1, 1)
    return np.concatenate([q[:, 3:], q[:, :3], T[:, :3, 3], logs], axis=1)


def _image_key(image: np.ndarray) -> bytes:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.rint(np.clip(img.astype(np.float64), 0, 1) * 255).astype(np.uint8)
    return hashlib.blake2b(np.ascontiguousarray(img).tobytes(), digest_size=16).digest()


class _FrameIndex:
    """Finds the source frame an image is, by hashing pixels (forward search)."""

    def __init__(self, source: GroundTruthSource) -> None:
        self.source = source
        self.keys: Dict[bytes, int] = {}
        self.hashed: Dict[int, bytes] = {}
        self.cursor = 0

    def register(self, frame_ids: Sequence[int], images: np.ndarray) -> None:
        for i, img in zip(frame_ids, images):
            key = _image_key(img)
            self.keys.setdefault(key, int(i))
            self.hashed[int(i)] = key

    def lookup(self, image: np.ndarray, field: str) -> int:
        key = _image_key(image)
        if key in self.keys:
            self.cursor = self.keys[key]
            return self.keys[key]
        n = self.source.num_frames
        for step in range(n):
            i = (self.cursor + step) % n
            if i in self.hashed:
                continue
            k = _image_key(self.source.rgb(i))
            self.hashed[i] = k
            self.keys.setdefault(k, i)
            if k == key:
                self.cursor = i
                return i
        raise field_error(field, None, "image is not a frame of the simulated front end's source")


def _images_np(images: Any, field: str) -> np.ndarray:
    """The checks of :func:`lexisg_jax.protocols.check_images`, in numpy (no XLA
    compile per batch shape); returns the images unchanged as a numpy array."""
    if not hasattr(images, "shape"):
        raise field_error(field, None, f"expected an array, got {type(images).__name__}")
    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3 or 0 in arr.shape:
        raise field_error(field, None, f"shape {arr.shape}, expected (F, H, W, 3) with F, H, W >= 1")
    if arr.dtype != np.uint8:
        if not np.issubdtype(arr.dtype, np.floating):
            raise field_error(field, None, f"dtype {arr.dtype}, expected uint8 or floating point")
        bad = ~np.isfinite(arr) | (arr < 0) | (arr > 1)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise field_error(field, ", ".join(map(str, idx)), f"{arr[idx]} is not a finite value in [0, 1]")
    return arr


def _frame_ids_np(frame_ids: Any, count: int, source: GroundTruthSource) -> np.ndarray:
    ids = np.asarray(check_frame_ids(frame_ids, count))
    bad = ids >= source.num_frames
    if bad.any():
        k = int(np.argmax(bad))
        raise field_error("frame_ids", k, f"{ids[k]} >= number of frames {source.num_frames}")
    return ids.astype(np.int64)


class _SimulatedModel:
    """Shared construction of the simulated models (source, noise, image index)."""

    simulated = True
    name = "simulated"

    def __init__(self, source: GroundTruthSource, noise: SimulatedNoise = SimulatedNoise(),
                 index: Optional[_FrameIndex] = None) -> None:
        self.source = source
        self.noise = noise
        self._index = index or _FrameIndex(source)

    def describe(self) -> Dict[str, Any]:
        """Says what this is: simulated, its name and every noise level."""
        return {"simulated": True, "name": self.name, "ground_truth_use": GROUND_TRUTH_USE,
                "noise": dataclasses.asdict(self.noise)}
