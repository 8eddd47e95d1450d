"""Frames a reconstruction leaves unregistered are masked out of their room, not fatal to it.

``UnregisteringReconstructor`` (``tests/test_mapper_fakes.py``) marks chosen frames as an
image front-end does: NaN pose, zero depth, zero confidence, no points.
"""

from __future__ import annotations

import numpy as onp
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.sim3 import Sim3

from test_mapper_fakes import FakeReconstructor, FakeWorld, UnregisteringReconstructor, run_fake

CONFIG = MapperConfig(min_room_length=10, persistence=3)


def _gt_room(record, world):
    return int(onp.bincount(world.room_ids[record.frame_ids]).argmax())


def test_unregistered_frames_get_no_pose_points_or_pairs_and_the_room_stays():
    world = FakeWorld(visits=(0, 1, 2), frames_per_room=40)
    # In the batch holding frame 60 (room 1): that frame, frame 65 and the batch's first
    # frame (so the room is re-anchored on its second) are unregistered.
    def unregistered(batch, i):
        return 60 in batch and i in (60, 65, batch[0])

    result = run_fake(world, reconstructor=UnregisteringReconstructor(FakeReconstructor(world), unregistered),
                      config=CONFIG)
    live = result.live_rooms()
    assert [_gt_room(r, world) for r in live] == [0, 1, 2] and not result.failed_rooms()
    room = next(r for r in live if r.segment[0] <= 60 <= r.segment[1])
    dropped = set(room.unregistered.tolist())
    assert {60, 65} <= dropped and len(dropped) == 3
    assert not dropped & set(room.frame_ids.tolist())
    # No keyframe pose from a frame only this room saw unregistered; the others are exact
    # (the re-anchored room sits where its first registered camera is).
    ids, _, poses = result.keyframes()
    assert 60 not in ids and 65 not in ids
    gt0 = Sim3(onp.asarray(world.poses[ids[0]]))
    expect = onp.asarray((gt0.inverse() @ Sim3(onp.asarray(world.poses[ids]))).wxyz_xyz_logs)
    onp.testing.assert_allclose(poses[:, 4:7], expect[:, 4:7], atol=1e-6)
    # No pair uses an unregistered frame of this room; points are finite.
    for e in result.live_edges():
        if room.id == e.a:
            assert not dropped & set(e.p_ids.tolist())
        if room.id == e.b:
            assert not dropped & set(e.q_ids.tolist())
    assert room.points.shape[0] > 0 and onp.isfinite(room.points).all()


def test_a_room_with_too_few_registered_frames_fails_with_the_reason():
    world = FakeWorld(visits=(0, 1, 2), frames_per_room=40)

    def unregistered(batch, i):  # room 1's batch keeps only its first two frames
        return 60 in batch and i not in batch[:2]

    rec = UnregisteringReconstructor(FakeReconstructor(world), unregistered)
    result = run_fake(world, reconstructor=rec, config=CONFIG)
    failed = result.failed_rooms()
    assert [_gt_room(r, world) for r in failed] == [1]
    assert "2 of" in failed[0].reason and "at least 3 needed" in failed[0].reason, failed[0].reason
    assert [_gt_room(r, world) for r in result.live_rooms()] == [0, 2]
    # Two registered frames are enough when the configured minimum is two.
    lenient = run_fake(world, reconstructor=rec, config=MapperConfig(min_room_length=10, persistence=3,
                                                                     min_registered_frames=2))
    assert not lenient.failed_rooms() and len(lenient.live_rooms()) == 3
    with pytest.raises(LexisgError, match="min_registered_frames"):
        MapperConfig(min_registered_frames=0)
