"""Loop closure: detection on constructed features, verified merges with a fake model."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.graph import EdgeKind, make_room_graph
from lexisg_jax.loop_closure import (
    LoopClosureParams,
    database_add,
    database_remove,
    detect_loop_closure,
    detect_loop_closure_in_graph,
    empty_room_database,
    merge_loop_closure,
    room_match_counts,
    verification_pairs,
)
from lexisg_jax.protocols import PairEstimate, Reconstructor, RoomReconstruction
from lexisg_jax.sim3 import Sim3

D = 32
ID_SCALE = 1000.0


T_FRAMES = 40


@jax.jit
def _between(a, b):
    """``a^-1 b`` of Sim(3) parameter arrays."""
    return (Sim3(a).inverse() @ Sim3(b)).wxyz_xyz_logs


def _param_error(x, y) -> float:
    """Largest parameter difference (quaternion sign aligned)."""
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    sign = np.where(np.sum(x[..., :4] * y[..., :4], -1, keepdims=True) < 0, -1.0, 1.0)
    return float(np.abs(np.concatenate([x[..., :4] * sign, x[..., 4:]], -1) - y).max())


@jax.jit
def _exp(tangent):
    return Sim3.exp(tangent).wxyz_xyz_logs


@jax.jit
def _relative_table(world_params):
    """``(T, T, 8)``: entry ``[a, b]`` is ``T_a^-1 T_b`` (camera b in camera a)."""
    w = Sim3(world_params)
    return (Sim3(w.wxyz_xyz_logs[:, None]).inverse() @ Sim3(w.wxyz_xyz_logs[None, :])).wxyz_xyz_logs


class FakeReconstructor:
    """Exact poses from a hidden world; an image encodes its frame id in pixel (0, 0).

    Everything is in world units (a metric model); frames in ``fail_frames`` make
    ``relative_pose`` return garbage (random Sim(3)s, marked valid) for pairs that
    use them. Poses come from one precomputed table of all relative poses (one
    compilation, then numpy indexing).
    """

    def __init__(self, world: Sim3, fail_frames=()):
        self.world = world  # (T,) camera-to-world
        self.rel = np.asarray(_relative_table(world.wxyz_xyz_logs))
        self.fail = set(int(f) for f in fail_frames)
        self.junk = np.asarray(_exp(jnp.asarray(np.random.default_rng(99).normal(size=(T_FRAMES, 7)))))
        self.calls = []

    def _ids(self, images):
        return np.rint(np.asarray(images)[:, 0, 0, 0] * ID_SCALE).astype(int)

    def reconstruct(self, images, frame_ids):
        ids = np.asarray(frame_ids)
        np.testing.assert_array_equal(self._ids(images), ids)
        self.calls.append(ids)
        return room_from_table(self.rel, ids)

    def relative_pose(self, images_p, images_q):
        p, q = self._ids(images_p), self._ids(images_q)
        bad = np.array([(a in self.fail) or (b in self.fail) for a, b in zip(p, q)])
        params = np.where(bad[:, None], self.junk[: len(p)], self.rel[p, q])
        return PairEstimate(T_pq=Sim3(jnp.asarray(params)), confidence=jnp.ones(len(p)),
                            valid=jnp.ones(len(p), bool))


def room_from_table(rel: np.ndarray, ids) -> RoomReconstruction:
    ids = np.asarray(ids)
    f = len(ids)
    params = rel[ids[0], ids].copy()
    params[0] = [1.0, 0, 0, 0, 0, 0, 0, 0]
    return RoomReconstruction(
        frame_ids=jnp.asarray(ids, jnp.int32), poses=Sim3(jnp.asarray(params)),
        depth=jnp.ones((f, 1, 1)), intrinsics=jnp.tile(jnp.eye(3), (f, 1, 1)),
        confidence=jnp.ones((f, 1, 1)), points=jnp.zeros((1, 3)), point_colors=jnp.zeros((1, 3)),
        point_frame=jnp.zeros(1, jnp.int32), point_confidence=jnp.ones(1),
    )


def load_images(ids):
    ids = np.asarray(ids, float)
    return jnp.broadcast_to((ids / ID_SCALE)[:, None, None, None], (len(ids), 2, 2, 3))


def _room_features(rng, centre, n):
    return centre[None] + 0.05 * rng.normal(size=(n, D))


# Stream: rooms A (0..9), B (7..19), C (17..29), D (27..39) with 3-frame overlaps;
# D revisits A (its images look like A's).
ROOM_FRAMES = {0: np.arange(0, 10), 1: np.arange(7, 20), 2: np.arange(17, 30), 3: np.arange(27, 40)}


def _setup(seed=0):
    rng = np.random.default_rng(seed)
    steps = rng.normal(scale=0.2, size=(T_FRAMES, 7)) * np.array([1, 1, 1, 0.3, 0.3, 0.3, 0.05])
    world = Sim3(_exp(jnp.asarray(np.cumsum(steps, axis=0))))
    rel = np.asarray(_relative_table(world.wxyz_xyz_logs))
    rooms = {k: room_from_table(rel, ids) for k, ids in ROOM_FRAMES.items()}
    anchors = np.array([ids[0] for ids in ROOM_FRAMES.values()])
    poses = Sim3(jnp.asarray(np.asarray(world.wxyz_xyz_logs)[anchors]))
    ei, ej = np.array([0, 1, 2]), np.array([1, 2, 3])
    meas = Sim3(jnp.asarray(rel[anchors[ei], anchors[ej]]))
    graph = make_room_graph(poses, ei, ej, meas, np.eye(7), kind=EdgeKind.TRANSITION, node_capacity=8, edge_capacity=8)
    centres = rng.normal(size=(3, D))
    feats = {0: _room_features(rng, centres[0], 10), 1: _room_features(rng, centres[1], 13),
             2: _room_features(rng, centres[2], 13), 3: _room_features(rng, centres[0], 13)}
    db = empty_room_database(4, 16, D)
    for k in range(4):
        db = database_add(db, k, feats[k], ROOM_FRAMES[k])
    return world, rooms, graph, db, feats


def test_revisit_detected_and_non_revisit_not():
    world, rooms, graph, db, feats = _setup()
    cand = detect_loop_closure_in_graph(db, graph, 3, feats[3], tau_s=0.9, tau_r=10)
    assert bool(cand.found) and int(cand.node) == 0 and int(cand.count) > 10
    assert int(cand.counts[3]) == 0 and int(cand.counts[2]) == 0  # self and neighbour excluded
    # Room B's images match nothing but B itself (excluded).
    none = detect_loop_closure_in_graph(db, graph, 1, feats[1], tau_s=0.9, tau_r=10)
    assert not bool(none.found) and int(none.node) == -1
    # Counts against an independent computation.
    q = feats[3] / np.linalg.norm(feats[3], axis=1, keepdims=True)
    f0 = feats[0] / np.linalg.norm(feats[0], axis=1, keepdims=True)
    assert int(room_match_counts(db, feats[3], tau_s=0.9)[0]) == int(((q @ f0.T) > 0.9).sum())
    # Best candidate wins among several; tau_r is strict ("exceeds").
    both = detect_loop_closure(db, feats[0], exclude=jnp.array([True, False, False, False]), tau_s=0.9, tau_r=5)
    assert int(both.node) == 3
    count = int(both.count)
    assert not bool(detect_loop_closure(db, feats[0], exclude=jnp.array([True, False, False, False]), tau_s=0.9, tau_r=count).found)


def test_accepted_merge_replaces_both_rooms_with_verified_loop_closure_edges():
    world, rooms, graph, db, feats = _setup()
    fake = FakeReconstructor(world)
    assert isinstance(fake, Reconstructor)
    res = merge_loop_closure(graph, db, rooms, 3, 0, fake, load_images)
    assert res.accepted, res.reason
    g = jax.tree.map(np.asarray, res.graph)
    new = res.node
    # Both originals removed; the candidate takes the first free slot (one of theirs).
    assert g.node_mask.sum() == 3 and g.node_mask[[1, 2, new]].all() and new in (0, 3)
    assert not g.node_mask[3 if new == 0 else 0]
    live_edges = g.edges.valid
    ends = np.stack([g.edges.i[live_edges], g.edges.j[live_edges]], 1)
    assert np.all(g.node_mask[ends])  # no edge points to a removed room
    kinds = {tuple(sorted(e)): k for e, k in zip(ends.tolist(), g.edges.kind[live_edges].tolist())}
    assert kinds == {(1, 2): EdgeKind.TRANSITION, tuple(sorted((new, 1))): EdgeKind.LOOP_CLOSURE,
                     tuple(sorted((new, 2))): EdgeKind.LOOP_CLOSURE}
    # The merged batch is the union of A and D, reconstructed once.
    np.testing.assert_array_equal(fake.calls[0], np.union1d(ROOM_FRAMES[0], ROOM_FRAMES[3]))
    # Every new edge agrees with the graph poses (the fake is exact): Z = T_new^-1 T_k.
    lc = np.flatnonzero(live_edges & (g.edges.kind == EdgeKind.LOOP_CLOSURE))
    pred = _between(res.graph.poses.wxyz_xyz_logs[g.edges.i[lc]], res.graph.poses.wxyz_xyz_logs[g.edges.j[lc]])
    assert _param_error(pred, g.edges.measured.wxyz_xyz_logs[lc]) < 1e-8
    # The new room sits where the true first camera of the union is.
    assert _param_error(g.poses.wxyz_xyz_logs[new], np.asarray(world.wxyz_xyz_logs)[0]) < 1e-8
    # Database: originals gone, candidate stored with the union's frames.
    d = jax.tree.map(np.asarray, res.database)
    stored = set(d.node[d.room_mask].tolist())
    assert stored == {1, 2, new}
    slot = int(np.flatnonzero(d.room_mask & (d.node == new))[0])
    np.testing.assert_array_equal(d.frame_ids[slot][d.image_mask[slot]], res.reconstruction.frame_ids)


def test_merge_rejected_when_one_neighbour_fails_leaves_graph_unchanged():
    world, rooms, graph, db, feats = _setup()
    fake = FakeReconstructor(world, fail_frames=ROOM_FRAMES[2])  # every pair with room C fails
    before = [np.array(x) for x in jax.tree.leaves((graph, db))]
    res = merge_loop_closure(graph, db, rooms, 3, 0, fake, load_images)
    assert not res.accepted and "neighbour room 2" in res.reason and "inconsistent" in res.reason
    assert res.graph is graph and res.database is db and res.node == -1
    # Room 1's pairs were fine; every pair with room C is garbage (yet has MAD inliers).
    assert bool(res.edges[1].valid) and not bool(res.edges[2].valid)
    assert int(res.edges[2].inlier_count) >= 3 and not bool(res.edges[2].consistent)
    # Nothing was modified in place either: same values leaf by leaf.
    after = [np.array(x) for x in jax.tree.leaves((res.graph, res.database))]
    assert len(before) == len(after)
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)
    # The same merge with a working model is accepted (so the rejection is due to room C).
    assert merge_loop_closure(graph, db, rooms, 3, 0, FakeReconstructor(world), load_images).accepted


def test_merge_rejected_when_reconstruction_fails():
    world, rooms, graph, db, feats = _setup()

    class NaNReconstructor(FakeReconstructor):
        def reconstruct(self, images, frame_ids):
            rec = super().reconstruct(images, frame_ids)
            return RoomReconstruction(**{**rec.__dict__, "depth": rec.depth * jnp.nan})

    res = merge_loop_closure(graph, db, rooms, 3, 0, NaNReconstructor(world), load_images)
    assert not res.accepted and "not finite" in res.reason and res.graph is graph


def test_merged_batch_is_capped_and_keeps_boundaries():
    world, rooms, graph, db, feats = _setup()
    fake = FakeReconstructor(world)
    res = merge_loop_closure(graph, db, rooms, 3, 0, fake, load_images, LoopClosureParams(max_batch=16))
    assert res.accepted, res.reason
    ids = fake.calls[0]
    assert len(ids) == 16 and np.all(np.diff(ids) > 0)
    for k in (0, 3):
        f = ROOM_FRAMES[k]
        assert set(f[:3]) | set(f[-3:]) <= set(ids.tolist())


def test_verification_pairs_are_closest_in_time():
    # Gaps: (3,0) and (4,1) are 0; then (3,1), (4,0), (4,2) are 1, ties broken by p then q.
    p, q = verification_pairs(jnp.array([0, 1, 2, 8, 9]), jnp.array([8, 9, 10, 11]), 4)
    np.testing.assert_array_equal(p, [3, 4, 3, 4])
    np.testing.assert_array_equal(q, [0, 1, 1, 0])


def test_bad_inputs_raise():
    world, rooms, graph, db, feats = _setup()
    with pytest.raises(LexisgError, match=r"features: feature dimension 8 does not match 32"):
        room_match_counts(db, np.ones((3, 8)))
    with pytest.raises(LexisgError, match=r"features\[2, 5\]: not finite"):
        room_match_counts(db, np.ones((4, D)).__setitem__((2, 5), np.nan) or np.where(np.arange(4 * D).reshape(4, D) == 2 * D + 5, np.nan, 1.0))
    with pytest.raises(LexisgError, match=r"features: empty"):
        database_add(db, 9, np.ones((0, D)), np.arange(0))
    with pytest.raises(LexisgError, match=r"node: room 2 is already in the database"):
        database_add(db, 2, np.ones((3, D)), np.arange(3))
    with pytest.raises(LexisgError, match=r"frame_ids: shape"):
        database_add(db, 9, np.ones((3, D)), np.arange(4))
    with pytest.raises(LexisgError, match=r"match_node: cannot merge room 3 with itself"):
        merge_loop_closure(graph, db, rooms, 3, 3, FakeReconstructor(world), load_images)
    with pytest.raises(LexisgError, match=r"rooms\[2\]: no reconstruction"):
        merge_loop_closure(graph, db, {k: v for k, v in rooms.items() if k != 2}, 3, 0, FakeReconstructor(world), load_images)
    removed = database_remove(db, [1])
    with pytest.raises(LexisgError, match=r"node: room 1 is not in the database"):
        merge_loop_closure(graph, removed, rooms, 1, 3, FakeReconstructor(world), load_images)
