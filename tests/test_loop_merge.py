"""Loop closure through the streaming mapper: detection over the padded room database,
the verified merge (:mod:`lexisg_jax.rooms.loop_merge`), accepted and rejected.

Fakes (``tests/test_mapper_fakes.py``): 8 x 8 images carrying their frame id, a
ground-truth reconstructor; the walk 0, 1, 2, 1, 0 revisits rooms 1 and 0.
"""

from __future__ import annotations

import numpy as onp
from jax import numpy as jnp
from scipy.spatial.transform import Rotation

from lexisg_jax.graph import EdgeKind
from lexisg_jax.rooms.loop_merge import merged_batch
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.state import RoomStatus
from lexisg_jax.protocols import RoomReconstruction
from lexisg_jax.sim3 import Sim3

from test_mapper_fakes import FakeReconstructor, FakeWorld, UnregisteringReconstructor, run_fake

CONFIG = MapperConfig(min_room_length=10, persistence=3)


def _gt_room(record, world):
    return int(onp.bincount(world.room_ids[record.frame_ids]).argmax())


def _assert_keyframes_exact(result, world):
    """The exact fake: keyframe positions equal the truth up to the gauge (both seen from
    the first keyframe)."""
    ids, _, poses = result.keyframes()
    gt0 = Sim3(onp.asarray(world.poses[ids[0]]))
    expect = onp.asarray((gt0.inverse() @ Sim3(onp.asarray(world.poses[ids]))).wxyz_xyz_logs)
    got = onp.asarray((Sim3(onp.asarray(poses[0])).inverse() @ Sim3(onp.asarray(poses))).wxyz_xyz_logs)
    onp.testing.assert_allclose(got[:, 4:7], expect[:, 4:7], atol=1e-6)


class TwistingReconstructor(FakeReconstructor):
    """Exact, except that a batch holding two visits (a jump of more than 10 stream ids)
    comes back with every camera turned 20 degrees further than the one before."""

    def reconstruct(self, images, frame_ids):
        rec = super().reconstruct(images, frame_ids)
        ids = onp.asarray(frame_ids)
        if not (onp.diff(ids) > 10).any():
            return rec
        p = onp.array(rec.poses.wxyz_xyz_logs)
        for k in range(len(p)):
            r = Rotation.from_euler("y", 20.0 * k, degrees=True) * Rotation.from_quat(onp.r_[p[k, 1:4], p[k, 0]])
            x, y, z, w = r.as_quat()
            p[k, :4] = [w, x, y, z]
        return RoomReconstruction(**{**rec.__dict__, "poses": Sim3(jnp.asarray(p))})


def test_merged_batch_is_capped_in_stream_order_and_keeps_boundaries_and_pair_frames():
    old, new = onp.arange(0, 40), onp.arange(100, 150)
    pos = merged_batch(old, new, 20, 3, required=[17, 123])
    ids = onp.concatenate([old, new])[pos]
    assert len(ids) == 20 and onp.all(onp.diff(ids) > 0)
    assert {0, 1, 2, 37, 38, 39, 100, 101, 102, 147, 148, 149, 17, 123} <= set(ids.tolist())
    # Under the cap: every frame once (shared overlap frames are not repeated).
    pos = merged_batch(onp.arange(0, 10), onp.arange(8, 15), 20, 3)
    onp.testing.assert_array_equal(onp.concatenate([onp.arange(0, 10), onp.arange(8, 15)])[pos], onp.arange(15))


def test_mapper_merges_a_revisit_through_the_room_database():
    world = FakeWorld(visits=(0, 1, 2, 1, 0), frames_per_room=40)
    result = run_fake(world, config=CONFIG)
    merged = [r for r in result.rooms if r.merged_from]
    assert merged and result.merge_rejections == []
    live_nodes = {r.node for r in result.live_rooms()}
    mask = onp.asarray(result.graph.node_mask)
    assert set(onp.flatnonzero(mask).tolist()) == live_nodes  # merged-away rooms left the graph
    for m in merged:
        parts = [result.rooms[k] for k in m.merged_from]
        assert all(p.status == RoomStatus.MERGED and p.node == -1 for p in parts)
        assert len({_gt_room(p, world) for p in parts}) == 1
        assert set(m.frame_ids.tolist()) <= set(onp.concatenate([p.frame_ids for p in parts]).tolist())
    # Graph edges and live edge records agree, and loop-closure edges exist.
    e = result.graph.edges
    valid = onp.asarray(e.valid)
    kinds = sorted(onp.asarray(e.kind)[valid].tolist())
    assert kinds == sorted(r.kind for r in result.live_edges())
    assert EdgeKind.LOOP_CLOSURE in kinds
    # The exact fake: keyframe poses equal the truth up to the gauge after the merges.
    _assert_keyframes_exact(result, world)


