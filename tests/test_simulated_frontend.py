"""Simulated front end: exact with zero noise; configured statistics with noise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import CueEncoder, ObjectSegmenter, Reconstructor
from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.sequence import SyntheticSequence
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world
from models.simulated import (
    SimulatedNoise,
    SimulatedReconstructor,
    SimulatedSegmenter,
    make_simulated_frontend,
    prompt_concept,
)

N = 240


@pytest.fixture(scope="module")
def seq():
    world = make_world(WorldConfig(seed=31))
    walk = plan_walkthrough(world, WalkthroughConfig(n_frames=N * 4))
    sub = type(walk)(walk.poses_c2w[::4], walk.timestamps[::4], walk.room_ids[::4], walk.room_sequence, ())
    s = SyntheticSequence(world, sub, PinholeCamera.from_fov(32, 24, 90.0), cache_size=N)
    for i in range(N):
        s.frame(i)
    return s


def _mats(sim3) -> np.ndarray:
    """4x4 matrices of unit-scale Sim3 parameters (numpy/scipy, no XLA compile)."""
    p = np.asarray(sim3.wxyz_xyz_logs)
    assert np.all(p[..., 7][np.isfinite(p[..., 7])] == 0)
    T = np.tile(np.eye(4), p.shape[:-1] + (1, 1))
    T[..., :3, :3] = Rotation.from_quat(p[..., [1, 2, 3, 0]].reshape(-1, 4)).as_matrix().reshape(p.shape[:-1] + (3, 3))
    T[..., :3, 3] = p[..., 4:7]
    return T


def _batch(seq, ids):
    return np.stack([seq.rgb(i) for i in ids]), np.asarray(ids)


def test_protocols_and_honest_naming(seq):
    fe = make_simulated_frontend(seq)
    assert isinstance(fe.reconstructor, Reconstructor)
    assert isinstance(fe.cue_encoder, CueEncoder)
    assert isinstance(fe.segmenter, ObjectSegmenter)
    for m in (fe.reconstructor, fe.cue_encoder, fe.segmenter):
        assert m.simulated is True and "simulated" in m.name and m.describe()["simulated"] is True
        assert type(m).__name__.startswith("Simulated")


def test_zero_noise_reproduces_ground_truth(seq):
    fe = make_simulated_frontend(seq, SimulatedNoise.zero())
    ids = [5, 9, 14, 30, 31, 40]
    imgs, ids = _batch(seq, ids)
    r = fe.reconstructor.reconstruct(imgs, ids)
    T = seq.poses_c2w[ids]
    rel = np.linalg.inv(T[0]) @ T
    assert np.abs(_mats(r.poses) - rel).max() < 1e-12
    assert np.array_equal(np.asarray(r.depth), np.stack([seq.depth(i) for i in ids]))
    assert np.array_equal(np.asarray(r.intrinsics[0]), seq.camera.K)
    assert np.array_equal(np.asarray(r.frame_ids), ids)
    # Points are GT world points expressed in the first camera's frame.
    pts = np.asarray(r.points)
    pf = np.asarray(r.point_frame)
    world = pts @ T[0][:3, :3].T + T[0][:3, 3]
    assert world.shape[0] > 100 and set(np.unique(pf)) == set(range(len(ids)))
    z = np.asarray(r.depth)[:, ::4, ::4]
    assert pts.shape[0] == (z > 0).sum()
    # Pairs: exact relative poses.
    pe = fe.reconstructor.relative_pose(imgs[:3], imgs[3:])
    assert np.asarray(pe.valid).all()
    assert np.abs(_mats(pe.T_pq) - np.linalg.inv(T[:3]) @ T[3:]).max() < 1e-12
    # Segmenter: masks are exactly the GT object instance masks.
    m = fe.segmenter.segment(imgs, ids)
    gt = np.stack([seq.instance(i) for i in ids])
    masks = np.asarray(m.masks)
    # Track ids are the tracker's numbering, not the instance ids; each maps to one instance.
    assert [int(t) for t in m.track_ids] != [fe.segmenter.instance_of(int(t)) for t in m.track_ids]
    track = np.concatenate([[0], [fe.segmenter.instance_of(int(t)) for t in m.track_ids]])
    objects = {k for k, v in seq.instances.items() if v.is_object}
    mapped = track[masks]
    obj_px = np.isin(gt, list(objects))
    assert np.array_equal(mapped[masks > 0], gt[masks > 0])
    assert obj_px.sum() > 100
    noise = SimulatedNoise.zero()
    for f in range(len(ids)):
        for inst in set(np.unique(gt[f]).tolist()) & objects:
            px = gt[f] == inst
            expect = px.sum() >= noise.seg_min_pixels  # only tiny objects are dropped
            assert (masks[f][px] > 0).all() == expect and (masks[f][px] > 0).any() == expect
    assert all(seq.instances[fe.segmenter.instance_of(int(t))].label == lab for t, lab in zip(m.track_ids, m.labels))


def test_reconstruction_noise_matches_configured_levels(seq):
    noise = SimulatedNoise(seed=3, scale_log_std=0.1, rotation_drift=2.0, translation_drift=0.05,
                           depth_log_std=0.03, depth_outlier_prob=0.02, failure_prob=0.15,
                           visit_gap=0.0)  # one visit per batch (visits: the next test)
    rec = SimulatedReconstructor(seq, noise)
    rng = np.random.default_rng(0)
    scales, t_err, r_err, d_err, out_frac, fails = [], [], [], [], [], []
    for _ in range(160):
        start = int(rng.integers(0, N - 40))
        ids = np.sort(rng.choice(np.arange(start, start + 40), 8, replace=False))
        imgs, ids = _batch(seq, ids)
        r, record = rec.reconstruct_with_record(imgs, ids)
        fails.append(record.failed)
        if record.failed:
            assert not r.is_finite()
            assert np.allclose(np.asarray(r.poses.wxyz_xyz_logs[0]), [1, 0, 0, 0, 0, 0, 0, 0])
            continue
        assert r.is_finite()
        T = seq.poses_c2w[ids]
        rel = np.linalg.inv(T[0]) @ T
        out = _mats(r.poses)
        gt_d = np.stack([seq.depth(i) for i in ids])
        ratio = np.asarray(r.depth)[gt_d > 0] / gt_d[gt_d > 0]
        s = float(np.median(ratio))  # scale recovered from the outputs alone
        assert s == pytest.approx(record.scale, rel=0.01)
        scales.append(np.log(s))
        dist = np.linalg.norm(rel[1:, :3, 3], axis=1)
        ok = dist > 0.3
        t_err.append(((out[1:, :3, 3] / record.scale - rel[1:, :3, 3])[ok] / dist[ok, None]).ravel())
        rv = Rotation.from_matrix(out[1:, :3, :3] @ np.transpose(rel[1:, :3, :3], (0, 2, 1))).as_rotvec()
        r_err.append((rv[ok] / dist[ok, None]).ravel())
        log_r = np.log(ratio / record.scale)
        out_frac.append(record.outliers[gt_d > 0].mean())
        d_err.append(log_r[~record.outliers[gt_d > 0]])
        assert np.abs(out[0] - np.eye(4)).max() < 1e-12  # the anchor is exact
    assert np.mean(fails) == pytest.approx(0.15, abs=0.07)
    assert np.std(scales) == pytest.approx(0.1, rel=0.2)
    assert np.std(np.concatenate(t_err)) == pytest.approx(0.05, rel=0.1)
    assert np.std(np.concatenate(r_err)) == pytest.approx(np.radians(2.0), rel=0.1)
    assert np.std(np.concatenate(d_err)) == pytest.approx(0.03, rel=0.05)
    assert np.mean(out_frac) == pytest.approx(0.02, rel=0.15)


def test_two_visits_are_registered_by_their_shared_content(seq):
    """A batch of two visits: registered with a small error when they see the same
    surfaces, with a gross error (a yaw of 20 deg or more) when they do not."""
    noise = SimulatedNoise.zero(seed=1, min_covisibility=0.1, visit_rotation_std=1.0)
    rec = SimulatedReconstructor(seq, noise)
    rooms = np.array([seq.frame_info(i).room_id for i in range(N)])
    starts = [i for i in range(N - 8) if len(set(rooms[i : i + 8])) == 1]
    pairs = [(a, b) for a in starts[::6] for b in starts[::6] if b > a + 40]
    big = small = 0
    for a, b in pairs[:40]:
        ids = np.r_[a : a + 8, b : b + 8]
        covis = rec.covisibility(ids[:8], ids[8:])
        imgs, ids = _batch(seq, ids)
        out = _mats(rec.reconstruct(imgs, ids).poses)
        T = seq.poses_c2w[ids]
        rel = np.linalg.inv(T[0]) @ T
        err = Rotation.from_matrix(out[8:, :3, :3] @ np.transpose(rel[8:, :3, :3], (0, 2, 1))).magnitude()
        assert np.ptp(err) < 1e-6  # one rigid error for the whole visit
        if covis >= 0.1:
            small += 1
            assert np.degrees(err.max()) < 5.0
        else:
            big += 1
            assert np.degrees(err.min()) >= 20.0 - 1e-6
    assert big and small


def test_confidence_tracks_depth_error(seq):
    rec = SimulatedReconstructor(seq, SimulatedNoise(failure_prob=0.0, depth_outlier_prob=0.05))
    imgs, ids = _batch(seq, range(50, 60))
    r, record = rec.reconstruct_with_record(imgs, ids)
    conf = np.asarray(r.confidence)
    valid = np.stack([seq.depth(i) for i in ids]) > 0
    assert conf[~valid].max(initial=0) == 0
    assert conf[valid & record.outliers].mean() < 0.5 * conf[valid & ~record.outliers].mean()
    assert (conf[valid] >= 1).all() and (conf <= 10).all()


def test_determinism_and_bad_input(seq):
    rec = SimulatedReconstructor(seq, SimulatedNoise(seed=5))
    imgs, ids = _batch(seq, range(10, 18))
    a, b = rec.reconstruct(imgs, ids), rec.reconstruct(imgs, ids)
    assert np.array_equal(np.asarray(a.poses.wxyz_xyz_logs), np.asarray(b.poses.wxyz_xyz_logs))
    with pytest.raises(LexisgError, match="frame_ids"):
        rec.reconstruct(imgs, np.arange(N, N + 8))
    with pytest.raises(LexisgError, match="images"):
        rec.reconstruct(imgs[:, :10], ids)
    with pytest.raises(LexisgError, match="not a frame"):
        rec.relative_pose(np.zeros_like(imgs[:1]), imgs[:1])
    with pytest.raises(LexisgError, match="failure_prob"):
        SimulatedNoise(failure_prob=2.0)


def test_pair_noise_and_failures(seq):
    noise = SimulatedNoise(pair_rotation_std=2.0, pair_translation_std=0.05, pair_scale_log_std=0.0,
                           pair_failure_prob=0.2, pair_max_angle=180.0)
    rec = SimulatedReconstructor(seq, noise)
    rng = np.random.default_rng(1)
    p = rng.integers(0, N - 5, 400)
    q = p + rng.integers(1, 5, 400)
    pe = rec.relative_pose_ids(p, q)
    valid = np.asarray(pe.valid)
    assert valid.mean() == pytest.approx(0.8, abs=0.06)
    assert np.isnan(np.asarray(pe.T_pq.wxyz_xyz_logs)[~valid]).all()
    T = np.linalg.inv(seq.poses_c2w[p]) @ seq.poses_c2w[q]
    out = _mats(type(pe.T_pq)(wxyz_xyz_logs=np.asarray(pe.T_pq.wxyz_xyz_logs)[valid]))
    te = (out[:, :3, 3] - T[valid, :3, 3]).ravel()
    re = Rotation.from_matrix(out[:, :3, :3] @ np.transpose(T[valid, :3, :3], (0, 2, 1))).as_rotvec().ravel()
    assert np.std(te) == pytest.approx(0.05, rel=0.12)
    assert np.std(re) == pytest.approx(np.radians(2.0), rel=0.12)
    # Images are matched to their frames, so image and id calls agree.
    imgs = np.stack([seq.rgb(i) for i in p[:4]]), np.stack([seq.rgb(i) for i in q[:4]])
    a = rec.relative_pose(*imgs)
    assert np.array_equal(np.asarray(a.valid), valid[:4])


def test_cue_scores_follow_doors_and_corridors(seq):
    noise = SimulatedNoise(cue_miss_prob=0.1, cue_false_positive_prob=0.1)
    fe = make_simulated_frontend(seq, noise)
    text = np.asarray(fe.cue_encoder.encode_text(["a photo of a doorway", "Hallway", "the corridor", "doors"]))
    assert np.allclose(text[1], text[2]) and np.allclose(text[0], text[3])
    assert prompt_concept("An image of chairs") == "chair"
    feats = np.asarray(fe.cue_encoder.encode_images(np.stack([seq.rgb(i) for i in range(N)])))
    assert np.allclose(np.linalg.norm(feats, axis=1), 1.0)
    door = feats @ text[0]
    corr = feats @ text[1]
    info = [seq.frame_info(i) for i in range(N)]
    has_door = np.array([i.door_in_view for i in info])
    has_corr = np.array([i.corridor_in_view for i in info])
    assert has_door.any() and (~has_door).any()
    hit_door = door > 0.3
    assert np.mean(hit_door[has_door]) == pytest.approx(0.9, abs=0.08)
    assert np.mean(hit_door[~has_door]) == pytest.approx(0.1, abs=0.08)
    assert np.mean((corr > 0.3)[has_corr]) == pytest.approx(0.9, abs=0.1)
    # Same room and heading -> similar features (loop closures can match).
    rooms = np.array([i.room_id for i in info])
    same = rooms[:, None] == rooms[None]
    sim = feats @ feats.T
    assert sim[same].mean() > sim[~same].mean() + 0.2
    # Zero noise: scores depend only on the flags.
    fe0 = make_simulated_frontend(seq, SimulatedNoise.zero())
    f0 = np.asarray(fe0.cue_encoder.encode_images(np.stack([seq.rgb(i) for i in range(0, N, 7)])))
    assert np.array_equal(f0 @ text[0] > 0.3, has_door[::7])


def test_segmenter_misses_and_label_noise(seq):
    noise = SimulatedNoise(seg_miss_prob=0.25, seg_label_noise=0.3, seg_min_pixels=1)
    seg = SimulatedSegmenter(seq, noise)
    imgs, ids = _batch(seq, range(0, 200, 2))
    m = seg.segment(imgs, ids)
    masks = np.asarray(m.masks)
    gt = np.stack([seq.instance(i) for i in ids])
    objects = [k for k, v in seq.instances.items() if v.is_object]
    seen = detected = 0
    for f in range(len(ids)):
        present = set(np.unique(gt[f]).tolist()) & set(objects)
        found = {seg.instance_of(int(m.track_ids[k - 1])) for k in np.unique(masks[f]) if k > 0}
        assert found <= present
        seen += len(present)
        detected += len(found)
    assert detected / seen == pytest.approx(0.75, abs=0.08)
    wrong = [seg.label_of(k) != seq.instances[k].label for k in objects]
    assert len(objects) >= 15
    # Wrong labels are drawn per object: fraction near 0.3 (few objects: loose bound).
    assert 0.05 < np.mean(wrong) < 0.6
    labels = dict(zip([seg.instance_of(int(t)) for t in m.track_ids], m.labels))
    assert all(labels[k] == seg.label_of(k) for k in labels)


class _PermutedRooms:
    """A sequence whose ground-truth room ids are permuted (frames, instances)."""

    def __init__(self, seq, perm):
        self._seq, self._perm = seq, perm
        self.instances = {k: dataclasses.replace(v, room_id=perm.get(v.room_id, v.room_id))
                          for k, v in seq.instances.items()}

    def __getattr__(self, name):
        return getattr(self._seq, name)

    def frame_info(self, i):
        fi = self._seq.frame_info(i)
        return dataclasses.replace(fi, room_id=self._perm[fi.room_id])


def test_permuting_ground_truth_room_ids_changes_no_cue_or_loop_closure_decision():
    from lexisg_jax.mapper.batch import map_sequence
    from lexisg_jax.mapper.config import MapperConfig
    from lexisg_jax.synthetic.floorplan import FloorPlanConfig
    from lexisg_jax.synthetic.sequence import CueThresholds

    world = make_world(WorldConfig(seed=0, plan=FloorPlanConfig(n_rooms=3), texture_size=128))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=0, revisits=1, fps=3.0))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(64, 48, 90.0),
                            thresholds=CueThresholds(door=0.25), cache_size=walk.num_frames + 1)
    rooms = sorted({int(r) for r in walk.room_ids})
    perm = dict(zip(rooms, rooms[1:] + rooms[:1]))
    perm[-1] = -1
    perm_seq = _PermutedRooms(seq, perm)
    assert perm_seq.frame_info(0).room_id != seq.frame_info(0).room_id
    images = np.stack([seq.rgb(i) for i in range(walk.num_frames)])
    config = MapperConfig(persistence=4, min_room_length=12, exit_persistence=3, lift_objects=False)
    out = []
    for src in (seq, perm_seq):
        fe = make_simulated_frontend(src, SimulatedNoise(seed=0))
        feats = np.asarray(fe.cue_encoder.encode_images(images))
        result = map_sequence(images, fe.reconstructor, fe.cue_encoder, None, config=config,
                              timestamps=walk.timestamps)
        out.append((feats, result.frame_rooms(), [r.merged_from for r in result.rooms],
                    [(e.a, e.b, e.kind) for e in result.edges]))
    (f0, rooms0, merges0, edges0), (f1, rooms1, merges1, edges1) = out
    assert np.array_equal(f0, f1)  # every cue feature, bit for bit
    assert np.array_equal(rooms0, rooms1)  # room cuts
    assert merges0 == merges1 and edges0 == edges1  # loop-closure candidates and merges
