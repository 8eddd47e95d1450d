"""A fast check of an input's frame files before anything heavy is loaded.

Decoding every frame of a long sequence takes seconds to minutes, so a truncated or
corrupt file used to surface only when the mapper reached it. :func:`scan_input`
reads only a few bytes of each file (the standard library, no image decoder, no
JAX) and raises :class:`~lexisg_jax.errors.LexisgError` naming the file:

* **PNG**: the 8-byte signature, the IHDR chunk (its width, height, bit depth and
  colour type must agree across the frames of one stream) and the final IEND chunk
  (a truncated file has none).
* **JPEG**: the start-of-image marker and an end-of-image marker in the last bytes.
* **BMP**: the ``BM`` tag and the file size its header states.
* **TIFF**: the byte-order header.

A file that passes can still fail to decode (a corrupt compressed stream); that is
reported, naming the file, when the frame is read.

:func:`scan_input` also tells the kinds of input apart: a ``lexisg-rgbd`` dataset
folder (``meta.json``; one that lost its ``meta.json`` but still has ``rgb/`` or
``groundtruth.txt`` is named as such), a plain image folder, or a video file.
"""

from __future__ import annotations

import json
import os
import re
import struct
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

from ..errors import LexisgError

__all__ = ["IMAGE_SUFFIXES", "check_image_file", "image_files", "no_images_error", "scan_input"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_DATASET_MARKERS = ("rgb", "groundtruth.txt", "intrinsics.json", "frames.json")


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def image_files(folder: Path) -> List[Path]:
    """The image files of ``folder`` in natural order of their names."""
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                  key=lambda p: _natural_key(p.name))


def check_image_file(path: Path) -> Optional[Tuple[int, ...]]:
    """Raise if ``path`` is not a structurally whole image file; returns the PNG header
    ``(width, height, bit depth, colour type)`` (None for other formats)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(32)
            f.seek(max(0, size - 32))
            tail = f.read(32)
    except OSError as err:
        raise LexisgError(f"{path}: cannot be read ({err.strerror or err})") from None
    if size == 0:
        raise LexisgError(f"{path}: empty file")
    suffix = path.suffix.lower()
    if suffix == ".png":
        if not head.startswith(_PNG_SIG) or head[12:16] != b"IHDR":
            raise LexisgError(f"{path}: not a PNG file (bad signature or header)")
        if not tail.endswith(_PNG_END):
            raise LexisgError(f"{path}: truncated or corrupt PNG (no end chunk)")
        width, height, depth, color = struct.unpack(">IIBB", head[16:26])
        return width, height, depth, color
    if suffix in (".jpg", ".jpeg"):
        if not head.startswith(b"\xff\xd8"):
            raise LexisgError(f"{path}: not a JPEG file (bad start marker)")
        if b"\xff\xd9" not in tail:
            raise LexisgError(f"{path}: truncated or corrupt JPEG (no end marker)")
        return None
    if suffix == ".bmp":
        if not head.startswith(b"BM") or struct.unpack("<I", head[2:6])[0] != size:
            raise LexisgError(f"{path}: truncated or corrupt BMP (header size differs from the file's)")
        return None
    if suffix in (".tif", ".tiff") and head[:4] not in (b"II*\x00", b"MM\x00*"):
        raise LexisgError(f"{path}: not a TIFF file (bad header)")
    return None


def no_images_error(folder: Path) -> LexisgError:
    """The error for a folder without images (naming a dataset that lost its meta.json)."""
    marks = [m for m in _DATASET_MARKERS if (folder / m).exists()]
    if marks:
        return LexisgError(f"{folder / 'meta.json'}: missing; the folder has {', '.join(marks)} like a "
                           "lexisg-rgbd dataset but no meta.json (restore it, or pass the rgb/ folder "
                           "as a plain image folder)")
    return LexisgError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in folder")


def _scan(paths: List[Path]) -> None:
    first: Optional[Tuple[Path, Tuple[int, ...]]] = None
    for p in paths:
        hdr = check_image_file(p)
        if hdr is None:
            continue
        if first is None:
            first = (p, hdr)
        elif hdr != first[1]:
            (w0, h0, d0, c0), (w, h, d, c) = first[1], hdr
            what = f"size {w}x{h}" if (w, h) != (w0, h0) else f"bit depth {d} / colour type {c}"
            raise LexisgError(f"{p}: {what} differs from {first[0].name}'s "
                              + (f"{w0}x{h0}" if (w, h) != (w0, h0) else f"{d0} / {c0}"))


def _dataset(root: Path, images: bool) -> Dict[str, object]:
    meta_path = root / "meta.json"
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        n = int(meta["num_frames"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise LexisgError(f"{meta_path}: not a readable lexisg-rgbd meta.json ({err})") from None
    for sub in ("rgb", "depth", "instance") if images else ("rgb",):
        folder = root / sub
        paths = [folder / f"{i:06d}.png" for i in range(n)]
        missing = next((p for p in paths if not p.is_file()), None)
        if missing is not None:
            raise LexisgError(f"{missing}: missing file (meta.json says {n} frames)")
        _scan(paths)
    return {"kind": "dataset", "frames": n, "meta": meta}


def scan_input(path: Union[str, os.PathLike], ground_truth_frames: bool = False) -> Dict[str, object]:
    """Check the input of ``lexisg run`` quickly; returns ``{"kind": "dataset" |
    "images" | "video", "frames": count or None}``. ``ground_truth_frames``: also scan
    a dataset's depth and instance frames (the simulated front ends read them)."""
    p = Path(path)
    if p.is_file():
        if p.stat().st_size == 0:
            raise LexisgError(f"{p}: empty file")
        return {"kind": "video", "frames": None}
    if not p.is_dir():
        raise LexisgError(f"{p}: no such file or folder")
    if (p / "meta.json").is_file():
        return _dataset(p, ground_truth_frames)
    paths = image_files(p)
    if not paths:
        raise no_images_error(p)
    _scan(paths)
    return {"kind": "images", "frames": len(paths)}
