"""What a user sees from the demo and from ``run`` on a folder without ground truth.

One small demo (3 rooms, 64 x 48, noise off) is run once; the tests check that
``lexisg eval`` reproduces its printed numbers exactly, that its objects are one per
ground-truth object, that a second run into the folder is refused without
``--overwrite`` and leaves exactly its own outputs with it, and that ``lexisg run`` on
the demo's frames as a plain image folder (no ground truth) draws a floor plan: the
picture looks along the estimated up, within 5 degrees of the true floor normal.
"""

from __future__ import annotations

import json
import re
import shutil

import numpy as onp
import pytest
from scipy.spatial import cKDTree

from lexisg_jax.cli import EXIT_OK, EXIT_USER, main

pytest.importorskip("embreex", reason="the demo's renderer needs embreex")
pytest.importorskip("matplotlib", reason="the demo's pictures need matplotlib")


@pytest.fixture(autouse=True)
def _no_disk_cache(monkeypatch):
    monkeypatch.setenv("LEXISG_JAX_CACHE", "off")


DEMO = ["--front-end", "simulated", "--rooms", "3", "--width", "64", "--height", "48", "--fps", "3", "--noise", "zero",
        "--no-progress"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        code = main(["demo", "--out", str(out), *DEMO])
    text = buf.getvalue()
    assert code == EXIT_OK, text
    # A copy of the dataset outside --out, for the simulated front end of later runs.
    shutil.copytree(out / "dataset", out.parent / "source")
    return out, text


def _scores(text):
    lines = text.splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("rooms: "))
    end = next(k for k, line in enumerate(lines) if line.startswith("room precision / recall"))
    return lines[start : end + 1]


def test_eval_on_the_demo_outputs_prints_the_demos_numbers_exactly(demo, capsys):
    out, text = demo
    assert (out / "dataset" / "meta.json").is_file() and (out / "dataset" / "gt_cloud.ply").is_file()
    assert main(["eval", str(out)]) == EXIT_OK
    printed = capsys.readouterr().out.splitlines()
    assert printed == _scores(text)
    assert re.search(r"chamfer distance: \d\.\d{4} m", "\n".join(printed))
    assert main(["eval", str(out), "--gt", str(out / "dataset"), "--json"]) == EXIT_OK
    scores = json.loads(capsys.readouterr().out)
    saved = json.loads((out / "metrics.json").read_text(encoding="utf-8"))["lexisg"]
    assert scores == saved  # every digit


def test_demo_says_what_the_simulated_front_end_takes_from_ground_truth(demo):
    from lexisg_jax.plugins import load_front_end_entry

    _, text = demo
    sentence = load_front_end_entry("simulated").GROUND_TRUTH_USE
    assert "room ids, headings and poses never enter" in sentence
    assert f"What it takes from ground truth: {sentence}" in text.splitlines()


def test_noise_off_gives_one_object_per_visible_object(demo):
    from lexisg_jax.export import load_map
    from lexisg_jax.io.dataset import load_dataset
    from lexisg_jax.mapper.objects import apply_params
    from lexisg_jax.synthetic.groundtruth import STRUCTURE_CLASSES

    out, text = demo
    ds = load_dataset(out / "dataset")
    label = {o["id"]: o["label"] for o in ds.objects_json["instances"]}
    seen = set()
    for i in range(ds.num_frames):
        seen |= set(onp.unique(ds.instance(i)).tolist())
    visible = {k for k in seen if k in label and label[k] not in STRUCTURE_CLASSES}
    result = load_map(out / "scene_graph")
    count = sum(r.objects.count for r in result.live_rooms())
    assert f"objects: {count}" in text
    assert abs(count - len(visible)) <= 0.1 * len(visible), (count, len(visible))
    # No ground-truth object is drawn twice: each map object's points (aligned) fall on
    # one ground-truth instance, and no instance is claimed by two map objects.
    align = onp.asarray(json.loads((out / "metrics.json").read_text())["lexisg"]["alignment"])
    pts, inst, _, _ = ds.point_cloud()
    tree = cKDTree(pts)
    claimed = []
    for room in result.live_rooms():
        for k in range(room.objects.count):
            p = apply_params(align, result.object_points_world(room, k))
            ids = inst[tree.query(p)[1]]
            ids = ids[onp.isin(ids, list(visible))]
            assert ids.size, room.objects.labels[k]
            top = int(onp.bincount(ids).argmax())
            assert label[top] == room.objects.labels[k]
            claimed.append(top)
    assert len(claimed) == len(set(claimed)), sorted(claimed)


