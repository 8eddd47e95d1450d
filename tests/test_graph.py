"""Room pose graph: builders, padding, stacking, functional updates, jit behaviour."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lexisg_jax.errors import LexisgError
from lexisg_jax.graph import (
    EdgeKind,
    RoomPoseGraph,
    add_edge,
    add_room,
    capacity_bucket,
    empty_room_graph,
    grow,
    isotropic_sqrt_info,
    make_room_graph,
    merge_rooms,
    num_edges,
    num_rooms,
    pad_graph,
    remove_rooms,
    reserve,
    sqrt_info_from_information,
    stack_graphs,
    try_add_edge,
    try_add_room,
    unstack_graphs,
)
from lexisg_jax.sim3 import Sim3


def _params(n, seed=0):
    """Random Sim(3) parameters and their 4x4 matrices (numpy only: no compiles)."""
    rng = np.random.default_rng(seed)
    rot = Rotation.random(n, random_state=rng)
    xyz = rng.normal(size=(n, 3))
    log_s = rng.uniform(-0.5, 0.5, size=n)
    q = rot.as_quat()  # xyzw
    params = np.concatenate([q[:, 3:], q[:, :3], xyz, log_s[:, None]], axis=1)
    mats = np.tile(np.eye(4), (n, 1, 1))
    mats[:, :3, :3] = rot.as_matrix() * np.exp(log_s)[:, None, None]
    mats[:, :3, 3] = xyz
    return params, mats


def _from_matrices(mats):
    s = np.cbrt(np.linalg.det(mats[:, :3, :3]))
    q = Rotation.from_matrix(mats[:, :3, :3] / s[:, None, None]).as_quat()
    return np.concatenate([q[:, 3:], q[:, :3], mats[:, :3, 3], np.log(s)[:, None]], axis=1)


def _poses(n, seed=0, dtype=np.float64):
    return Sim3(jnp.asarray(_params(n, seed)[0], dtype))


def _chain(n, seed=0, **kw):
    params, mats = _params(n, seed)
    poses = Sim3(jnp.asarray(params))
    rel = Sim3(jnp.asarray(_from_matrices(np.linalg.inv(mats[:-1]) @ mats[1:]).reshape(-1, 8)))
    return make_room_graph(
        poses, np.arange(n - 1), np.arange(1, n), rel, jnp.eye(7), EdgeKind.TRANSITION, **kw
    )


def _cost_fn(graph: RoomPoseGraph) -> jax.Array:
    """Sum over valid edges of |S (params(Z^-1 T_i^-1 T_j) - params(I))|^2.

    Zero exactly when every valid edge is satisfied; a cheap stand-in for the Log
    residual (Sim3.log is slow to compile) with the same gather/mask structure.
    """
    ed = graph.edges
    ti = jax.tree.map(lambda x: x[ed.i], graph.poses)
    tj = jax.tree.map(lambda x: x[ed.j], graph.poses)
    err = (ed.measured.inverse() @ ti.inverse() @ tj).parameters()
    err = err * jnp.sign(err[:, :1])  # q and -q are the same rotation
    r = (err - jnp.array([1.0, 0, 0, 0, 0, 0, 0, 0]))[:, 1:]
    w = jnp.einsum("eab,eb->ea", ed.sqrt_info, r)
    return jnp.sum(jnp.where(ed.valid[:, None], w**2, 0.0))


_cost = jax.jit(_cost_fn)


def test_capacity_bucket():
    assert [capacity_bucket(n) for n in (0, 1, 7, 8, 9, 16, 17, 1000)] == [
        8, 8, 8, 8, 16, 16, 32, 1024
    ]
    assert capacity_bucket(3, minimum=1) == 4 and capacity_bucket(1, minimum=1) == 1
    assert capacity_bucket(5, minimum=6) == 8


def test_make_room_graph_pads_with_safe_values():
    g = _chain(5)
    assert g.node_mask.shape == (8,) and g.edges.valid.shape == (8,)
    assert int(num_rooms(g)) == 5 and int(num_edges(g)) == 4
    np.testing.assert_array_equal(np.asarray(g.node_mask), [1] * 5 + [0] * 3)
    np.testing.assert_array_equal(np.asarray(g.edges.valid), [1] * 4 + [0] * 4)
    np.testing.assert_array_equal(
        np.asarray(g.poses.wxyz_xyz_logs[5:]), np.tile([1.0, 0, 0, 0, 0, 0, 0, 0], (3, 1))
    )
    np.testing.assert_array_equal(np.asarray(g.edges.i[4:]), 0)
    np.testing.assert_array_equal(np.asarray(g.edges.j[4:]), 0)
    np.testing.assert_array_equal(np.asarray(g.edges.sqrt_info[4:]), np.tile(np.eye(7), (4, 1, 1)))
    assert g.edges.i.dtype == jnp.int32 and g.anchor.dtype == jnp.int32
    assert g.node_mask.dtype == bool and g.edges.valid.dtype == bool
    # Exact chain measurements: zero cost; padded edges (i = j = 0, identity) add nothing.
    assert float(_cost(g)) == pytest.approx(0.0, abs=1e-20)
    unmasked = jdc.replace(g, edges=jdc.replace(g.edges, valid=jnp.ones(8, bool)))
    assert float(_cost(unmasked)) == pytest.approx(0.0, abs=1e-20)


def test_make_room_graph_capacities_kind_and_float32():
    g = _chain(3, node_capacity=4, edge_capacity=32)
    assert g.node_mask.shape == (4,) and g.edges.valid.shape == (32,)
    assert np.all(np.asarray(g.edges.kind[:2]) == EdgeKind.TRANSITION)
    g32 = make_room_graph(_poses(3, dtype=jnp.float32), [0], [2], Sim3.identity((1,)), np.eye(7))
    assert g32.poses.wxyz_xyz_logs.dtype == jnp.float32
    assert g32.edges.sqrt_info.dtype == jnp.float32
    assert g32.edges.measured.wxyz_xyz_logs.dtype == jnp.float32
    assert int(g32.edges.kind[0]) == EdgeKind.ODOMETRY
    with pytest.raises(LexisgError, match="node_capacity"):
        _chain(9, node_capacity=8)


def test_make_room_graph_without_edges():
    g = make_room_graph(_poses(2), [], [], Sim3.identity((0,)), np.zeros((0, 7, 7)))
    assert int(num_rooms(g)) == 2 and int(num_edges(g)) == 0 and g.edges.valid.shape == (8,)


def test_stack_and_unstack():
    a, b = _chain(3), _chain(12, seed=1)
    s = stack_graphs([a, b])
    assert s.node_mask.shape == (2, 16) and s.edges.valid.shape == (2, 16)
    np.testing.assert_array_equal(np.asarray(num_rooms(s)), [3, 12])
    costs = jax.jit(jax.vmap(_cost))(s)
    assert costs.shape == (2,) and np.allclose(np.asarray(costs), 0.0, atol=1e-20)
    a2, b2 = unstack_graphs(s)
    np.testing.assert_array_equal(np.asarray(a2.poses.wxyz_xyz_logs[:8]), a.poses.wxyz_xyz_logs)
    np.testing.assert_array_equal(np.asarray(b2.edges.i), np.asarray(b.edges.i))
    assert int(num_edges(a2)) == 2
    with pytest.raises(LexisgError):
        stack_graphs([])


def test_add_room_and_edge_fill_first_free_slot():
    g = _chain(3)
    g, k = add_room(g, Sim3.identity())
    assert int(k) == 3 and int(num_rooms(g)) == 4
    g = add_edge(g, 3, 0, Sim3.identity(), isotropic_sqrt_info(0.1, 0.2, 0.3), EdgeKind.LOOP_CLOSURE)
    assert int(num_edges(g)) == 3
    assert (int(g.edges.i[2]), int(g.edges.j[2]), int(g.edges.kind[2])) == (3, 0, 1)
    np.testing.assert_allclose(np.diag(np.asarray(g.edges.sqrt_info[2])), [10] * 3 + [5] * 3 + [1 / 0.3])
    g = remove_rooms(g, [1])
    g, k = add_room(g, Sim3.identity())
    assert int(k) == 1  # freed slot is reused


def test_add_room_to_empty_graph_sets_anchor():
    g = empty_room_graph(8, 8)
    assert int(num_rooms(g)) == 0
    g, k = add_room(g, Sim3.identity())
    g, k2 = add_room(g, Sim3.identity())
    assert (int(k), int(k2), int(g.anchor)) == (0, 1, 0)


def test_full_graph_raises_eagerly_and_reports_in_jit():
    g = _chain(8)  # 8 nodes fill the 8-slot bucket
    with pytest.raises(LexisgError, match="node slots are full"):
        add_room(g, Sim3.identity())
    g2, idx = jax.jit(add_room)(g, Sim3.identity())
    assert int(idx) == -1
    np.testing.assert_array_equal(np.asarray(g2.poses.wxyz_xyz_logs), np.asarray(g.poses.wxyz_xyz_logs))
    g3, idx, ok = try_add_room(g, Sim3.identity())
    assert not bool(ok) and int(idx) == -1
    grown = grow(g)
    assert grown.node_mask.shape == (16,) and grown.edges.valid.shape == (8,)
    grown, idx = add_room(grown, Sim3.identity())
    assert int(idx) == 8
    # Edges: 7 valid in 8 slots; the 8th fits, the 9th does not.
    g = add_edge(g, 0, 7, Sim3.identity(), jnp.eye(7))
    with pytest.raises(LexisgError, match="edge slots are full"):
        add_edge(g, 0, 6, Sim3.identity(), jnp.eye(7))
    g4, ok = jax.jit(try_add_edge)(g, 0, 6, Sim3.identity(), jnp.eye(7), 0)
    assert not bool(ok) and int(num_edges(g4)) == 8
    assert grow(g).edges.valid.shape == (16,)


def test_add_edge_rejects_bad_input():
    g = _chain(3)
    eye = jnp.eye(7)
    with pytest.raises(LexisgError, match=r"^i: node 5 is not a live node"):
        add_edge(g, 5, 0, Sim3.identity(), eye)
    with pytest.raises(LexisgError, match=r"^j: node 4 is not a live node"):
        add_edge(g, 0, 4, Sim3.identity(), eye)  # padded slot
    with pytest.raises(LexisgError, match="to itself"):
        add_edge(g, 1, 1, Sim3.identity(), eye)
    with pytest.raises(LexisgError, match=r"^sqrt_info: singular"):
        add_edge(g, 0, 2, Sim3.identity(), jnp.zeros((7, 7)))
    with pytest.raises(LexisgError, match=r"^measured\[0\]: quaternion not unit"):
        add_edge(g, 0, 2, Sim3(jnp.array([2.0, 0, 0, 0, 0, 0, 0, 0])), eye)
    with pytest.raises(LexisgError, match="unknown edge kind"):
        add_edge(g, 0, 2, Sim3.identity(), eye, 9)
    # Inside jit the same edges are simply not added.
    _, ok = jax.jit(try_add_edge)(g, 1, 1, Sim3.identity(), eye, 0)
    assert not bool(ok)
    _, ok = jax.jit(try_add_edge)(g, 0, 2, Sim3.identity(), eye, 0)
    assert bool(ok)


def test_remove_rooms_invalidates_incident_edges_and_moves_anchor():
    g = _chain(5)
    g = add_edge(g, 0, 4, Sim3.identity(), jnp.eye(7))
    r = remove_rooms(g, [0, 2])
    np.testing.assert_array_equal(np.asarray(r.node_mask[:5]), [0, 1, 0, 1, 1])
    # Edges 0-1, 1-2, 2-3, 3-4, 0-4: only 3-4 survives.
    np.testing.assert_array_equal(np.asarray(r.edges.valid[:5]), [0, 0, 0, 1, 0])
    assert int(r.anchor) == 1  # the anchor 0 was removed: first remaining live node
    assert int(remove_rooms(g, [3]).anchor) == 0
    with pytest.raises(LexisgError, match=r"^indices\[1\]: node 2 is not a live node"):
        remove_rooms(r, [1, 2])
    with pytest.raises(LexisgError, match=r"^indices\[0\]: node 99 out of range"):
        remove_rooms(g, [99])
    # Jitted: out-of-range (incl. negative) indices are ignored, not wrapped.
    rj = jax.jit(remove_rooms)(g, jnp.array([-1, 99, 2]))
    np.testing.assert_array_equal(np.asarray(rj.node_mask[:5]), [1, 1, 0, 1, 1])


def test_merge_rooms():
    g = _chain(5)
    g = add_edge(g, 0, 4, Sim3.identity(), jnp.eye(7))
    merged_pose = Sim3(jnp.array([1.0, 0, 0, 0, 5.0, 0, 0, 0.1]))
    m, k = merge_rooms(g, 3, 1, merged_pose)
    assert int(k) == 1  # first free slot after removing 1 and 3
    np.testing.assert_array_equal(np.asarray(m.node_mask[:5]), [1, 1, 1, 0, 1])
    np.testing.assert_allclose(np.asarray(m.poses.wxyz_xyz_logs[1]), merged_pose.wxyz_xyz_logs)
    # Only 0-4 survives; edges of 1 and 3 are gone.
    np.testing.assert_array_equal(np.asarray(m.edges.valid[:5]), [0, 0, 0, 0, 1])
    assert int(m.anchor) == 0
    m2, k2 = merge_rooms(g, 0, 2, merged_pose)
    assert int(k2) == 0 and int(m2.anchor) == 0
    m3, k3 = merge_rooms(_chain(5, anchor=4), 4, 2, merged_pose)
    assert int(k3) == 2 and int(m3.anchor) == 2  # the anchor follows the merge
    mj, kj = jax.jit(merge_rooms)(g, 3, 1, merged_pose)
    np.testing.assert_array_equal(np.asarray(mj.node_mask), np.asarray(m.node_mask))
    with pytest.raises(LexisgError, match="itself"):
        merge_rooms(g, 2, 2, merged_pose)
    with pytest.raises(LexisgError, match="not a live node"):
        merge_rooms(g, 2, 6, merged_pose)


def test_grow_reserve_and_pad():
    g = _chain(3)
    assert grow(g).node_mask.shape == (8,)  # not full: unchanged
    assert grow(g, 32, 64).edges.valid.shape == (64,)
    r = reserve(g, extra_nodes=6, extra_edges=20)
    assert r.node_mask.shape == (16,) and r.edges.valid.shape == (32,)
    assert pad_graph(g, 8, 8) is g
    with pytest.raises(LexisgError, match="edge_capacity"):
        pad_graph(g, 8, 4)


def test_sqrt_info_helpers():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 7))
    omega = a @ a.T + 7 * np.eye(7)
    s = np.asarray(sqrt_info_from_information(omega))
    np.testing.assert_allclose(s.T @ s, omega, rtol=1e-12, atol=1e-12)
    assert np.allclose(np.tril(s, -1), 0.0) and np.all(np.diag(s) > 0)
    batch = np.asarray(sqrt_info_from_information(np.stack([omega, 2 * omega])))
    np.testing.assert_allclose(batch[1], np.sqrt(2) * s, rtol=1e-12)
    bad = omega.copy()
    bad[6, 6] = -1.0
    with pytest.raises(LexisgError, match="^information: not positive definite"):
        sqrt_info_from_information(bad)
    with pytest.raises(LexisgError, match=r"^information\[1\]: not positive definite"):
        sqrt_info_from_information(np.stack([omega, bad]))
    asym = omega.copy()
    asym[0, 1] += 1.0
    with pytest.raises(LexisgError, match=r"^information\[0, 1\]: not symmetric"):
        sqrt_info_from_information(asym)
    with pytest.raises(LexisgError, match="^sigma_r"):
        isotropic_sqrt_info(0.1, 0.0, 1.0)
    with pytest.raises(LexisgError, match="^sigma_s"):
        isotropic_sqrt_info(0.1, 0.1, float("nan"))


def test_stream_within_bucket_does_not_recompile():
    cost = jax.jit(lambda g: _cost_fn(g))  # a fresh cache
    step = jax.jit(
        lambda g, p, i, z: try_add_edge(try_add_room(g, p)[0], i, i + 1, z, jnp.eye(7), 0)[0]
    )
    g = _chain(2, node_capacity=16, edge_capacity=16)
    values = []
    for k in range(2, 12):
        g = step(g, Sim3.identity(), jnp.asarray(k - 1), Sim3.identity())
        values.append(float(cost(g)))
    assert int(num_rooms(g)) == 12 and int(num_edges(g)) == 11
    assert cost._cache_size() == 1 and step._cache_size() == 1
    # Eagerly rebuilt graphs of growing size within one bucket also share one compile.
    cost2 = jax.jit(lambda g: _cost_fn(g))
    for n in range(10, 17):
        cost2(_chain(n))
    assert cost2._cache_size() == 1
    cost2(_chain(17))  # next bucket: one more
    assert cost2._cache_size() == 2
    assert all(np.isfinite(values))
