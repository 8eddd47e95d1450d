"""The ``lexisg`` command: exit codes, one-line errors, ``optimize`` on the example graph."""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as onp
import pytest

from lexisg_jax.cli import EXIT_OK, EXIT_USER, build_parser, main

EXAMPLE_G2O = Path(__file__).resolve().parents[1] / "examples" / "data" / "rooms.g2o"


@pytest.fixture(autouse=True)
def _no_disk_cache(monkeypatch):
    monkeypatch.setenv("LEXISG_JAX_CACHE", "off")


@pytest.fixture()
def image_folder(tmp_path):
    d = tmp_path / "images"
    d.mkdir()
    for k in range(3):
        cv2.imwrite(str(d / f"frame_{k}.png"), onp.full((24, 32, 3), 40 * k, onp.uint8))
    return d


def _user_error(capsys, argv, pattern):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == EXIT_USER, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err
    assert re.search(pattern, lines[-1]), lines
    return lines[-1]


def test_help_lists_the_four_commands(capsys):
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for command in ("demo", "run", "eval", "optimize"):
        assert command in out


def test_user_mistakes_are_one_line_errors_with_exit_code_2(capsys, tmp_path, image_folder):
    _user_error(capsys, ["eval", str(tmp_path / "nope"), "--gt", str(tmp_path)], r"no scene_graph/ folder")
    _user_error(capsys, ["run", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                         "--reconstructor", "simulated", "--cues", "simulated"], r"no such file or folder")
    _user_error(capsys, ["run", str(image_folder), "--out", str(tmp_path / "o"),
                         "--reconstructor", "simulated", "--cues", "simulated"],
                r"simulated: needs a lexisg-rgbd dataset folder")
    _user_error(capsys, ["run", str(image_folder), "--out", str(tmp_path / "o"), "--reconstructor", "mapanything",
                         "--reconstructor-opt", f"checkpoint={tmp_path / 'model.safetensors'}", "--cues", "dinotxt"],
                r"weights file not found")
    _user_error(capsys, ["run", str(image_folder), "--out", str(tmp_path / "o"), "--reconstructor", "vggt",
                         "--mode", "sliding_window"], r"model files not given; pass --reconstructor-opt checkpoint=PATH")
    _user_error(capsys, ["run", str(image_folder), "--out", str(tmp_path / "o"), "--reconstructor", "nosuchmodel",
                         "--cues", "simulated"], r"unknown front end")
    _user_error(capsys, ["demo", "--rooms", "40", "--out", str(tmp_path / "d")], r"--rooms 40")
    _user_error(capsys, ["demo", "--batch-size", "zero"], r"invalid _positive_int value|not an integer")
    _user_error(capsys, ["optimize", str(tmp_path / "none.g2o"), "--out", str(tmp_path / "x.g2o")], r"no such file")
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 7 1 0 0\n", encoding="utf-8")
    _user_error(capsys, ["optimize", str(bad), "--out", str(tmp_path / "x.g2o")], r"bad\.g2o:2")


def test_optimize_prints_cost_before_and_after_and_writes_a_readable_graph(capsys, tmp_path):
    from lexisg_jax.io.g2o import read_g2o

    out = tmp_path / "solved.g2o"
    assert main(["optimize", str(EXAMPLE_G2O), "--out", str(out)]) == EXIT_OK
    text = capsys.readouterr().out
    m = re.search(r"cost before ([0-9.e+-]+), after ([0-9.e+-]+)", text)
    assert m, text
    before, after = float(m.group(1)), float(m.group(2))
    assert after < 0.5 * before
    graph, ids = read_g2o(out)
    original, ids0 = read_g2o(EXAMPLE_G2O)
    assert onp.array_equal(ids, ids0)
    assert int(onp.asarray(graph.edges.valid).sum()) == int(onp.asarray(original.edges.valid).sum())


@pytest.mark.slow
def test_small_demo_writes_outputs_and_pictures(capsys, tmp_path):
    out = tmp_path / "demo"
    code = main(["demo", "--out", str(out), "--front-end", "simulated", "--rooms", "3", "--width", "64", "--height", "48", "--fps", "3",
                 "--no-progress"])
    text = capsys.readouterr().out
    assert code == EXIT_OK
    assert re.search(r"ATE RMSE: [0-9.]+ m", text) and "room precision / recall" in text
    for name in ("map_top_down.png", "room_timeline.png", "keyframes.tum", "metrics.json", "ply/map.ply",
                 "scene_graph/scene_graph.json", "openlex3d/embeddings.npy"):
        assert (out / name).is_file(), name


