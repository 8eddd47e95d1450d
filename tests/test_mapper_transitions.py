"""The mapper's state is one pytree changed only by pure transitions.

A hand-built state (no front end): each transition returns a new state and leaves its
input untouched; a failed room is a failed node on a leaf edge, placed where the edge
puts it and hidden from the optimiser's graph; the state flattens and rebuilds. The
records a mapped scene reports are read off its scene graph
(``tests/test_export.py::test_the_records_are_read_off_the_scene_graph``).
"""

from __future__ import annotations

import jax
import numpy as onp

from lexisg_jax.graph import EdgeKind
from lexisg_jax.mapper.transitions import (
    MapState, edge_added, initial_map_state, live_graph, poses_optimised, room_added, room_failed,
)
from lexisg_jax.rooms.hysteresis import hysteresis_params, initial_hysteresis_state
from lexisg_jax.scene_graph import FailureReason, validate_scene_graph


def test_transitions_return_new_states_and_leave_their_input_alone():
    state = initial_map_state(initial_hysteresis_state(hysteresis_params()), 8)
    one = onp.r_[1.0, 0, 0, 0, 0, 0, 0, 0]
    state, a = room_added(state, one, (0, 10), onp.zeros((4, 3)))
    before = [onp.array(x) for x in jax.tree.leaves(state)]
    new, b = room_added(state, onp.r_[1.0, 0, 0, 0, 2.0, 0, 0, 0], (10, 20), onp.ones((5, 3)))
    new, slot = edge_added(new, a, b, onp.r_[1.0, 0, 0, 0, 2.0, 0, 0, 0], onp.eye(7), EdgeKind.TRANSITION)
    new, failed = room_failed(new, (20, 30), b, onp.r_[1.0, 0, 0, 0, 0.5, 0, 0, 0], 10.0)
    for x, y in zip(before, jax.tree.leaves(state)):  # the input state is unchanged
        assert onp.array_equal(x, onp.asarray(y), equal_nan=True)
    sg = validate_scene_graph(new.scene)
    assert [int(sg.room_attrs.point_count[k]) for k in (a, b, failed)] == [4, 5, 0]
    assert (int(sg.room_attrs.frame_start[b]), int(sg.room_attrs.frame_end[b])) == (10, 20)
    assert bool(sg.rooms.edges.valid[slot]) and bool(sg.room_attrs.failed[failed])
    assert int(sg.room_attrs.failure_reason[failed]) == FailureReason.RECONSTRUCTION
    assert onp.allclose(onp.asarray(sg.rooms.poses.wxyz_xyz_logs)[failed][4:7], [2.5, 0, 0])
    live = live_graph(sg)  # what the optimiser solves: no failed node, no leaf edge
    assert onp.asarray(live.node_mask).tolist()[:3] == [True, True, False]
    assert int(onp.asarray(live.edges.valid).sum()) == 1
    # Optimised poses move the failed node along its leaf edge.
    poses = onp.array(sg.rooms.poses.wxyz_xyz_logs)
    poses[b, 4] = 3.0
    moved = poses_optimised(new, poses)
    assert onp.allclose(onp.asarray(moved.scene.rooms.poses.wxyz_xyz_logs)[failed][4:7], [3.5, 0, 0])
    # The state is one pytree: it flattens and rebuilds.
    leaves, treedef = jax.tree.flatten(moved)
    assert isinstance(jax.tree.unflatten(treedef, leaves), MapState)
