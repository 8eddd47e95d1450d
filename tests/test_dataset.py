"""Dataset format: lossless round trip, clear errors, image-folder and video loaders."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.io.dataset import Dataset, ImageFolder, VideoFile, load_dataset, open_rgb_stream, save_dataset
from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.groundtruth import GroundTruthSource
from lexisg_jax.synthetic.sequence import SyntheticSequence
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world

N = 12


@pytest.fixture(scope="module")
def seq():
    world = make_world(WorldConfig(seed=21))
    walk = plan_walkthrough(world, WalkthroughConfig(n_frames=N * 20))
    sub = type(walk)(walk.poses_c2w[::20], walk.timestamps[::20], walk.room_ids[::20], walk.room_sequence, ())
    return SyntheticSequence(world, sub, PinholeCamera.from_fov(40, 30, 90.0))


@pytest.fixture(scope="module")
def saved(seq, tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "scene"
    save_dataset(root, seq, cloud_points=3000)
    return root


def test_round_trip_is_lossless(seq, saved):
    ds = load_dataset(saved, verify=True)
    assert isinstance(ds, GroundTruthSource) and ds.simulated and ds.num_frames == N
    assert ds.camera == seq.camera
    assert np.abs(ds.poses_c2w - seq.poses_c2w).max() < 1e-12
    assert np.array_equal(ds.timestamps, seq.timestamps)
    for i in range(N):
        assert np.array_equal(ds.rgb(i), seq.rgb(i))
        assert np.array_equal(ds.instance(i), seq.instance(i))
        assert np.array_equal(ds.semantic(i), seq.frame(i).semantic)
        # Depth is quantised to millimetres by the format, nothing else.
        assert np.array_equal(ds.depth_mm(i), np.rint(seq.depth(i) * 1000).astype(np.uint16))
        assert np.abs(ds.depth(i) - seq.depth(i)).max() <= 0.0005 + 1e-12
        assert ds.frame_info(i) == seq.frame_info(i)
    boxes = ds.room_boxes()
    assert boxes == seq.world.plan.room_boxes()
    assert ds.instances == seq.world.instances
    pts, inst, cls, rgba = ds.point_cloud()
    assert pts.shape == (3000, 3) and set(np.unique(inst)) <= set(ds.instances)


def test_saving_a_loaded_dataset_reproduces_it_bit_for_bit(saved, tmp_path):
    a = load_dataset(saved)
    save_dataset(tmp_path / "copy", a)
    b = load_dataset(tmp_path / "copy")
    assert np.array_equal(a.poses_c2w, b.poses_c2w) and np.array_equal(a.timestamps, b.timestamps)
    for i in range(N):
        assert np.array_equal(a.rgb(i), b.rgb(i)) and np.array_equal(a.depth_mm(i), b.depth_mm(i))
        assert np.array_equal(a.instance(i), b.instance(i))
    for x, y in zip(a.point_cloud(), b.point_cloud()):
        assert np.array_equal(x, y)
    for name in ("rooms.json", "objects.json", "frames.json", "groundtruth.txt", "intrinsics.json", "meta.json"):
        assert (saved / name).read_bytes() == (tmp_path / "copy" / name).read_bytes(), name


def _broken(saved, tmp_path, edit):
    root = tmp_path / "broken"
    shutil.copytree(saved, root)
    edit(root)
    return root


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: (r / "rgb" / "000005.png").unlink(), r"rgb/000005\.png: missing file"),
        (lambda r: (r / "meta.json").unlink(), r"meta\.json: missing file"),
        (lambda r: (r / "intrinsics.json").write_text("{\"width\": 40"), r"intrinsics\.json: not valid JSON"),
        (lambda r: (r / "gt_cloud.ply").unlink(), r"gt_cloud\.ply: missing file"),
        (lambda r: shutil.rmtree(r / "instance"), r"instance: missing folder"),
        (lambda r: (r / "groundtruth.txt").write_text(
            "\n".join((r / "groundtruth.txt").read_text().splitlines()[:4] + ["0.5 1 2 3 0 0 0"])),
         r"groundtruth\.txt:5: expected 8 values"),
        (lambda r: (r / "groundtruth.txt").write_text(
            "\n".join((r / "groundtruth.txt").read_text().splitlines()[:5])),
         r"groundtruth\.txt: 4 poses, meta\.json says 12"),
        (lambda r: (r / "frames.json").write_text(json.dumps([{"room_id": 0}])), r"frames\.json: expected a list of 12"),
    ],
)
def test_partial_or_corrupt_folder_names_the_file(saved, tmp_path, edit, message):
    root = _broken(saved, tmp_path, edit)
    with pytest.raises(LexisgError, match=message):
        load_dataset(root)


def test_corrupt_image_is_named_when_read(saved, tmp_path):
    def truncate(r):
        p = r / "depth" / "000003.png"
        p.write_bytes(p.read_bytes()[:40])

    root = _broken(saved, tmp_path, truncate)
    ds = load_dataset(root)  # folder structure is fine
    ds.depth(2)
    with pytest.raises(LexisgError, match=r"depth/000003\.png: not a readable image"):
        ds.depth(3)
    with pytest.raises(LexisgError, match=r"depth/000003\.png"):
        load_dataset(root, verify=True)

    def wrong_kind(r):
        img = cv2.imread(str(r / "rgb" / "000001.png"))
        cv2.imwrite(str(r / "depth" / "000001.png"), img)

    root2 = tmp_path / "b2"
    shutil.copytree(saved, root2)
    wrong_kind(root2)
    with pytest.raises(LexisgError, match=r"depth/000001\.png: expected a single-channel"):
        load_dataset(root2).depth(1)


def test_refuses_to_overwrite(saved, seq):
    with pytest.raises(LexisgError, match="not empty"):
        save_dataset(saved, seq)


def test_image_folder_and_video(seq, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in (0, 1, 2, 10):  # natural order: 10 after 2
        cv2.imwrite(str(folder / f"img{i}.png"), seq.rgb(i)[..., ::-1])
    (folder / "notes.txt").write_text("not an image")
    stream = open_rgb_stream(folder)
    assert isinstance(stream, ImageFolder) and len(stream) == 4
    assert [p.name for p in stream.paths] == ["img0.png", "img1.png", "img2.png", "img10.png"]
    assert np.array_equal(stream.rgb(3), seq.rgb(10))
    (folder / "img11.png").write_bytes(b"garbage")
    with pytest.raises(LexisgError, match="img11.png: not a readable image"):
        list(ImageFolder(folder))
    with pytest.raises(LexisgError, match="no images"):
        ImageFolder(tmp_path)

    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (40, 30))
    for i in range(N):
        writer.write(np.ascontiguousarray(seq.rgb(i)[..., ::-1]))
    writer.release()
    vid = open_rgb_stream(video)
    assert isinstance(vid, VideoFile)
    frames = vid.read_all()
    assert frames.shape == (N, 30, 40, 3)
    # Lossy codec: close to the frames written, and in RGB order (not BGR).
    err = np.abs(frames.astype(float) - np.stack([seq.rgb(i) for i in range(N)])).mean()
    err_bgr = np.abs(frames[..., ::-1].astype(float) - np.stack([seq.rgb(i) for i in range(N)])).mean()
    assert err < 12 and err < err_bgr
    assert len(list(VideoFile(video, stride=3))) == 4
    (tmp_path / "bad.mp4").write_bytes(b"nope")
    with pytest.raises(LexisgError, match="bad.mp4: OpenCV cannot decode"):
        VideoFile(tmp_path / "bad.mp4")
    with pytest.raises(LexisgError, match="missing: no such file"):
        open_rgb_stream(tmp_path / "missing")


def test_open_rgb_stream_opens_datasets(saved):
    ds = open_rgb_stream(saved)
    assert isinstance(ds, Dataset) and ds.rgb(0).shape == (30, 40, 3)