def test_the_cli_module_loads_no_jax():
    import subprocess
    import sys

    code = "import sys, lexisg_jax.cli; print(sorted(m for m in ('jax', 'numpy', 'scipy', 'torch') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_lexisg_sets_single_threaded_blas_unless_the_user_set_it(monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    assert main(["eval", str(tmp_path / "missing")]) == EXIT_USER  # refused before JAX loads
    assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    assert main(["eval", str(tmp_path / "missing")]) == EXIT_USER
    assert os.environ["OPENBLAS_NUM_THREADS"] == "2"


def test_a_non_empty_out_is_refused_without_overwrite_and_only_outputs_are_cleared(capsys, tmp_path):
    from lexisg_jax.cli import OUTPUT_NAMES, _prepare_out

    out = tmp_path / "o"
    (out / "ply" / "objects").mkdir(parents=True)
    (out / "ply" / "objects" / "object_001_000_chair.ply").write_text("old", encoding="utf-8")
    (out / "metrics.json").write_text("{}", encoding="utf-8")
    _user_error(capsys, ["demo", "--out", str(out), "--rooms", "3"], r"--out .*not empty; pass --overwrite")
    assert (out / "metrics.json").is_file()
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    _user_error(capsys, ["demo", "--out", str(out), "--rooms", "3", "--overwrite"],
                r"--overwrite clears only lexisg outputs, but the folder also holds 'notes.txt'")
    assert (out / "notes.txt").is_file() and (out / "metrics.json").is_file()
    (out / "notes.txt").unlink()
    _prepare_out(out, overwrite=True)
    assert out.is_dir() and list(out.iterdir()) == []
    assert {"scene_graph", "ply", "metrics.json", "dataset", "map_top_down.png"} <= set(OUTPUT_NAMES)
    # The input may not live inside the folder that would be cleared.
    for sub in ("rgb", "depth", "instance"):
        (out / "dataset" / sub).mkdir(parents=True)
        cv2.imwrite(str(out / "dataset" / sub / "000000.png"), onp.zeros((8, 8), onp.uint8))
    (out / "dataset" / "meta.json").write_text('{"num_frames": 1}', encoding="utf-8")
    _user_error(capsys, ["run", str(out / "dataset"), "--out", str(out), "--reconstructor", "simulated",
                         "--cues", "simulated", "--overwrite"], r"holds the input .*dataset; write the outputs")
    assert (out / "dataset" / "meta.json").is_file()


def test_injected_failures_are_off_unless_asked_and_then_labelled():
    from types import SimpleNamespace

    from lexisg_jax.cli import _simulated_front_end, _summary

    class Source:  # the simulated front end only checks the type here
        pass

    import models.simulated as sim

    made = []
    real = sim.make_simulated_frontend
    sim.make_simulated_frontend = lambda source, noise: made.append(noise) or SimpleNamespace(reconstructor=None)
    try:
        _, _, note = _simulated_front_end(Source(), SimpleNamespace(noise="default", inject_failures=False, seed=1))
        assert made[-1].failure_prob == 0.0 and note == ""
        _, _, note = _simulated_front_end(Source(), SimpleNamespace(noise="zero", inject_failures=False, seed=1))
        assert made[-1].failure_prob == 0.0
        _, _, note = _simulated_front_end(Source(), SimpleNamespace(noise="zero", inject_failures=True, seed=1))
        assert made[-1].failure_prob == sim.SimulatedNoise().failure_prob > 0 and "injected failures ON" in note
    finally:
        sim.make_simulated_frontend = real
    room = SimpleNamespace(id=4, segment=(10, 20), reason="non-finite reconstruction", frame_ids=onp.arange(10, 21),
                           merged_from=())
    result = SimpleNamespace(live_rooms=lambda: [], failed_rooms=lambda: [room], rooms=[room], live_edges=lambda: [],
                             timing=SimpleNamespace(mapper=1.0, frames=21, front_end=0.5, optimizer=0.1))
    lines = _summary(result, injected=[frozenset(range(10, 21))])
    assert lines[-1].endswith("non-finite reconstruction [injected on purpose by the simulated front end: --inject-failures]")
    assert "injected" not in _summary(result)[-1]