def test_a_candidate_that_fails_verification_is_not_merged_and_the_map_goes_on():
    world = FakeWorld(visits=(0, 1, 2, 1, 0), frames_per_room=40)
    result = run_fake(world, reconstructor=TwistingReconstructor(world), config=CONFIG)
    # Candidates were found (the same revisits as above) and every one was rejected, saying why.
    assert result.merge_rejections, "no loop-closure candidate"
    for old, new, why in result.merge_rejections:
        assert _gt_room(result.rooms[old], world) == _gt_room(result.rooms[new], world)
        assert "relative rotations differ" in why, why
    assert not any(r.merged_from for r in result.rooms)
    # The map went on: one live room per visit, chained by transition edges only, all finite.
    assert [_gt_room(r, world) for r in result.live_rooms()] == [0, 1, 2, 1, 0]
    assert all(e.kind == EdgeKind.TRANSITION for e in result.live_edges())
    assert len(result.live_edges()) == 4
    _, _, poses = result.keyframes()
    assert onp.isfinite(poses).all()


def _merged_batch(ids) -> bool:
    return bool((onp.diff(onp.asarray(ids)) > 10).any())


def test_a_merged_batch_with_unregistered_frames_merges_without_them():
    world = FakeWorld(visits=(0, 1, 2, 1, 0), frames_per_room=40)
    # In merged batches (two visits), every frame whose id is 3 modulo 7 fails to register.
    dropped = set()

    def unregistered(ids, i):
        bad = _merged_batch(ids) and i != ids[0] and i % 7 == 3
        if bad:
            dropped.add(i)
        return bad

    result = run_fake(world, reconstructor=UnregisteringReconstructor(FakeReconstructor(world), unregistered),
                      config=CONFIG)
    merged = [r for r in result.rooms if r.merged_from]
    assert merged and result.merge_rejections == [] and dropped
    for m in merged:
        assert not set(m.frame_ids.tolist()) & dropped  # the merged room holds only registered frames
    _assert_keyframes_exact(result, world)


def test_a_merge_whose_anchor_frame_does_not_register_is_anchored_on_the_old_rooms_next_frame():
    world = FakeWorld(visits=(0, 1, 2, 1, 0), frames_per_room=40)
    # In merged batches, the old room's first two frames do not register.
    rec = UnregisteringReconstructor(FakeReconstructor(world), lambda ids, i: _merged_batch(ids) and i in ids[:2])
    result = run_fake(world, reconstructor=rec, config=CONFIG)
    merged = [r for r in result.rooms if r.merged_from]
    assert merged and result.merge_rejections == []
    assert all(m.frame_ids[0] == result.rooms[m.merged_from[0]].frame_ids[2] for m in merged)
    _assert_keyframes_exact(result, world)  # placed through that frame's pose in the old room


def test_a_merge_where_no_frame_of_the_old_room_registers_is_rejected():
    world = FakeWorld(visits=(0, 1, 2, 1, 0), frames_per_room=40)

    def unregistered(ids, i):  # in merged batches, every frame before the second visit's
        return _merged_batch(ids) and ids.index(i) <= int(onp.argmax(onp.diff(ids) > 10))

    result = run_fake(world, reconstructor=UnregisteringReconstructor(FakeReconstructor(world), unregistered),
                      config=CONFIG)
    assert result.merge_rejections and not any(r.merged_from for r in result.rooms)
    assert all("no frame of the old room registered" in why for _, _, why in result.merge_rejections)
