"""OpenLex3D frequency metric on a constructed scene with known category fractions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.metrics.openlex3d import (
    CATEGORIES,
    ObjectLabels,
    OpenLex3DGroundTruth,
    PredictionTriplet,
    category_frequency_topn,
    downsample_triplet,
    load_openlex3d_labels,
    load_triplet,
    openlex3d_frequencies,
    save_triplet,
    top_n_labels,
)

#: The fractions the constructed scene is built to give (chair: 4 S, 2 D, 1 VS, 1 C,
#: 1 I, 1 M of 10 points; table: 3 S, 2 I of 5), averaged over the two objects.
WANT = {
    "synonyms": (4 / 10 + 3 / 5) / 2,
    "depictions": (2 / 10) / 2,
    "vis_sim": (1 / 10) / 2,
    "clutter": (1 / 10) / 2,
    "missing": (1 / 10) / 2,
    "incorrect": (1 / 10 + 2 / 5) / 2,
}
PROMPTS = ["chair", "picture of chair", "stool", "table", "sofa", "lamp", "wall"]


def _line(n: int, y: float) -> np.ndarray:
    """n points 0.2 m apart along x (each its own 5 cm voxel)."""
    return np.column_stack([0.2 * np.arange(n), np.full(n, y), np.zeros(n)])


def _scene():
    """GT: chair (10 points), table (5), wall (3, excluded), rug (2, no synonyms), unlabelled (2)."""
    objects = {
        1: ObjectLabels(synonyms=["chair"], depictions=["picture of chair"], vis_sim=["stool"], clutter=[2]),
        2: ObjectLabels(synonyms=["table", "desk"]),
        3: ObjectLabels(synonyms=["wall"]),
        4: ObjectLabels(vis_sim=["carpet"]),
    }
    points = np.concatenate([_line(10, 0.0), _line(5, 1.0), _line(3, 2.0), _line(2, 3.0), _line(2, 4.0)])
    ids = np.array([1] * 10 + [2] * 5 + [3] * 3 + [4] * 2 + [-1] * 2)
    gt = OpenLex3DGroundTruth(points, ids, objects)
    # Predicted top-3 labels at each GT point; chair point 9 is not predicted (missing).
    chair = [
        ["chair", "sofa", "lamp"],  # S
        ["sofa", "lamp", "chair"],  # S: any of the top N counts, best category wins
        ["picture of chair", "chair", "sofa"],  # S beats D
        ["stool", "chair", "lamp"],  # S
        ["picture of chair", "sofa", "lamp"],  # D
        ["pictureofchair", "stool", "table"],  # D (spaces are ignored) beats VS, C
        ["stool", "table", "lamp"],  # VS beats C
        ["table", "sofa", "lamp"],  # C: a synonym of clutter neighbour 2
        ["sofa", "lamp", "wall"],  # I
    ]
    table = [
        ["table", "sofa", "lamp"],  # S
        ["desk", "sofa", "lamp"],  # S (second synonym)
        ["lamp", "sofa", "table"],  # S
        ["chair", "sofa", "lamp"],  # I: object 2 has no clutter list
        ["sofa", "stool", "lamp"],  # I
    ]
    other = [["chair", "sofa", "lamp"]] * (3 + 2 + 2)
    pred_points = np.concatenate([points[:9], points[10:]])
    pred_labels = np.array(chair + table + other, dtype=object)
    want = WANT
    return gt, pred_points, pred_labels, want


def test_constructed_case_gives_exact_fractions():
    gt, pts, labels, want = _scene()
    r = category_frequency_topn(pts, labels, gt)
    assert r.num_objects == 2
    for c in CATEGORIES:
        assert r.freqs[c] == pytest.approx(want[c], abs=1e-15), c
    assert sum(r.freqs.values()) == pytest.approx(1.0, abs=1e-15)
    cats = list(r.point_categories)
    assert cats[:10] == ["synonyms"] * 4 + ["depictions"] * 2 + ["vis_sim", "clutter", "incorrect", "missing"]
    assert cats[15:] == ["none"] * 7  # wall (excluded), rug (no synonyms), unlabelled


def test_top1_only_sees_the_first_label():
    gt, pts, labels, _ = _scene()
    r = category_frequency_topn(pts, labels[:, :1], gt)
    # chair top-1: S I D VS D D VS C I (+ missing); table: S S I I I
    assert r.freqs["synonyms"] == pytest.approx((1 / 10 + 2 / 5) / 2)
    assert r.freqs["incorrect"] == pytest.approx((2 / 10 + 3 / 5) / 2)


def test_exclusion_list_is_configurable():
    gt, pts, labels, _ = _scene()
    r = category_frequency_topn(pts, labels, gt, excluded_labels=())
    assert r.num_objects == 3  # the wall now counts (its 3 points are labelled "chair")
    assert r.freqs["incorrect"] == pytest.approx((1 / 10 + 2 / 5 + 1.0) / 3)


def _triplet_for(gt_points: np.ndarray, labels: list[str], drop: int) -> tuple[PredictionTriplet, np.ndarray]:
    """One predicted object per distinct label; embedding = that prompt's text feature."""
    rng = np.random.default_rng(0)
    text = np.linalg.qr(rng.normal(size=(16, len(PROMPTS))))[0].T  # orthonormal rows
    obj_of_label = {lab: k for k, lab in enumerate(dict.fromkeys(labels))}
    embeddings = np.stack([3.0 * text[PROMPTS.index(lab)] for lab in obj_of_label])
    keep = np.arange(len(gt_points)) != drop
    pts = gt_points[keep]
    index = np.array([obj_of_label[lab] for lab, k in zip(labels, keep) if k])
    # Densify: a second point 1 cm from each, same object (the 5 cm voxel merges them).
    pts = np.concatenate([pts, pts + [0.01, 0.0, 0.0]])
    index = np.concatenate([index, index])
    return PredictionTriplet(embeddings, index, pts), text


