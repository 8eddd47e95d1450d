"""The synthetic world's ground truth in OpenLex3D's form, scored with the OpenLex3D metric."""

from __future__ import annotations

import numpy as onp
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.metrics import (
    PredictionTriplet,
    category_frequency_topn,
    openlex3d_frequencies,
    synthetic_openlex3d_ground_truth,
    synthetic_prompts,
    world_openlex3d_ground_truth,
)
from lexisg_jax.metrics.openlex3d import CATEGORIES, top_n_labels
from lexisg_jax.metrics.synthetic_gt import clutter_neighbours, object_label_sets
from lexisg_jax.synthetic.groundtruth import InstanceInfo, OrientedBox, class_id

EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _info(iid: int, label: str, room: int, height: float = 1.0) -> InstanceInfo:
    return InstanceInfo(iid, label, class_id(label), room, OrientedBox((0.0, 0.0, height / 2), (1.0, 1.0, height), EYE))


def _patch(x0: float, y0: float, n: int = 10, step: float = 0.02, z: float = 0.5) -> onp.ndarray:
    """A flat ``n x n`` grid of points (spacing ``step``) with corner ``(x0, y0)``."""
    g = onp.arange(n) * step
    xx, yy = onp.meshgrid(x0 + g, y0 + g)
    return onp.stack([xx.ravel(), yy.ravel(), onp.full(n * n, z)], axis=1)


@pytest.fixture()
def tiny():
    """Room 0 (living room): floor, wall, a table, a chair 0.1 m from it, a chair 2 m
    away; room 1 (bedroom): a low cabinet and a chair 0.05 m from the table but in
    another room; a door frame between them; and unlabelled points (id 0)."""
    instances = {
        1: _info(1, "floor", 0),
        2: _info(2, "wall", 0),
        3: _info(3, "table", 0),
        4: _info(4, "chair", 0),
        5: _info(5, "chair", 0),
        6: _info(6, "door_frame", -1),
        7: _info(7, "cabinet", 1, height=0.5),
        8: _info(8, "chair", 1),
    }
    kinds = {0: "living_room", 1: "bedroom"}
    parts = {
        1: _patch(0.0, 0.0, z=0.0),
        2: _patch(0.0, 5.0, z=1.0),
        3: _patch(0.0, 0.0),  # table top x, y in [0, 0.18]
        4: _patch(0.28, 0.0),  # 0.10 m from the table
        5: _patch(2.2, 0.0),  # 2 m away
        6: _patch(5.0, 5.0),
        7: _patch(8.0, 8.0),
        8: _patch(0.0, 0.23),  # 0.05 m from the table, other room
    }
    pts = [parts[k] for k in sorted(parts)] + [_patch(20.0, 20.0, n=3)]
    ids = [onp.full(parts[k].shape[0], k) for k in sorted(parts)] + [onp.zeros(9, int)]
    return onp.concatenate(pts), onp.concatenate(ids), instances, kinds


def test_label_sets_and_point_indices(tiny):
    pts, ids, instances, kinds = tiny
    gt = synthetic_openlex3d_ground_truth(pts, ids, instances, kinds)
    onp.testing.assert_array_equal(gt.object_ids, ids)
    onp.testing.assert_array_equal(gt.points, pts)
    o = gt.objects
    assert set(o) == set(instances)
    # Synonyms: class name, class aliases, room aliases, size rule; spaces stripped.
    assert o[3].synonyms == ("table", "coffeetable")
    assert o[3].vis_sim == ("desk", "counter")
    assert o[3].depictions == ()
    assert o[4].synonyms == ("chair",) and o[4].vis_sim == ("stool", "armchair")
    assert o[7].synonyms == ("cabinet", "cupboard", "nightstand")
    assert o[7].vis_sim == ("shelf", "dresser")
    assert o[6].synonyms == ("doorframe",)
    assert o[1].synonyms == ("floor",) and o[2].synonyms == ("wall",)
    # Clutter: within 0.15 m and in the same room; symmetric; structure never.
    assert o[3].clutter == (4,)
    assert o[4].clutter == (3,)
    assert o[5].clutter == ()
    assert o[8].clutter == ()
    assert o[1].clutter == () and o[2].clutter == ()


def test_clutter_distance_threshold(tiny):
    pts, ids, _, _ = tiny
    near = clutter_neighbours(pts, ids, [3, 4, 5], distance=0.09)
    assert near[3] == () and near[4] == ()
    far = clutter_neighbours(pts, ids, [3, 4, 5], distance=1.95)
    assert far[3] == (4,) and far[4] == (3, 5)  # chair 5: 1.74 m from chair 4, 2.02 m from the table


