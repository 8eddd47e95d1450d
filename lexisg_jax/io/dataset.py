"""RGB-D datasets with ground truth on disk, and loaders for plain RGB streams.

Dataset layout (``lexisg-rgbd``, version 1)
-------------------------------------------
A dataset is a folder::

    meta.json          format name and version, number of frames, depth scale, class
                       names, "simulated" (true for rendered worlds), how it was made
    intrinsics.json    pinhole camera: width, height, fx, fy, cx, cy (pixels); pixel
                       (row, col) has its centre at (u, v) = (col, row)
    groundtruth.txt    TUM trajectory "timestamp tx ty tz qx qy qz qw", one line per
                       frame, camera-to-world, OpenCV camera axes (x right, y down,
                       z forward), metres; 17 significant digits
    frames.json        per-frame ground truth: room_id, door_fraction,
                       corridor_fraction, door_in_view, corridor_in_view
    rooms.json         rooms (id, name, kind), connections (doors / open-plan) and
                       "room_boxes": Hydra-style room id -> list of oriented boxes
                       {"center": [x, y, z], "extents": [dx, dy, dz] (full side
                       lengths), "rotation": 3x3 box-to-world, row-major}
    objects.json       every instance id: label, class_id, room_id, oriented box
    gt_cloud.ply       ground-truth point cloud (binary PLY: float32 x y z, uchar
                       red green blue alpha, int instance, uchar semantic), sampled
                       uniformly over the visible surfaces
    rgb/000000.png     8-bit RGB (3 channels)
    depth/000000.png   16-bit z-depth in millimetres (0 = no measurement); z-depth is
                       the distance along the optical axis, not the ray length
    instance/000000.png  16-bit instance ids (0 = none); the semantic class of a
                       pixel is objects.json's class_id of its instance

Frame ``i`` uses the file stem ``%06d`` of ``i``. Depth is quantised to 1 mm by the
format (a 16-bit PNG holds up to 65.535 m); everything else is stored exactly, so
saving what was loaded writes the same files again (``load(save(load(d)))`` equals
``load(d)``, bit for bit).

Every problem with a dataset folder (a missing file, a file that does not decode,
a wrong image size or dtype, a malformed JSON or pose line, frame counts that do
not agree) raises :class:`~lexisg_jax.errors.LexisgError` naming the file (and the
line, for the pose file). The folder is checked when it is opened; image files are
decoded when a frame is read (``verify=True`` decodes all of them at open).

Plain RGB streams
-----------------
:class:`ImageFolder` reads a folder of images (png/jpg/jpeg/bmp/tif, sorted by
natural order of their names), :class:`VideoFile` a video file through OpenCV;
:func:`open_rgb_stream` picks the right one (or :class:`Dataset` for a dataset
folder). All yield ``(H, W, 3)`` uint8 RGB.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Union

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ..errors import LexisgError
from ..synthetic.camera import PinholeCamera
from ..synthetic.groundtruth import CLASS_NAMES, FrameInfo, InstanceInfo, OrientedBox
from .frame_scan import image_files, no_images_error
from .trajectory import Trajectory, read_tum, write_tum

__all__ = [
    "DATASET_FORMAT",
    "DATASET_VERSION",
    "DEPTH_SCALE",
    "Dataset",
    "ImageFolder",
    "VideoFile",
    "load_dataset",
    "open_rgb_stream",
    "save_dataset",
]

PathLike = Union[str, os.PathLike]
DATASET_FORMAT = "lexisg-rgbd"
DATASET_VERSION = 1
#: Depth PNG units per metre.
DEPTH_SCALE = 1000.0
_FRAME_KEYS = ("room_id", "door_fraction", "corridor_fraction", "door_in_view", "corridor_in_view")


def _stem(i: int) -> str:
    return f"{i:06d}"


# --- writing ----------------------------------------------------------------------


def _write_png(path: Path, image: np.ndarray) -> None:
    img = image[..., ::-1] if image.ndim == 3 else image
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise LexisgError(f"{path}: could not write image")


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n", encoding="utf-8")


def depth_to_png(depth_m: np.ndarray) -> np.ndarray:
    """Metric depth -> uint16 millimetres (0 stays 0; > 65.535 m is refused)."""
    mm = np.rint(np.asarray(depth_m, dtype=np.float64) * DEPTH_SCALE)
    if (mm > 65535).any() or (mm < 0).any() or not np.isfinite(mm).all():
        raise LexisgError("depth: values outside [0, 65.535] m cannot be stored in a 16-bit PNG")
    return mm.astype(np.uint16)


def poses_to_tum(stamps: np.ndarray, poses_c2w: np.ndarray) -> Trajectory:
    """Camera-to-world 4x4 poses as a :class:`Trajectory` (wxyz quaternions)."""
    q_xyzw = Rotation.from_matrix(poses_c2w[:, :3, :3]).as_quat()
    q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    return Trajectory.from_arrays(stamps, poses_c2w[:, :3, 3], q_wxyz)


def tum_to_poses(traj: Trajectory) -> np.ndarray:
    params = np.asarray(traj.poses.wxyz_xyz_logs, dtype=np.float64)
    q = params[:, [1, 2, 3, 0]]
    T = np.tile(np.eye(4), (len(params), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).as_matrix()
    T[:, :3, 3] = params[:, 4:7]
    return T


def save_dataset(
    root: PathLike,
    source: Any,
    *,
    cloud_points: int = 200_000,
    overwrite: bool = False,
    progress: bool = False,
) -> Path:
    """Write ``source`` (a :class:`~lexisg_jax.synthetic.sequence.SyntheticSequence`
    or a loaded :class:`Dataset`) as a dataset folder; returns its path.

    A synthetic sequence is rendered frame by frame as it is written; its point cloud
    has ``cloud_points`` samples. A :class:`Dataset` is copied (its cloud as loaded).
    """
    root = Path(root)
    if root.exists() and any(root.iterdir()) and not overwrite:
        raise LexisgError(f"{root}: folder exists and is not empty (pass overwrite=True)")
    for sub in ("rgb", "depth", "instance"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    n = int(source.num_frames)
    camera: PinholeCamera = source.camera
    if isinstance(source, Dataset):
        rooms, objects, meta_source, simulated = source.rooms, source.objects_json, source.meta.get("source", {}), source.simulated
        cloud = source.point_cloud()
    else:
        rooms, objects, meta_source = source.world.ground_truth_json()
        simulated = True
        cloud = source.world.sample_point_cloud(cloud_points, seed=0)
    # A loaded dataset keeps the quaternions it read, so they are written back unchanged.
    traj = source.trajectory if isinstance(source, Dataset) else poses_to_tum(
        np.asarray(source.timestamps), np.asarray(source.poses_c2w))
    write_tum(root / "groundtruth.txt", traj,
              header="timestamp tx ty tz qx qy qz qw (camera-to-world, OpenCV camera axes, metres)")
    _write_json(root / "intrinsics.json", {**camera.to_json(), "model": "pinhole", "pixel_center": "integer", "depth": "z"})
    _write_json(root / "rooms.json", rooms)
    _write_json(root / "objects.json", objects)
    _write_cloud(root / "gt_cloud.ply", *cloud)
    infos = []
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="writing frames")
    for i in it:
        s = _stem(i)
        _write_png(root / "rgb" / f"{s}.png", source.rgb(i))
        _write_png(root / "depth" / f"{s}.png", depth_to_png(source.depth(i)))
        inst = np.asarray(source.instance(i))
        if inst.max(initial=0) > 65535 or inst.min(initial=0) < 0:
            raise LexisgError(f"instance/{s}.png: instance ids outside [0, 65535]")
        _write_png(root / "instance" / f"{s}.png", inst.astype(np.uint16))
        fi = source.frame_info(i)
        infos.append({k: getattr(fi, k) for k in _FRAME_KEYS})
    _write_json(root / "frames.json", infos)
    _write_json(
        root / "meta.json",
        {
            "format": DATASET_FORMAT,
            "version": DATASET_VERSION,
            "num_frames": n,
            "depth_scale": DEPTH_SCALE,
            "classes": list(CLASS_NAMES),
            "simulated": bool(simulated),
            "source": meta_source,
        },
    )
    return root


def _write_cloud(path: Path, points: np.ndarray, instance: np.ndarray, semantic: np.ndarray,
                 colors: np.ndarray) -> None:
    pts = np.asarray(points, dtype=np.float32).astype(np.float64)
    mesh = trimesh.Trimesh(vertices=pts, faces=np.zeros((0, 3), dtype=np.int64), process=False)
    mesh.visual.vertex_colors = np.asarray(colors, dtype=np.uint8)
    mesh.vertex_attributes["instance"] = np.asarray(instance, dtype=np.int32)
    mesh.vertex_attributes["semantic"] = np.asarray(semantic, dtype=np.uint8)
    path.write_bytes(mesh.export(file_type="ply", encoding="binary", include_attributes=True))


# --- reading ----------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise LexisgError(f"{path}: missing file")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LexisgError(f"{path}: not valid JSON ({e})") from None


def _read_image(path: Path, channels: int, dtype: type, shape: Sequence[int]) -> np.ndarray:
    if not path.is_file():
        raise LexisgError(f"{path}: missing file")
    flag = cv2.IMREAD_UNCHANGED
    img = cv2.imread(str(path), flag)
    if img is None:
        raise LexisgError(f"{path}: not a readable image (corrupt or truncated)")
    if channels == 3:
        if img.ndim != 3 or img.shape[2] != 3:
            raise LexisgError(f"{path}: expected a 3-channel RGB image, got shape {img.shape}")
        img = img[..., ::-1]
    elif img.ndim != 2:
        raise LexisgError(f"{path}: expected a single-channel image, got shape {img.shape}")
    if img.dtype != dtype:
        raise LexisgError(f"{path}: dtype {img.dtype}, expected {np.dtype(dtype)}")
    if tuple(img.shape[:2]) != tuple(shape):
        raise LexisgError(f"{path}: size {img.shape[1]}x{img.shape[0]}, intrinsics.json says {shape[1]}x{shape[0]}")
    return np.ascontiguousarray(img)


def _field(path: Path, obj: Mapping, key: str, kind: type) -> Any:
    if not isinstance(obj, Mapping) or key not in obj:
        raise LexisgError(f"{path}: missing key {key!r}")
    v = obj[key]
    if kind is float and isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        raise LexisgError(f"{path}: {key!r} should be {kind.__name__}, got {v!r}")
    return v


class Dataset:
    """A dataset folder opened for reading (frames are decoded on access).

    Satisfies :class:`~lexisg_jax.synthetic.groundtruth.GroundTruthSource`.
    """

    def __init__(self, root: PathLike, verify: bool = False) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise LexisgError(f"{self.root}: dataset folder does not exist")
        r = self.root
        meta = _read_json(r / "meta.json")
        if _field(r / "meta.json", meta, "format", str) != DATASET_FORMAT:
            raise LexisgError(f"{r / 'meta.json'}: format {meta['format']!r}, expected {DATASET_FORMAT!r}")
        if _field(r / "meta.json", meta, "version", int) != DATASET_VERSION:
            raise LexisgError(f"{r / 'meta.json'}: unsupported version {meta['version']}")
        n = _field(r / "meta.json", meta, "num_frames", int)
        self.meta: Dict[str, Any] = meta
        self.simulated = bool(meta.get("simulated", False))
        intr = _read_json(r / "intrinsics.json")
        try:
            self.camera = PinholeCamera(
                _field(r / "intrinsics.json", intr, "width", int),
                _field(r / "intrinsics.json", intr, "height", int),
                _field(r / "intrinsics.json", intr, "fx", float),
                _field(r / "intrinsics.json", intr, "fy", float),
                _field(r / "intrinsics.json", intr, "cx", float),
                _field(r / "intrinsics.json", intr, "cy", float),
            )
        except LexisgError as e:
            raise LexisgError(f"{r / 'intrinsics.json'}: {e}") from None
        gt = r / "groundtruth.txt"
        if not gt.is_file():
            raise LexisgError(f"{gt}: missing file")
        traj = read_tum(gt)
        if len(traj) != n:
            raise LexisgError(f"{gt}: {len(traj)} poses, meta.json says {n} frames")
        self.trajectory = traj
        self.timestamps = np.asarray(traj.stamps, dtype=np.float64)
        self.poses_c2w = tum_to_poses(traj)
        frames = _read_json(r / "frames.json")
        if not isinstance(frames, list) or len(frames) != n:
            raise LexisgError(f"{r / 'frames.json'}: expected a list of {n} frame records")
        self._infos: List[FrameInfo] = []
        for i, f in enumerate(frames):
            try:
                self._infos.append(
                    FrameInfo(
                        room_id=_field(r / "frames.json", f, "room_id", int),
                        door_fraction=_field(r / "frames.json", f, "door_fraction", float),
                        corridor_fraction=_field(r / "frames.json", f, "corridor_fraction", float),
                        door_in_view=_field(r / "frames.json", f, "door_in_view", bool),
                        corridor_in_view=_field(r / "frames.json", f, "corridor_in_view", bool),
                    )
                )
            except LexisgError as e:
                raise LexisgError(f"{e} (frame {i})") from None
        self.rooms: Dict[str, Any] = _read_json(r / "rooms.json")
        for key in ("rooms", "connections", "room_boxes"):
            _field(r / "rooms.json", self.rooms, key, (list if key != "room_boxes" else dict))
        self.objects_json: Dict[str, Any] = _read_json(r / "objects.json")
        self.instances: Dict[int, InstanceInfo] = {}
        for d in _field(r / "objects.json", self.objects_json, "instances", list):
            try:
                info = InstanceInfo(int(d["id"]), str(d["label"]), int(d["class_id"]), int(d["room_id"]),
                                    OrientedBox.from_json(d["box"]))
            except (KeyError, TypeError, ValueError) as e:
                raise LexisgError(f"{r / 'objects.json'}: bad instance record {d!r} ({e})") from None
            self.instances[info.id] = info
        if not (r / "gt_cloud.ply").is_file():
            raise LexisgError(f"{r / 'gt_cloud.ply'}: missing file")
        for sub in ("rgb", "depth", "instance"):
            d = r / sub
            if not d.is_dir():
                raise LexisgError(f"{d}: missing folder")
            names = {p.name for p in d.iterdir()}
            for i in range(n):
                if f"{_stem(i)}.png" not in names:
                    raise LexisgError(f"{d / (_stem(i) + '.png')}: missing file ({n} frames expected)")
        self._n = n
        self._cloud: Optional[tuple] = None
        if verify:
            for i in range(n):
                self.rgb(i), self.depth(i), self.instance(i)
            self.point_cloud()

    # GroundTruthSource
    @property
    def num_frames(self) -> int:
        return self._n

    def __len__(self) -> int:
        return self._n

    def _index(self, index: int) -> int:
        i = int(index)
        if not 0 <= i < self._n:
            raise LexisgError(f"frame[{i}]: outside [0, {self._n})")
        return i

    @property
    def _shape(self) -> tuple:
        return (self.camera.height, self.camera.width)

    def rgb(self, index: int) -> np.ndarray:
        """``(H, W, 3)`` uint8."""
        return _read_image(self.root / "rgb" / f"{_stem(self._index(index))}.png", 3, np.uint8, self._shape)

    def depth_mm(self, index: int) -> np.ndarray:
        """``(H, W)`` uint16 millimetres as stored."""
        return _read_image(self.root / "depth" / f"{_stem(self._index(index))}.png", 1, np.uint16, self._shape)

    def depth(self, index: int) -> np.ndarray:
        """``(H, W)`` float64 z-depth in metres (0 = none)."""
        return self.depth_mm(index).astype(np.float64) / DEPTH_SCALE

    def instance(self, index: int) -> np.ndarray:
        """``(H, W)`` int32 instance ids (0 = none)."""
        return _read_image(self.root / "instance" / f"{_stem(self._index(index))}.png", 1, np.uint16,
                           self._shape).astype(np.int32)

    def semantic(self, index: int) -> np.ndarray:
        """``(H, W)`` uint8 class ids from the instance map and objects.json."""
        inst = self.instance(index)
        lut = np.zeros(max(self.instances, default=0) + 1, dtype=np.uint8)
        for k, v in self.instances.items():
            lut[k] = v.class_id
        if inst.max(initial=0) >= len(lut):
            raise LexisgError(f"instance/{_stem(index)}.png: instance {inst.max()} not in objects.json")
        return lut[inst]

    def frame_info(self, index: int) -> FrameInfo:
        return self._infos[self._index(index)]

    @property
    def room_ids(self) -> np.ndarray:
        return np.array([f.room_id for f in self._infos], dtype=np.int64)

    def room_boxes(self) -> Dict[int, List[OrientedBox]]:
        """Hydra-style room id -> list of oriented boxes."""
        return {int(k): [OrientedBox.from_json(b) for b in v] for k, v in self.rooms["room_boxes"].items()}

    def point_cloud(self) -> tuple:
        """``(points (N, 3) float64, instance (N,) int32, semantic (N,) uint8, colors (N, 4) uint8)``."""
        if self._cloud is None:
            path = self.root / "gt_cloud.ply"
            try:
                pc = trimesh.load(str(path), file_type="ply", process=False)
                raw = pc.metadata["_ply_raw"]["vertex"]["data"]
                colors = np.stack([raw[c] for c in ("red", "green", "blue", "alpha")], axis=1).astype(np.uint8)
                self._cloud = (
                    np.asarray(pc.vertices, dtype=np.float64),
                    np.asarray(raw["instance"], dtype=np.int32),
                    np.asarray(raw["semantic"], dtype=np.uint8),
                    colors,
                )
            except Exception as e:  # trimesh raises many types for a bad file
                raise LexisgError(f"{path}: not a readable PLY point cloud with instance/semantic ({e})") from None
        return self._cloud


def load_dataset(root: PathLike, verify: bool = False) -> Dataset:
    """Open a dataset folder (see the module docstring for the layout)."""
    return Dataset(root, verify=verify)


# --- plain RGB streams ----------------------------------------------------------------


class ImageFolder:
    """RGB images in a folder, in natural order of their file names."""

    def __init__(self, root: PathLike) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise LexisgError(f"{self.root}: image folder does not exist")
        self.paths = image_files(self.root)
        if not self.paths:
            raise no_images_error(self.root)
        self._shape: Optional[tuple] = None

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def num_frames(self) -> int:
        return len(self.paths)

    def rgb(self, index: int) -> np.ndarray:
        path = self.paths[int(index)]
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise LexisgError(f"{path}: not a readable image (corrupt or truncated)")
        if self._shape is None:
            self._shape = img.shape
        elif img.shape != self._shape:
            raise LexisgError(f"{path}: size {img.shape[1]}x{img.shape[0]} differs from the first image's "
                              f"{self._shape[1]}x{self._shape[0]}")
        return np.ascontiguousarray(img[..., ::-1])

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self.rgb(i)


class VideoFile:
    """Frames of a video file (anything OpenCV's FFmpeg backend reads), as RGB.

    ``stride`` keeps every ``stride``-th frame; ``max_frames`` stops early.
    """

    def __init__(self, path: PathLike, stride: int = 1, max_frames: Optional[int] = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise LexisgError(f"{self.path}: video file does not exist")
        if stride < 1:
            raise LexisgError(f"stride: {stride} < 1")
        self.stride, self.max_frames = int(stride), max_frames
        cap = cv2.VideoCapture(str(self.path))
        ok = cap.isOpened()
        first = cap.read()[1] if ok else None
        self.fps = float(cap.get(cv2.CAP_PROP_FPS)) if ok else 0.0
        cap.release()
        if first is None:
            raise LexisgError(f"{self.path}: OpenCV cannot decode this video")

    def __iter__(self) -> Iterator[np.ndarray]:
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = kept = 0
            while self.max_frames is None or kept < self.max_frames:
                ok, img = cap.read()
                if not ok:
                    break
                if i % self.stride == 0:
                    kept += 1
                    yield np.ascontiguousarray(img[..., ::-1])
                i += 1
        finally:
            cap.release()

    def read_all(self) -> np.ndarray:
        """All kept frames, ``(N, H, W, 3)`` uint8."""
        frames = list(self)
        return np.stack(frames)


def open_rgb_stream(path: PathLike) -> Union[Dataset, ImageFolder, VideoFile]:
    """A dataset folder (has meta.json), an image folder, or a video file."""
    p = Path(path)
    if p.is_dir():
        return Dataset(p) if (p / "meta.json").exists() else ImageFolder(p)
    if p.is_file():
        return VideoFile(p)
    raise LexisgError(f"{p}: no such file or folder")
