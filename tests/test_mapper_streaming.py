"""The streaming mapper on the symbolic fake world (no renderer): failures, structure.

Fakes are in ``tests/test_mapper_fakes.py``: 8 x 8 images carrying their frame id,
a cue encoder that marks frames near room exits as "doorway", a reconstructor that
returns ground-truth relative poses.
"""

from __future__ import annotations

import numpy as onp
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.map_state import failed_room_poses
from lexisg_jax.mapper.state import RoomStatus
from lexisg_jax.mapper.streaming import StreamingMapper
from lexisg_jax.scene_graph import FailureReason, validate_scene_graph
from lexisg_jax.sim3 import Sim3

from test_mapper_fakes import FailingReconstructor, FakeEncoder, FakeReconstructor, FakeWorld, run_fake


def _gt_room_of(record, world):
    return int(onp.bincount(world.room_ids[record.frame_ids]).argmax())


def test_exact_reconstructor_gives_one_room_per_visit_and_exact_poses():
    world = FakeWorld(visits=(0, 1, 2), frames_per_room=40)
    result = run_fake(world)
    live = result.live_rooms()
    assert [_gt_room_of(r, world) for r in live] == [0, 1, 2]
    ids, _, poses = result.keyframes()
    # World poses of the keyframes equal the truth up to the gauge (anchor = frame 0's pose).
    gt0 = Sim3(onp.asarray(world.poses[ids[0]]))
    expect = onp.asarray((gt0.inverse() @ Sim3(onp.asarray(world.poses[ids]))).wxyz_xyz_logs)
    onp.testing.assert_allclose(poses[:, 4:7], expect[:, 4:7], atol=1e-9)
    # One transition edge between consecutive rooms; one object per room, in the room frame.
    assert [(e.a, e.b) for e in result.live_edges()] == [(live[0].id, live[1].id), (live[1].id, live[2].id)]
    assert all(r.objects.count == 1 for r in live)


def test_one_room_raising_and_one_returning_nan_are_marked_failed_and_the_run_goes_on():
    world = FakeWorld(visits=(0, 1, 2, 3), frames_per_room=40)
    rec = FailingReconstructor(FakeReconstructor(world), raise_on=60, nan_on=100)
    result = run_fake(world, reconstructor=rec)
    failed = result.failed_rooms()
    assert sorted(_gt_room_of(r, world) for r in failed) == [1, 2]
    reasons = {_gt_room_of(r, world): r.reason for r in failed}
    assert "RuntimeError" in reasons[1] and "out of memory" in reasons[1]
    assert "non-finite" in reasons[2]
    live = result.live_rooms()
    assert sorted(_gt_room_of(r, world) for r in live) == [0, 3]
    # The survivors are bridged (the graph stays connected) and everything is finite.
    assert len(result.live_edges()) == 1
    pts, _, _ = result.merged_points_world()
    assert pts.shape[0] > 0 and onp.isfinite(pts).all()
    ids, _, poses = result.keyframes()
    assert onp.isfinite(poses).all()
    only_failed = set(onp.concatenate([r.frame_ids for r in failed]).tolist()) - set(
        onp.concatenate([r.frame_ids for r in live]).tolist())
    assert len(only_failed) > 40
    assert not set(ids.tolist()) & only_failed  # no keyframe from a failed room
    frame_room = result.frame_rooms()
    assert (frame_room[60] == -1) and (frame_room[100] == -1) and (frame_room[10] >= 0)
    # The bridge's pairs fix translation and rotation, not the unit ratio (no shared frame).
    (bridge,) = result.live_edges()
    assert bridge.note == "bridge over a failed room"
    cov = onp.linalg.inv(bridge.sqrt_info.T @ bridge.sqrt_info)
    assert cov[6, 6] == pytest.approx(onp.log(2.0) ** 2) and cov[:6, :6].max() < 1e-2
    assert result.components() == [[r.id for r in live]]
    # The scene graph shows both failures: failed nodes with their frame ranges, no cloud.
    sg = validate_scene_graph(result.scene_graph)
    slots = onp.flatnonzero(onp.asarray(sg.rooms.node_mask) & onp.asarray(sg.room_attrs.failed))
    ranges = sorted((int(sg.room_attrs.frame_start[k]), int(sg.room_attrs.frame_end[k])) for k in slots)
    assert ranges == sorted((int(r.segment[0]), int(r.segment[1]) + 1) for r in failed)
    assert (onp.asarray(sg.room_attrs.failure_reason)[slots] == FailureReason.RECONSTRUCTION).all()
    assert (onp.asarray(sg.room_attrs.point_count)[slots] == 0).all()
    assert set(failed_room_poses(result)) == {r.id for r in failed}


def test_loop_closure_merges_a_revisited_room():
    world = FakeWorld(visits=(0, 1, 2, 1, 0), frames_per_room=40)
    result = run_fake(world)
    merged = [r for r in result.rooms if r.merged_from]
    assert merged, "no loop closure"
    for m in merged:
        parts = [result.rooms[k] for k in m.merged_from]
        assert all(p.status == RoomStatus.MERGED and p.merged_into == m.id for p in parts)
        assert len({_gt_room_of(p, world) for p in parts}) == 1  # only the same room is merged
    off = run_fake(world, config=MapperConfig(min_room_length=10, persistence=3, loop_closure=False))
    assert not any(r.merged_from for r in off.rooms)
    assert len(off.live_rooms()) > len(result.live_rooms())


def test_sliding_window_windows_have_the_configured_size_and_overlap():
    world = FakeWorld(visits=(0, 1), frames_per_room=40)
    cfg = MapperConfig(mode="sliding_window", window_size=20, overlap=3, loop_closure=False)
    result = run_fake(world, config=cfg)
    rooms = result.live_rooms()
    assert len(rooms) >= 4
    for a, b in zip(rooms, rooms[1:]):
        assert a.frame_ids.size == 20
        assert list(a.frame_ids[-3:]) == list(b.frame_ids[:3])