def test_size_rule_and_room_synonyms():
    tall = object_label_sets(_info(1, "cabinet", 0, height=2.0), "bedroom")
    mid = object_label_sets(_info(2, "cabinet", 0, height=1.2), "bedroom")
    kitchen = object_label_sets(_info(3, "cabinet", 0, height=0.9), "kitchen")
    assert "wardrobe" in tall.synonyms and "nightstand" not in tall.synonyms
    assert "wardrobe" not in mid.synonyms and "nightstand" not in mid.synonyms
    assert kitchen.synonyms == ("cabinet", "cupboard", "kitchen cabinet")
    # A visually similar label never repeats a synonym.
    for label in ("table", "desk", "chair", "sofa", "bed", "cabinet", "shelf", "plant", "toilet", "sink", "tv", "lamp"):
        r = object_label_sets(_info(9, label, 0), "living_room")
        assert not {s.replace(" ", "") for s in r.synonyms} & {v.replace(" ", "") for v in r.vis_sim}


def test_prompts_cover_every_label(tiny):
    pts, ids, instances, kinds = tiny
    prompts = synthetic_prompts(instances, kinds)
    gt = synthetic_openlex3d_ground_truth(pts, ids, instances, kinds)
    stripped = {p.replace(" ", "") for p in prompts}
    assert len(stripped) == len(prompts)  # once each
    for lab in gt.objects.values():
        assert set(lab.synonyms) | set(lab.vis_sim) <= stripped
    assert "coffee table" in prompts and "nightstand" in prompts


def test_bad_input_names_the_point(tiny):
    pts, ids, instances, kinds = tiny
    bad = ids.copy()
    bad[17] = 99
    with pytest.raises(LexisgError, match=r"instance_ids\[17\].*99"):
        synthetic_openlex3d_ground_truth(pts, bad, instances, kinds)
    with pytest.raises(LexisgError, match="instance_ids"):
        synthetic_openlex3d_ground_truth(pts, ids[:-1], instances, kinds)


def _one_hot_features(prompts, labels_per_object):
    """Text features = identity; object features = one-hot of the label given."""
    text = onp.eye(len(prompts))
    index = {p: k for k, p in enumerate(prompts)}
    return text, onp.stack([text[index[lab]] for lab in labels_per_object])


def test_perfect_prediction_scores_synonyms_one(tiny):
    pts, ids, instances, kinds = tiny
    gt = synthetic_openlex3d_ground_truth(pts, ids, instances, kinds)
    prompts = synthetic_prompts(instances, kinds)
    order = sorted(instances)
    raw = {k: object_label_sets(instances[k], kinds.get(instances[k].room_id)) for k in order}
    text, emb = _one_hot_features(prompts, [raw[k].synonyms[0] for k in order])
    keep = ids > 0
    row = {k: r for r, k in enumerate(order)}
    triplet = PredictionTriplet(emb, onp.asarray([row[i] for i in ids[keep]]), pts[keep])
    # The prediction's own points: no downsampling, every GT point is matched exactly.
    labels = top_n_labels(emb[triplet.index], text, prompts, top_n=1)
    res = category_frequency_topn(triplet.points, labels, gt)
    assert res.freqs["synonyms"] == pytest.approx(1.0, abs=1e-12)
    assert sum(res.freqs.values()) == pytest.approx(1.0, abs=1e-12)
    assert res.num_objects == 5  # table, 3 chairs, cabinet; structure is excluded
    assert set(res.point_categories[onp.isin(ids, [1, 2, 6])]) == {"none"}
    # Through the whole pipeline (5 cm voxels, top-5): still all synonyms.
    full = openlex3d_frequencies(triplet, text, prompts, gt, top_n=5)
    assert full.freqs["synonyms"] == pytest.approx(1.0, abs=1e-12)


def test_known_mixture_of_categories(tiny):
    """Table predicted as 'desk' (VS), chair 4 as 'table' (C: the table is its
    clutter), chair 5 as 'table' (I), chair 8 as 'chair' (S), cabinet missing (M)."""
    pts, ids, instances, kinds = tiny
    gt = synthetic_openlex3d_ground_truth(pts, ids, instances, kinds)
    prompts = synthetic_prompts(instances, kinds)
    pred = {3: "desk", 4: "table", 5: "table", 8: "chair", 1: "floor", 2: "wall", 6: "door frame"}
    order = sorted(pred)
    text, emb = _one_hot_features(prompts, [pred[k] for k in order])
    keep = onp.isin(ids, order)
    row = {k: r for r, k in enumerate(order)}
    triplet = PredictionTriplet(emb, onp.asarray([row[i] for i in ids[keep]]), pts[keep])
    labels = top_n_labels(emb[triplet.index], text, prompts, top_n=1)
    res = category_frequency_topn(triplet.points, labels, gt)
    expected = {"synonyms": 1 / 5, "depictions": 0.0, "vis_sim": 1 / 5, "clutter": 1 / 5, "missing": 1 / 5,
                "incorrect": 1 / 5}
    for c in CATEGORIES:
        assert res.freqs[c] == pytest.approx(expected[c], abs=1e-12), c


@pytest.fixture(scope="module")
def small_world():
    from lexisg_jax.synthetic import FloorPlanConfig, WorldConfig, make_world

    return make_world(WorldConfig(seed=3, plan=FloorPlanConfig(n_rooms=3)))


