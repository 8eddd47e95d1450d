"""Loop closure: detection on constructed features (merges: tests/test_loop_merge.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.graph import EdgeKind, make_room_graph
from lexisg_jax.rooms.loop_closure import (
    database_add,
    database_remove,
    detect_loop_closure,
    detect_loop_closure_in_graph,
    empty_room_database,
    room_match_counts,
)
from lexisg_jax.protocols import RoomReconstruction
from lexisg_jax.sim3 import Sim3

D = 32


T_FRAMES = 40


@jax.jit
def _exp(tangent):
    return Sim3.exp(tangent).wxyz_xyz_logs


@jax.jit
def _relative_table(world_params):
    """``(T, T, 8)``: entry ``[a, b]`` is ``T_a^-1 T_b`` (camera b in camera a)."""
    w = Sim3(world_params)
    return (Sim3(w.wxyz_xyz_logs[:, None]).inverse() @ Sim3(w.wxyz_xyz_logs[None, :])).wxyz_xyz_logs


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
    removed = database_remove(db, [1])
    assert 1 not in set(np.asarray(removed.node)[np.asarray(removed.room_mask)].tolist())
