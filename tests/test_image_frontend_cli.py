"""The image front-end wired in: novelty cues through the unchanged scoring, intrinsics
files, and ``lexisg run`` / ``lexisg demo`` on small rendered inputs."""

from __future__ import annotations

import json
import re
from importlib.metadata import EntryPoint

import cv2
import numpy as np
import pytest

pytest.importorskip("pycolmap", reason="the image front-end needs the 'image' extra (pycolmap)")

import lexisg_jax.cli as cli  # noqa: E402
from lexisg_jax import plugins  # noqa: E402
from lexisg_jax.rooms.cues import (  # noqa: E402
    DEFAULT_INTERIOR_PROMPTS,
    DEFAULT_TEMPERATURE,
    DEFAULT_TRANSITION_PROMPTS,
    cue_scores,
    encode_cue_prompts,
)
from lexisg_jax.errors import LexisgError  # noqa: E402
from lexisg_jax.io.intrinsics_file import read_intrinsics  # noqa: E402
from lexisg_jax.protocols import CueEncoder, Reconstructor  # noqa: E402
from models.image.frontend import NoveltyCueEncoder, lagged_novelty, make_image_frontend  # noqa: E402


@pytest.fixture(autouse=True)
def _no_disk_cache(monkeypatch):
    monkeypatch.setenv("LEXISG_JAX_CACHE", "off")


@pytest.fixture()
def image_entry(monkeypatch):
    """The ``image`` entry point, also where the installed metadata predates it."""
    found = plugins.front_end_entry_points()
    if "image" not in found:
        found = {**found, "image": EntryPoint("image", "models.image.frontend", "lexisg_jax.front_ends")}
        monkeypatch.setattr(plugins, "front_end_entry_points", lambda: found)


def _room(colour, seed: int, n: int = 12) -> np.ndarray:
    """``n`` frames of a textured view drifting sideways (one 'room' look)."""
    rng = np.random.default_rng(seed)
    base = np.clip(rng.normal(0, 40, (60, 100, 3)) + np.asarray(colour, float), 0, 255).astype(np.uint8)
    base = cv2.resize(base, (200, 120), interpolation=cv2.INTER_LINEAR)
    return np.stack([base[:, 2 * k:2 * k + 160] for k in range(n)])


def test_novelty_becomes_the_transition_score_of_the_unchanged_cue_scoring():
    enc = NoveltyCueEncoder(lag=2, window=4, threshold=0.1, sharpness=30.0)
    assert isinstance(enc, CueEncoder)
    prompts = encode_cue_prompts(enc, DEFAULT_TRANSITION_PROMPTS, DEFAULT_INTERIOR_PROMPTS)
    frames = np.concatenate([_room((200, 60, 60), 0), _room((60, 60, 200), 1)])
    feats = np.asarray(enc.encode_images(frames), np.float64)
    nov = np.asarray(enc.novelty)
    score = np.asarray(cue_scores(feats, prompts, DEFAULT_TEMPERATURE).score)
    expect = 1.0 / (1.0 + np.exp(-30.0 * (nov - 0.1)))
    np.testing.assert_allclose(score, expect, atol=2e-3)
    # Novelty is low inside a look and high for the lag frames after the change.
    assert nov[3:12].max() < 0.1
    assert (nov[12:14] > 0.1).all()
    # The descriptor part keeps frames of one look alike (loop-closure cosines).
    unit = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    assert unit[0] @ unit[8] > 0.9 > unit[0] @ unit[20]


def test_lagged_novelty_reads_only_the_lagged_window():
    hist = np.eye(4)
    d = np.array([0.0, 0, 0, 1.0])
    assert lagged_novelty(hist, d, lag=0, window=1) == 0.0      # the frame just before is d itself
    assert lagged_novelty(hist, d, lag=1, window=3) == 1.0      # rows 0..2 are orthogonal to d
    assert lagged_novelty(hist[:1], d, lag=1, window=3) == 0.0  # too little history yet


def test_intrinsics_files_json_four_numbers_or_a_matrix(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"fx": 100, "fy": 101, "cx": 80, "cy": 60}), encoding="utf-8")
    (tmp_path / "b.txt").write_text("100 101 80 60\n", encoding="utf-8")
    (tmp_path / "c.txt").write_text("100 0 80\n0 101 60\n0 0 1\n", encoding="utf-8")
    for name in ("a.json", "b.txt", "c.txt"):
        assert read_intrinsics(tmp_path / name) == (100.0, 101.0, 80.0, 60.0)
    (tmp_path / "bad.txt").write_text("1 2 3\n", encoding="utf-8")
    with pytest.raises(LexisgError, match=r"3 numbers, expected 4"):
        read_intrinsics(tmp_path / "bad.txt")
    with pytest.raises(LexisgError, match=r"cannot be read"):
        read_intrinsics(tmp_path / "missing.txt")


def test_the_factory_builds_protocol_models_and_refuses_a_bad_fov():
    fe = make_image_frontend(fov_deg=70.0)
    assert isinstance(fe.reconstructor, Reconstructor) and isinstance(fe.cue_encoder, CueEncoder)
    assert fe.segmenter is None and "no segmenter" in fe.segmenter_note
    assert fe.reconstructor.config.fov_deg == 70.0
    with pytest.raises(LexisgError, match=r"--fov 500"):
        make_image_frontend(fov_deg=500.0)


def _errors(capsys, argv):
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    return code, lines