def test_world_ground_truth_end_to_end(small_world):
    world = small_world
    gt, prompts = world_openlex3d_ground_truth(world, points_per_m2=400.0, seed=0)
    # Every point keeps its instance id; every instance has labels.
    assert set(onp.unique(gt.object_ids).tolist()) <= set(world.instances)
    assert set(gt.objects) == set(world.instances)
    area = float(world.mesh.area_faces[world.face_exposed].sum())
    assert gt.points.shape[0] == int(round(area * 400.0))
    for iid, info in world.instances.items():
        assert info.label.replace("_", "") == gt.objects[iid].synonyms[0]
    # Perfect features: each object's points, the feature of its class name.
    objs = [i for i, info in world.instances.items() if info.is_object and (gt.object_ids == i).any()]
    name = {i: world.instances[i].label.replace("_", " ") for i in objs}
    text, emb = _one_hot_features(prompts, [name[i] for i in objs])
    keep = onp.isin(gt.object_ids, objs)
    row = {k: r for r, k in enumerate(objs)}
    triplet = PredictionTriplet(emb, onp.asarray([row[i] for i in gt.object_ids[keep]]), gt.points[keep])
    res = openlex3d_frequencies(triplet, text, prompts, gt, top_n=5)
    assert res.num_objects == len(objs)
    assert sum(res.freqs.values()) == pytest.approx(1.0, abs=1e-9)
    assert res.freqs["depictions"] == 0.0
    # Only voxel-boundary effects keep S below 1 (a GT point whose nearest downsampled
    # point took a touching object's feature, or lies > 5 cm away).
    assert res.freqs["synonyms"] > 0.95
    assert res.freqs["missing"] < 0.03
    # Wrong for every object (each labelled as a class it is not): S drops to 0.
    other = {i: ("toilet" if world.instances[i].label != "toilet" else "lamp") for i in objs}
    text2, emb2 = _one_hot_features(prompts, [other[i] for i in objs])
    res2 = openlex3d_frequencies(PredictionTriplet(emb2, triplet.index, triplet.points), text2, prompts, gt, top_n=1)
    assert res2.freqs["synonyms"] == 0.0
    assert res2.freqs["incorrect"] + res2.freqs["vis_sim"] + res2.freqs["missing"] + res2.freqs["clutter"] == \
        pytest.approx(1.0, abs=1e-9)


def test_simulated_segmenter_features_score_synonyms(small_world):
    """The simulated front end's zero-noise object features (concept vectors of the
    class names) against its text encoder's prompt features: almost all synonyms."""
    sim = pytest.importorskip("models.simulated")
    world = small_world
    gt, prompts = world_openlex3d_ground_truth(world, points_per_m2=400.0, seed=1)
    noise = sim.SimulatedNoise.zero(seed=0)
    objs = [i for i, info in world.instances.items() if info.is_object and (gt.object_ids == i).any()]
    emb = onp.stack([sim.concept_vector(sim.prompt_concept(world.instances[i].label), noise.feature_dim, 0)
                     for i in objs])
    enc = sim.SimulatedCueEncoder(None, noise)  # encode_text reads no frames
    text = onp.asarray(enc.encode_text(prompts))
    keep = onp.isin(gt.object_ids, objs)
    row = {k: r for r, k in enumerate(objs)}
    triplet = PredictionTriplet(emb, onp.asarray([row[i] for i in gt.object_ids[keep]]), gt.points[keep])
    res = openlex3d_frequencies(triplet, text, prompts, gt, top_n=5)
    assert res.freqs["synonyms"] > 0.95
    assert res.freqs["incorrect"] < 0.03


def test_dataset_ground_truth_matches_world(small_world, tmp_path):
    """The on-disk dataset path gives the world's label sets on the dataset's own cloud."""
    from lexisg_jax.io.dataset import load_dataset, save_dataset
    from lexisg_jax.metrics import dataset_openlex3d_ground_truth
    from lexisg_jax.synthetic import PinholeCamera, SyntheticSequence, WalkthroughConfig, plan_walkthrough

    world = small_world
    walk = plan_walkthrough(world, WalkthroughConfig(n_frames=2))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(32, 24, 90.0))
    ds = load_dataset(save_dataset(tmp_path / "scene", seq, cloud_points=20_000))
    gt, prompts = dataset_openlex3d_ground_truth(ds)
    pts, inst, _, _ = ds.point_cloud()
    onp.testing.assert_array_equal(gt.object_ids, inst)
    onp.testing.assert_array_equal(gt.points, pts)
    wgt, wprompts = world_openlex3d_ground_truth(world, points_per_m2=100.0)
    assert prompts == wprompts
    assert set(gt.objects) == set(wgt.objects)
    for iid in gt.objects:
        assert gt.objects[iid].synonyms == wgt.objects[iid].synonyms
        assert gt.objects[iid].vis_sim == wgt.objects[iid].vis_sim