def test_run_without_ground_truth_draws_a_gravity_aligned_floor_plan(demo, tmp_path, capsys):
    from lexisg_jax.export import load_map
    from lexisg_jax.rooms.gravity import quat_wxyz_to_matrix
    from lexisg_jax.io.dataset import load_dataset
    from lexisg_jax.mapper.evaluation import score_map
    from lexisg_jax.viz import top_down_axis

    demo_out, _ = demo
    out = tmp_path / "out"
    shutil.copytree(demo_out, out)  # a previous run's outputs, to be replaced
    source = demo_out.parent / "source"  # the simulated front end's ground truth, outside --out
    images = tmp_path / "images"
    shutil.copytree(source / "rgb", images)  # a plain image folder: no ground truth
    ghost = out / "ply" / "objects" / "object_999_000_ghost.ply"
    ghost.write_text("stale", encoding="utf-8")
    argv = ["run", str(images), "--out", str(out), "--reconstructor", "simulated", "--cues", "simulated",
            "--segmenter", "simulated", "--simulated-source", str(source), "--no-progress",
            "--min-room-length", "13", "--persistence", "4"]
    assert main(argv) == EXIT_USER
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "not empty; pass --overwrite" in err[0]
    assert main(argv + ["--overwrite"]) == EXIT_OK
    text = capsys.readouterr().out
    # Exactly the new outputs: no dataset, no metrics (no ground truth), no stale object.
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["scene_graph", "ply", "openlex3d", "keyframes.tum", "map_top_down.png", "room_timeline.png"]
        + (["dsg.json"] if (out / "dsg.json").exists() else []))
    result = load_map(out / "scene_graph")
    n_obj = sum(r.objects.count for r in result.live_rooms())
    assert len(list((out / "ply" / "objects").iterdir())) == n_obj and f"objects: {n_obj}" in text
    # The picture looks along the map's estimated up; the true floor normal, brought into
    # the map frame by the trajectory alignment, is within 5 degrees of it.
    ds = load_dataset(source)
    scores = score_map(result, onp.arange(ds.num_frames, dtype=float), ds.poses_c2w)
    floor_normal = quat_wxyz_to_matrix(scores.alignment[:4]).T @ onp.array([0.0, 0.0, 1.0])
    axis = top_down_axis(result)
    assert onp.allclose(axis, result.up)
    angle = float(onp.degrees(onp.arccos(onp.clip(axis @ floor_normal, -1.0, 1.0))))
    assert angle < 5.0, angle
    # Without the up estimate the first camera's y axis is "up" only by accident: far off.
    assert float(onp.degrees(onp.arccos(abs(floor_normal[2])))) > 45.0


def test_run_on_a_dataset_writes_metrics_json(demo, tmp_path, capsys):
    out, _ = demo
    source = out.parent / "source"
    res = tmp_path / "res"
    assert main(["run", str(source), "--out", str(res), "--reconstructor", "simulated", "--cues", "simulated",
                 "--no-progress", "--max-frames", "60", "--no-objects"]) == EXIT_OK
    text = capsys.readouterr().out
    metrics = json.loads((res / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["simulated"] is True and metrics["lexisg"]["keyframes"] > 0
    assert f"ATE RMSE: {metrics['lexisg']['ate_rmse']:.4f} m" in text
