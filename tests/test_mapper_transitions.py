"""The mapper's state is the scene graph pytree, changed only by pure transitions.

A mapped fake world (a failed room, a loop-closure merge, objects): the records the map
reports are read off the scene graph (poses, edges, frame ranges, failures, clouds,
objects); the transitions return new states and leave their input untouched; the
state is one pytree; the open-plan area labels sit beside the room's cloud rows.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as onp
import pytest

from lexisg_jax.export import load_map, save_map
from lexisg_jax.graph import EdgeKind
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.streaming import StreamingMapper
from lexisg_jax.mapper.transitions import MapState, edge_added, live_graph, room_added, room_failed
from lexisg_jax.scene_graph import FailureReason, validate_scene_graph

from test_mapper_fakes import FailingReconstructor, FakeEncoder, FakeReconstructor, FakeSegmenter, FakeWorld


@pytest.fixture(scope="module")
def mapped():
    world = FakeWorld(visits=(0, 1, 2, 1, 3), frames_per_room=40)
    rec = FailingReconstructor(FakeReconstructor(world, scale_std=0.1, drift_deg_per_m=0.5), raise_on=180)
    mapper = StreamingMapper(rec, FakeEncoder(world), FakeSegmenter(world), MapperConfig(min_room_length=10,
                                                                                         persistence=3))
    images = world.images()
    for i in range(world.n):
        mapper.add_frame(images[i], i, float(world.timestamps[i]))
    result = mapper.finish()
    assert result.failed_rooms() and any(r.merged_from for r in result.rooms)
    return mapper, result


def test_the_records_are_read_off_the_scene_graph(mapped):
    mapper, result = mapped
    sg = validate_scene_graph(result.scene_graph)
    assert sg is mapper.state.scene  # the result holds the state's scene graph, not a copy built at the end
    poses = onp.asarray(sg.rooms.poses.wxyz_xyz_logs)
    ra = sg.room_attrs
    live = result.live_rooms()
    assert len(live) == int((onp.asarray(sg.rooms.node_mask) & ~onp.asarray(ra.failed)).sum())
    for r in live:
        assert onp.array_equal(result.room_pose(r), poses[r.node])
        assert (int(ra.frame_start[r.node]), int(ra.frame_end[r.node])) == (r.segment[0], r.segment[1] + 1)
        off, cnt = int(ra.point_offset[r.node]), int(ra.point_count[r.node])
        assert onp.array_equal(r.points, onp.asarray(sg.room_points)[off: off + cnt]) and cnt == len(r.colors)
        obj = onp.flatnonzero(onp.asarray(sg.objects.mask) & (onp.asarray(sg.objects.room) == r.node))
        assert sorted(result.frames[r.id].object_slots.tolist()) == obj.tolist()
        assert r.objects.count == obj.size
        for k, slot in enumerate(result.frames[r.id].object_slots.tolist()):
            assert onp.array_equal(r.objects.poses[k], onp.asarray(sg.objects.pose.wxyz_xyz_logs)[slot])
            assert r.objects.labels[k] == result.labels.name_of(int(sg.objects.label[slot]))
    assert sum(r.objects.count for r in live) == int(onp.asarray(sg.objects.mask).sum()) >= 2
    # Failed rooms are failed nodes; merged rooms have no node.
    failed = onp.flatnonzero(onp.asarray(sg.rooms.node_mask) & onp.asarray(ra.failed))
    assert len(failed) == len(result.failed_rooms())
    assert (onp.asarray(ra.failure_reason)[failed] == FailureReason.RECONSTRUCTION).all()
    assert all(r.node == -1 and result.frames[r.id].node == -1 for r in result.rooms if r.merged_into >= 0)
    # Every live edge is a valid scene-graph edge between its rooms' nodes, with its measurement.
    e = sg.rooms.edges
    for rec, pairs in zip(result.edges, result.pairs):
        if rec.live:
            k = pairs.slot
            assert bool(e.valid[k]) and int(e.kind[k]) == rec.kind
            assert (int(e.i[k]), int(e.j[k])) == (result.rooms[rec.a].node, result.rooms[rec.b].node)
            assert onp.array_equal(rec.measured, onp.asarray(e.measured.wxyz_xyz_logs)[k])
    assert any(r.kind == EdgeKind.LOOP_CLOSURE for r in result.live_edges())
    # The optimiser's graph is the scene graph without the failed nodes and their leaf edges.
    g = result.graph
    assert int(onp.asarray(g.node_mask).sum()) == len(live)
    assert int(onp.asarray(g.edges.valid).sum()) == len(result.live_edges())


def test_transitions_return_new_states_and_leave_their_input_alone(mapped):
    mapper, _ = mapped
    state = mapper.state
    before = [onp.array(x) for x in jax.tree.leaves(state)]
    host = next(f for f in mapper.store if mapper._live(f))
    new, node = room_added(state, onp.r_[1.0, 0, 0, 0, 2.0, 0, 0, 0], (900, 910), onp.ones((5, 3)))
    new, slot = edge_added(new, host.node, node, onp.r_[1.0, 0, 0, 0, 1.0, 0, 0, 0], onp.eye(7), EdgeKind.TRANSITION)
    new, failed = room_failed(new, (910, 920), node, onp.r_[1.0, 0, 0, 0, 0.5, 0, 0, 0], 10.0)
    for a, b in zip(before, jax.tree.leaves(state)):
        assert onp.array_equal(a, onp.asarray(b), equal_nan=True)
    sg = new.scene
    assert bool(sg.rooms.node_mask[node]) and int(sg.room_attrs.point_count[node]) == 5
    assert bool(sg.rooms.edges.valid[slot]) and bool(sg.room_attrs.failed[failed])
    assert onp.allclose(onp.asarray(sg.rooms.poses.wxyz_xyz_logs)[failed][4:7], [2.5, 0, 0])
    assert not onp.asarray(live_graph(sg).node_mask)[failed]
    # The state is one pytree: it flattens and rebuilds.
    leaves, treedef = jax.tree.flatten(new)
    assert isinstance(jax.tree.unflatten(treedef, leaves), MapState)


def test_open_plan_area_labels_sit_beside_the_room_cloud(mapped, tmp_path):
    mapper, result = mapped
    # The fake rooms are not open-plan: no room carries labels; a labelled room keeps one per cloud row.
    assert all(r.areas is None for r in result.rooms)
    room = next(f for f in mapper.store if mapper._live(f))
    n = int(result.scene_graph.room_attrs.point_count[room.node])
    labelled = dataclasses.replace(result, frames=[dataclasses.replace(f, areas=onp.arange(n) % 2)
                                                   if f.id == room.id else f for f in result.frames])
    rec = labelled.rooms[room.id]
    assert rec.areas.shape == (rec.points.shape[0],) == (len(rec.colors),)
    back = load_map(save_map(labelled, tmp_path / "sg"))  # saved beside the scene graph's cloud rows
    assert onp.array_equal(back.rooms[room.id].areas, rec.areas)
    assert onp.array_equal(back.rooms[room.id].points, rec.points)