def test_end_to_end_from_a_saved_triplet(tmp_path):
    gt, _, _, _ = _scene()
    top1 = ["chair"] * 4 + ["picture of chair"] * 2 + ["stool", "table", "sofa", "chair"]
    top1 += ["table", "table", "table", "chair", "sofa"] + ["chair"] * 7
    triplet, text = _triplet_for(gt.points, top1, drop=9)
    save_triplet(tmp_path / "scene", triplet)
    back = load_triplet(tmp_path / "scene")
    np.testing.assert_array_equal(back.points, triplet.points)
    np.testing.assert_array_equal(back.index, triplet.index)
    np.testing.assert_array_equal(back.embeddings, triplet.embeddings)
    down, feats = downsample_triplet(back)
    assert down.shape[0] == len(gt.points) - 1  # pairs 1 cm apart merged
    r = openlex3d_frequencies(back, text, PROMPTS, gt, top_n=1)
    want = WANT
    for c in CATEGORIES:
        assert r.freqs[c] == pytest.approx(want[c], abs=1e-15), c


def test_top_n_order_and_label_file(tmp_path):
    text = np.eye(4)
    feats = np.array([[0.1, 0.9, 0.5, -1.0], [2.0, 0.0, 0.0, 1.0]])
    got = top_n_labels(feats, text, ["a", "b", "c", "d"], top_n=3)
    assert got[0].tolist() == ["b", "c", "a"] and got[1, :2].tolist() == ["a", "d"]  # 3rd: a tie
    got = top_n_labels(feats, text, ["a", "b", "c", "d"], top_n=2)
    assert got.tolist() == [["b", "c"], ["a", "d"]]
    f = tmp_path / "labels.json"
    f.write_text(json.dumps({"dataset": {"samples": [
        {"object_id": 5, "labels": {"image_attributes": {
            "synonyms": ["coffee table"], "depictions": [], "vis_sim": ["desk"], "clutter": ["6"]}}}
    ]}}))
    labels = load_openlex3d_labels(f)
    assert labels[5].synonyms == ("coffeetable",) and labels[5].clutter == (6,)
    f.write_text("{}")
    with pytest.raises(LexisgError, match="labels.json: not an OpenLex3D label file"):
        load_openlex3d_labels(f)


def test_bad_inputs_raise():
    with pytest.raises(LexisgError, match=r"triplet.index\[1\]: object 5"):
        PredictionTriplet(np.zeros((2, 4)), np.array([0, 5]), np.zeros((2, 3)))
    with pytest.raises(LexisgError, match="gt.object_ids"):
        OpenLex3DGroundTruth(np.zeros((3, 3)), np.zeros(2, dtype=int), {})
    gt = OpenLex3DGroundTruth(np.zeros((1, 3)), np.array([3]), {3: ObjectLabels(synonyms=["wall"])})
    with pytest.raises(LexisgError, match="no object is evaluated"):
        category_frequency_topn(np.zeros((1, 3)), np.array([["wall"]], dtype=object), gt)
