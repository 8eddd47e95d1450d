"""The quick input scan: corrupt or mismatched frames and a lost meta.json, named at once."""

from __future__ import annotations

import json
import sys
import time

import cv2
import numpy as onp
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.io.dataset import ImageFolder, open_rgb_stream
from lexisg_jax.io.frame_scan import check_image_file, scan_input


def _images(folder, n=5, size=(24, 32), suffix=".png"):
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        cv2.imwrite(str(folder / f"frame_{k}{suffix}"), onp.full(size + (3,), (30 * k) % 256, onp.uint8))
    return folder


def test_whole_frames_pass_and_report_their_kind(tmp_path):
    d = _images(tmp_path / "png")
    assert scan_input(d) == {"kind": "images", "frames": 5}
    assert check_image_file(d / "frame_0.png") == (32, 24, 8, 2)
    j = _images(tmp_path / "jpg", suffix=".jpg")
    assert scan_input(j)["kind"] == "images"
    b = _images(tmp_path / "bmp", suffix=".bmp")
    assert scan_input(b)["kind"] == "images"


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".bmp"])
def test_a_truncated_frame_is_named(tmp_path, suffix):
    d = _images(tmp_path / "f", n=40, suffix=suffix)
    bad = d / f"frame_31{suffix}"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(LexisgError, match=r"frame_31.*(truncated|corrupt)"):
        scan_input(d)


def test_garbage_empty_and_mismatched_frames(tmp_path):
    d = _images(tmp_path / "g")
    (d / "frame_2.png").write_bytes(b"not an image at all, just text" * 10)
    with pytest.raises(LexisgError, match=r"frame_2\.png: not a PNG"):
        scan_input(d)
    d = _images(tmp_path / "e")
    (d / "frame_3.png").write_bytes(b"")
    with pytest.raises(LexisgError, match=r"frame_3\.png: empty file"):
        scan_input(d)
    d = _images(tmp_path / "m")
    cv2.imwrite(str(d / "frame_4.png"), onp.zeros((20, 32, 3), onp.uint8))
    with pytest.raises(LexisgError, match=r"frame_4\.png: size 32x20 differs from frame_0\.png's 32x24"):
        scan_input(d)


def test_a_dataset_without_meta_json_is_named_as_such(tmp_path):
    ds = tmp_path / "ds"
    _images(ds / "rgb")
    (ds / "groundtruth.txt").write_text("# nothing\n", encoding="utf-8")
    for call in (lambda: scan_input(ds), lambda: ImageFolder(ds), lambda: open_rgb_stream(ds)):
        with pytest.raises(LexisgError, match=r"meta\.json: missing; the folder has rgb, groundtruth\.txt"):
            call()
    with pytest.raises(LexisgError, match=r"no images"):
        scan_input(_images(tmp_path / "empty", n=0))


def test_a_dataset_scan_checks_every_listed_frame(tmp_path):
    ds = tmp_path / "ds"
    for sub in ("rgb", "depth", "instance"):
        (ds / sub).mkdir(parents=True)
        for i in range(3):
            cv2.imwrite(str(ds / sub / f"{i:06d}.png"), onp.zeros((8, 8, 3) if sub == "rgb" else (8, 8), onp.uint8))
    (ds / "meta.json").write_text(json.dumps({"format": "lexisg-rgbd", "version": 1, "num_frames": 3}))
    assert scan_input(ds, ground_truth_frames=True)["frames"] == 3
    (ds / "depth" / "000002.png").unlink()
    assert scan_input(ds)["kind"] == "dataset"  # rgb only
    with pytest.raises(LexisgError, match=r"depth/000002\.png: missing file \(meta\.json says 3 frames\)"):
        scan_input(ds, ground_truth_frames=True)


def test_the_scan_is_fast_and_loads_no_jax(tmp_path):
    import subprocess

    d = _images(tmp_path / "many", n=1000, size=(120, 160))
    code = ("import sys, time; t = time.perf_counter(); from lexisg_jax.io.frame_scan import scan_input; "
            f"r = scan_input({str(d)!r}); print(time.perf_counter() - t, 'jax' in sys.modules, r['frames'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[1] == "False" and out[2] == "1000"
    assert float(out[0]) < 2.0  # about 0.05 s on a 2-core VM; generous for a loaded machine
    t = time.perf_counter()
    scan_input(d)
    assert time.perf_counter() - t < 2.0