def _flat_folder(tmp_path):
    flat = tmp_path / "flat"
    flat.mkdir()
    for k in range(4):
        cv2.imwrite(str(flat / f"{k:03d}.png"), np.full((48, 64, 3), 90, np.uint8))
    return flat


@pytest.mark.slow
def test_run_on_frames_that_cannot_register_says_why_in_one_line(capsys, tmp_path, image_entry):
    flat = _flat_folder(tmp_path)
    code, lines = _errors(capsys, ["run", str(flat), "--out", str(tmp_path / "o3"), "--no-progress", "--fov", "70"])
    assert code == cli.EXIT_NO_MAP, lines
    assert re.search(r"no room could be reconstructed: .*too few registered frames: 0 of 4", lines[-1]), lines


def test_run_defaults_to_the_image_front_end_with_one_line_errors(capsys, tmp_path, image_entry):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, lines = _errors(capsys, ["run", str(empty), "--out", str(tmp_path / "o1")])
    assert code == cli.EXIT_USER and re.search(r"no (supported )?image", lines[-1]), lines
    video = tmp_path / "broken.mp4"
    video.write_bytes(b"\x00" * 64)
    code, lines = _errors(capsys, ["run", str(video), "--out", str(tmp_path / "o2")])
    assert code == cli.EXIT_USER and len(lines) == 1, lines
    flat = _flat_folder(tmp_path)
    code, lines = _errors(capsys, ["run", str(flat), "--out", str(tmp_path / "o4"), "--fov", "400"])
    assert code == cli.EXIT_USER and "--fov 400" in lines[-1]
    code, lines = _errors(capsys, ["run", str(flat), "--out", str(tmp_path / "o5"), "--front-end", "simulated",
                                   "--fov", "60"])
    assert code == cli.EXIT_USER and "only used by the image front end" in lines[-1]


def _rendered_folder(tmp_path, n: int = 10):
    """``n`` rendered 320x240 frames of a synthetic walk (a stretch where the camera
    walks), written as ordinary PNG files: an image folder, no dataset metadata."""
    from lexisg_jax.synthetic import (FloorPlanConfig, PinholeCamera, SyntheticSequence, WalkthroughConfig,
                                      WorldConfig, make_world, plan_walkthrough)

    world = make_world(WorldConfig(seed=0, plan=FloorPlanConfig(n_rooms=3)))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=0, revisits=0, fps=3.0))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(320, 240, 90.0))
    centres = walk.poses_c2w[:, :3, 3]
    moving = np.linalg.norm(np.diff(centres, axis=0), axis=1) > 0.05
    start = int(np.argmax(np.convolve(moving, np.ones(n), "valid")))
    folder = tmp_path / "photos"
    folder.mkdir()
    for k in range(n):
        cv2.imwrite(str(folder / f"IMG_{k:04d}.png"), seq.rgb(start + k)[..., ::-1])
    return folder


@pytest.mark.slow
def test_run_on_a_folder_of_plain_images_writes_graph_ply_trajectory_and_pictures(capsys, tmp_path, image_entry):
    folder = _rendered_folder(tmp_path)
    out = tmp_path / "out"
    code = cli.main(["run", str(folder), "--out", str(out), "--fov", "90", "--no-progress"])
    text = capsys.readouterr()
    assert code == cli.EXIT_OK, text.err
    assert "front end: image-only" in text.out and "no segmenter" in text.out
    for name in ("scene_graph/scene_graph.json", "ply/map.ply", "keyframes.tum", "map_top_down.png",
                 "room_timeline.png"):
        assert (out / name).is_file(), name
    rows = [r for r in (out / "keyframes.tum").read_text(encoding="utf-8").splitlines() if r and r[0] != "#"]
    assert len(rows) >= 8  # most of the 10 frames registered and got a keyframe pose
    assert np.isfinite(np.loadtxt(rows)).all()


@pytest.mark.slow
def test_demo_maps_the_rendered_pixels_with_the_image_front_end(capsys, tmp_path, image_entry):
    out = tmp_path / "demo"
    code = cli.main(["demo", "--out", str(out), "--front-end", "image", "--rooms", "3", "--no-progress"])
    text = capsys.readouterr().out
    assert code == cli.EXIT_OK, text
    assert "IMAGE-ONLY front end" in text and "objects from the SIMULATED segmenter" in text
    assert json.loads((out / "metrics.json").read_text(encoding="utf-8"))["front_end"] == "image"


@pytest.mark.slow
@pytest.mark.parametrize("count", [8, 16])  # 16: past the keyframe path's 12-frame threshold
def test_a_still_camera_maps_to_one_finite_room_with_a_warning(count):
    from lexisg_jax.mapper.batch import map_sequence
    from lexisg_jax.mapper.config import MapperConfig
    from models.image.reconstructor import ImageFrontendWarning

    frames = np.repeat(_room((120, 160, 90), 3, n=1), count, axis=0)  # identical frames
    fe = make_image_frontend(fov_deg=60.0)
    with pytest.warns(ImageFrontendWarning, match=r"camera standing still"):
        res = map_sequence(frames, fe.reconstructor, fe.cue_encoder, None,
                           MapperConfig(lift_objects=False, min_room_length=4, persistence=2))
    assert len(res.live_rooms()) == 1 and not res.failed_rooms()
    assert np.isfinite(np.asarray(res.graph.poses.wxyz_xyz_logs)).all()
    assert np.isfinite(res.live_rooms()[0].local_poses).all()