@pytest.mark.slow  # the mapper over 80 frames in six rooms: about 10 s on 2 cores
def test_length_cuts_close_long_rooms_into_consecutive_batches_and_keep_the_cue_cuts():
    world = FakeWorld(visits=(0, 1), frames_per_room=40)
    cfg = MapperConfig(min_room_length=10, persistence=3, max_room_frames=16, max_batch=16, loop_closure=False)
    result = run_fake(world, config=cfg, segmenter=False)
    rooms = result.live_rooms()
    assert len(rooms) >= 5  # 80 frames in batches of at most 16 (3 carried between them)
    for a, b in zip(rooms, rooms[1:]):
        assert a.frame_ids.size <= 16
        assert onp.all(onp.diff(a.frame_ids) == 1)  # consecutive frames, nothing subsampled
        assert list(a.frame_ids[-3:]) == list(b.frame_ids[:3])
    # The cue's own cut between the two visits is still where the cue puts it: no room
    # holds frames of both rooms beyond the doorway's few frames.
    mixed = [r for r in rooms if min(onp.bincount(world.room_ids[r.frame_ids], minlength=2)) > 8]
    assert not mixed
    ids, _, poses = result.keyframes()
    gt0 = Sim3(onp.asarray(world.poses[ids[0]]))
    expect = onp.asarray((gt0.inverse() @ Sim3(onp.asarray(world.poses[ids]))).wxyz_xyz_logs)
    onp.testing.assert_allclose(poses[:, 4:7], expect[:, 4:7], atol=1e-9)
    # The rooms a length cut split are one space again: one group per visited room.
    groups = result.room_groups()
    assert sorted(sum(groups, [])) == sorted(r.id for r in rooms)
    assert [sorted({_gt_room_of(result.rooms[k], world) for k in g}) for g in groups] == [[0], [1]]
    assert [r.length_cut for r in rooms].count(False) == 2  # the cue cut and the open last room


def test_bad_inputs_raise_lexisg_errors_naming_the_field():
    world = FakeWorld(visits=(0,), frames_per_room=5)
    mapper = StreamingMapper(FakeReconstructor(world), FakeEncoder(world))
    with pytest.raises(LexisgError, match="image"):
        mapper.add_frame(onp.zeros((8, 8)), 0)
    mapper.add_frame(world.image(0), 0)
    with pytest.raises(LexisgError, match="frame_id"):
        mapper.add_frame(world.image(1), 0)
    with pytest.raises(LexisgError, match="cue_encoder"):
        StreamingMapper(FakeReconstructor(world), None)
    with pytest.raises(LexisgError, match="reconstructor"):
        StreamingMapper(object(), FakeEncoder(world))
    with pytest.raises(LexisgError, match="max_batch"):
        MapperConfig(max_batch=1)


def _root_base(a):
    while isinstance(a, onp.ndarray) and a.base is not None:
        a = a.base
    return a


def _record_arrays(mapper):
    for r in mapper.rooms:
        arrays = [r.frame_ids, r.local_poses, r.points, r.colors, r.features, r.images,
                  *r.boundary_depth.values(), r.objects.poses, r.objects.features, r.objects.points]
        for a in arrays:
            if a is not None:
                yield f"room {r.id}", a
    for e in mapper.edges:
        for a in (e.measured, e.sqrt_info, e.p_ids, e.q_ids, e.T_pq, e.pair_valid):
            yield f"edge {e.a}->{e.b}", a


def test_after_warm_up_more_rooms_compile_nothing_and_pin_no_device_buffers():
    """Bounded memory on a long stream: once every code path has run (rooms, edges,
    merges, objects, graph solves), further rooms neither compile (each compile caches
    an executable) nor keep ``jax.Array`` buffers alive through numpy views held in
    the map's records (each pinned buffer is native memory outside the map's bytes)."""
    import gc

    import jax

    from test_mapper_fakes import FakeSegmenter

    lap = (0, 1, 2, 1)
    world = FakeWorld(visits=lap * 4, frames_per_room=40)
    rec = FakeReconstructor(world, scale_std=0.05, drift_deg_per_m=0.3, pair_rot_deg=0.5, pair_trans=0.01)
    mapper = StreamingMapper(rec, FakeEncoder(world, 0.05), FakeSegmenter(world),
                             MapperConfig(min_room_length=10, persistence=3))
    images = world.images()
    half = 2 * len(lap) * 40  # two laps: every path has run (merges from the first revisit on)
    for i in range(half):
        mapper.add_frame(images[i], i, float(world.timestamps[i]))
    rooms0, merges0 = len(mapper.rooms), sum(1 for r in mapper.rooms if r.merged_from)
    gc.collect()
    arrays0 = len(jax.live_arrays())
    compiles = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        for i in range(half, world.n):
            mapper.add_frame(images[i], i, float(world.timestamps[i]))
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    new_rooms = len(mapper.rooms) - rooms0
    new_merges = sum(1 for r in mapper.rooms if r.merged_from) - merges0
    assert new_rooms >= 8 and new_merges >= 4, (new_rooms, new_merges)  # the second half did work
    assert compiles == [], f"{len(compiles)} compilations after warm-up"
    # Same phase of the lap (two laps later): device buffers alive must not have grown.
    gc.collect()
    assert len(jax.live_arrays()) <= arrays0, (arrays0, len(jax.live_arrays()))
    for where, a in _record_arrays(mapper):
        base = _root_base(a)
        assert base is None or isinstance(base, onp.ndarray), f"{where}: array is a view of {type(base).__name__}"
