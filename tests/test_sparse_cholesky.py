"""Sparse supernodal Cholesky of the normal equations (issue 3: sparse direct solver).

The factor-and-solve is checked against a dense numpy solve of the same block
matrix assembled independently here, on the structures of real room graphs
(padding, anchor, duplicate and self edges included), in float64 and float32,
single and stacked (vmap); then end to end through ``optimize``: sparse and dense
solves give the same optimum and the same implicit gradients.
"""

from __future__ import annotations

import jax
import jax_dataclasses as jdc
import numpy as onp
import pytest
from jax import numpy as jnp

from lexisg_jax import LexisgError
from lexisg_jax.graph import make_room_graph, stack_graphs
from lexisg_jax.optim import OptimizerConfig, optimize, sparse_plan
from lexisg_jax.optim import sparse_cholesky as sc
from lexisg_jax.optim import sparse_planning as sp
from lexisg_jax.random_graphs import perturb_poses, random_room_graph
from lexisg_jax.sim3 import Sim3


def _free(graph):
    mask = onp.asarray(graph.node_mask)
    return mask & (onp.arange(mask.size) != int(graph.anchor))


def _random_system(graph, b, seed, dtype=onp.float64):
    """Random SPD block system on the graph's structure, and its dense matrix."""
    rng = onp.random.default_rng(seed)
    i, j = onp.asarray(graph.edges.i), onp.asarray(graph.edges.j)
    valid, free = onp.asarray(graph.edges.valid), _free(graph)
    n, e = free.size, i.size
    jac = rng.normal(size=(e, 2, b, b))  # per-edge Jacobian blocks: H = sum J^T J
    diag = onp.zeros((n, b, b))
    hij = onp.zeros((e, b, b))
    dense = onp.zeros((n * b, n * b))
    for k in range(e):
        a, c = jac[k]
        hii, hjj, hac = a.T @ a, c.T @ c, a.T @ c
        hij[k] = hac
        if valid[k]:
            diag[i[k]] += hii
            diag[j[k]] += hjj
    diag += 0.1 * onp.eye(b)  # damping keeps it definite
    for u in range(n):
        if free[u]:
            dense[u * b:(u + 1) * b, u * b:(u + 1) * b] += diag[u]
    for k in range(e):
        a, c = int(i[k]), int(j[k])
        if valid[k] and free[a] and free[c] and a != c:
            dense[a * b:(a + 1) * b, c * b:(c + 1) * b] += hij[k]
            dense[c * b:(c + 1) * b, a * b:(a + 1) * b] += hij[k].T
    rhs = rng.normal(size=(n, b)) * free[:, None]
    keep = onp.repeat(free, b)
    x = onp.zeros(n * b)
    x[keep] = onp.linalg.solve(dense[onp.ix_(keep, keep)], rhs.reshape(-1)[keep])
    return diag.astype(dtype), hij.astype(dtype), rhs.astype(dtype), x.reshape(n, b)


_solve = jax.jit(lambda p, d, h, r: sc.solve(p, sc.factor(p, d, h), r))


@pytest.mark.parametrize("rooms", [2, 5, 23, 50])
@pytest.mark.parametrize("block", [7, 6])
def test_factor_solve_matches_dense(rooms, block):
    graph = random_room_graph(rooms, seed=rooms, loop_closure_fraction=0.4).graph
    plan = sc.plan_sparse(graph, block)
    diag, hij, rhs, want = _random_system(graph, block, seed=rooms)
    got = onp.asarray(_solve(plan, diag, hij, rhs))
    onp.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-10 * onp.abs(want).max())
    assert onp.all(got[~_free(graph)] == 0.0)


def test_float32_matches_dense():
    graph = random_room_graph(40, seed=3).graph
    plan = sc.plan_sparse(graph, 7)
    diag, hij, rhs, want = _random_system(graph, 7, seed=3, dtype=onp.float32)
    got = onp.asarray(_solve(plan, diag, hij, rhs))
    assert got.dtype == onp.float32
    onp.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3 * onp.abs(want).max())


def test_odd_structures_padding_duplicates_and_components():
    # Two components (the anchor's and another), a duplicate edge, a triangle, padded
    # node and edge slots: the plan keeps exactly what the dense matrix has.
    poses = onp.tile(onp.array([1.0, 0, 0, 0, 0, 0, 0, 0]), (9, 1))
    edges_i = [0, 1, 1, 2, 4, 5, 6, 6, 7]
    edges_j = [1, 2, 2, 3, 5, 6, 7, 4, 8]
    meas = onp.tile(onp.array([1.0, 0, 0, 0, 0, 0, 0, 0]), (len(edges_i), 1))
    graph = make_room_graph(poses, edges_i, edges_j, meas, onp.eye(7), node_capacity=16,
                            edge_capacity=16)
    plan = sc.plan_sparse(graph, 7)
    diag, hij, rhs, want = _random_system(graph, 7, seed=11)
    got = onp.asarray(_solve(plan, diag, hij, rhs))
    onp.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_stacked_plan_under_vmap_matches_each_graph():
    graphs = [random_room_graph(n, seed=s, node_capacity=32, edge_capacity=64).graph
              for n, s in [(9, 0), (20, 1), (32, 2)]]
    stacked = stack_graphs(graphs)
    plan = sc.plan_sparse(stacked, 7)
    systems = [_random_system(g, 7, seed=k) for k, g in enumerate(graphs)]
    diag, hij, rhs, want = (onp.stack(x) for x in zip(*systems))
    got = jax.jit(jax.vmap(lambda p, d, h, r: sc.solve(p, sc.factor(p, d, h), r)))(
        plan, diag, hij, rhs)
    onp.testing.assert_allclose(onp.asarray(got), want, rtol=1e-9, atol=1e-10)


def test_batch_plan_solves_the_stack_as_one_block_diagonal_system():
    from lexisg_jax.optim.linear_solvers import solve_sparse
    from lexisg_jax.optim.normal_equations import BlockSystem

    graphs = [random_room_graph(n, seed=s, node_capacity=32, edge_capacity=64).graph
              for n, s in [(9, 0), (20, 1), (32, 2)]]
    stacked = stack_graphs(graphs)
    bp = sc.plan_batch(stacked, 7)
    assert (bp.num_graphs, bp.num_nodes, bp.block) == (3, 32, 7)
    systems = [_random_system(g, 7, seed=k) for k, g in enumerate(graphs)]
    diag, hij, rhs, want = (onp.stack(x) for x in zip(*systems))
    free = onp.stack([_free(g) for g in graphs])
    zeros = onp.zeros_like(hij)
    system = BlockSystem(
        i=stacked.edges.i, j=stacked.edges.j, hii=zeros, hjj=zeros, hij=jnp.asarray(hij),
        diag=jnp.asarray(diag * free[..., None, None]), grad=jnp.asarray(rhs),
        free=jnp.asarray(free),
    )
    damp = jnp.zeros(rhs.shape)
    solve = jax.jit(jax.vmap(lambda s, d, r: solve_sparse(bp, s, d, r)))
    got = solve(system, damp, jnp.asarray(rhs))
    onp.testing.assert_allclose(onp.asarray(got), want, rtol=1e-9, atol=1e-10)
    # A failed graph (indefinite: negated diagonal) spoils only itself, not the others
    # (they share the factorisation's padding slots).
    bad = system._replace(diag=system.diag.at[1].multiply(-1.0))
    got = onp.asarray(solve(bad, damp, jnp.asarray(rhs)))
    assert not onp.isfinite(got[1]).all()
    onp.testing.assert_allclose(got[[0, 2]], want[[0, 2]], rtol=1e-9, atol=1e-10)
    # Not the planned batch: a clear error while tracing, not a wrong answer.
    two = jax.tree_util.tree_map(lambda x: x[:2], (system, damp, jnp.asarray(rhs)))
    with pytest.raises(ValueError, match="BatchPlan of 3 graphs"):
        jax.vmap(lambda s, d, r: solve_sparse(bp, s, d, r))(*two)
    # One graph without vmap: NaN (the LM step rejects it), never a silent answer.
    one = jax.tree_util.tree_map(lambda x: x[0], (system, damp, jnp.asarray(rhs)))
    assert onp.isnan(onp.asarray(solve_sparse(bp, *one))).all()


def test_indefinite_matrix_gives_nan_not_an_exception():
    graph = random_room_graph(12, seed=0).graph
    plan = sc.plan_sparse(graph, 7)
    diag, hij, rhs, _ = _random_system(graph, 7, seed=0)
    diag = -diag
    got = onp.asarray(_solve(plan, diag, hij, rhs))
    assert not onp.all(onp.isfinite(got))


def test_nested_dissection_keeps_chain_levels_logarithmic():
    # A 512-room walk: the tree of supernodes is shallow (levels ~ log N, not N; the
    # batched steps bound the levels from above), and the padded factorisation is far
    # cheaper than dense.
    graph = random_room_graph(512, seed=0).graph
    stats = sc.plan_stats(sc.plan_sparse(graph, 7))
    assert stats["steps"] <= 64
    dense_flops = (512 * 7) ** 3 / 3
    assert stats["flops"] < dense_flops / 50


def test_optimize_sparse_equals_dense():
    graph = random_room_graph(40, seed=5).graph
    dense, info_d = optimize(graph, OptimizerConfig(linear_solver="cholesky"))
    sparse, info_s = optimize(graph, OptimizerConfig(linear_solver="sparse"))
    assert bool(info_s.converged)
    assert int(info_s.iterations) == int(info_d.iterations)
    onp.testing.assert_allclose(float(info_s.final_cost), float(info_d.final_cost), rtol=1e-10)
    onp.testing.assert_allclose(
        onp.asarray(sparse.poses.wxyz_xyz_logs), onp.asarray(dense.poses.wxyz_xyz_logs),
        atol=1e-9)


def test_auto_uses_sparse_above_dense_max_dof_and_batches():
    # Two graphs of one structure (one plan shape: one compile each path) with
    # different measurements and starts.
    base = random_room_graph(14, seed=4, node_capacity=16, edge_capacity=32).graph
    other = perturb_poses(base, seed=1, max_rotation=0.3, max_log_scale=0.2)
    scaled = jnp.asarray(base.edges.sqrt_info) * 1.5
    other = jdc.replace(other, edges=jdc.replace(other.edges, sqrt_info=scaled))
    graphs = [base, other]
    # 16 slots x 7 > 64: sparse, for single graphs and (with the batch limit lowered
    # too) for the stacked pair; by default stacked graphs stay dense up to 512.
    cfg = OptimizerConfig(dense_max_dof=64, batch_dense_max_dof=64)
    assert cfg.wants_sparse(16) and not OptimizerConfig().wants_sparse(16)
    assert cfg.for_batch().wants_sparse(16)
    assert not OptimizerConfig(dense_max_dof=64).for_batch().wants_sparse(16)
    assert OptimizerConfig(dense_max_dof=64).for_batch().wants_sparse(80)
    solo = [optimize(g, cfg)[1] for g in graphs]
    _, info = optimize(stack_graphs(graphs), cfg)
    dense = [optimize(g, OptimizerConfig(linear_solver="cholesky"))[1] for g in graphs]
    assert float(solo[0].final_cost) != float(solo[1].final_cost)
    for k in range(2):
        assert bool(info.converged[k])
        onp.testing.assert_allclose(float(info.final_cost[k]), float(solo[k].final_cost),
                                    rtol=1e-10)
        onp.testing.assert_allclose(float(solo[k].final_cost), float(dense[k].final_cost),
                                    rtol=1e-10)


@pytest.mark.slow  # compiles the forward and implicit backward passes twice (~1 min)
def test_gradients_through_sparse_solve_match_dense():
    graph = random_room_graph(14, seed=2).graph

    def loss(measured, cfg, plan=None):
        edges = jdc.replace(graph.edges, measured=Sim3(measured))
        solved, _ = optimize(jdc.replace(graph, edges=edges), cfg, plan=plan)
        return jnp.sum(solved.poses.translation() ** 2)

    measured = graph.edges.measured.wxyz_xyz_logs
    cfg_s = OptimizerConfig(linear_solver="sparse")
    plan = sparse_plan(graph, cfg_s)
    g_sparse = jax.grad(lambda m: loss(m, cfg_s, plan))(measured)
    g_dense = jax.grad(lambda m: loss(m, OptimizerConfig(linear_solver="cholesky")))(measured)
    assert float(jnp.max(jnp.abs(g_dense))) > 1e-3
    onp.testing.assert_allclose(onp.asarray(g_sparse), onp.asarray(g_dense), atol=1e-7)


def test_batch_plan_under_your_own_vmap_equals_the_stacked_solve():
    from lexisg_jax.optim import batch_plan

    graphs = [random_room_graph(n, seed=40 + n, node_capacity=8, edge_capacity=16).graph
              for n in (5, 8, 7)]
    stacked = stack_graphs(graphs)
    cfg = OptimizerConfig(dense_max_dof=0, batch_dense_max_dof=0)  # sparse at 8 slots
    bp = batch_plan(stacked, cfg)
    assert batch_plan(stacked, cfg) is bp  # cached
    _, info = optimize(stacked, cfg)  # plans by itself: the same batch plan
    mine = jax.jit(jax.vmap(lambda g: optimize(g, cfg, validate=False, plan=bp)[1].final_cost))
    cost = mine(stacked)
    assert bool(info.converged.all())
    onp.testing.assert_allclose(onp.asarray(cost), onp.asarray(info.final_cost), rtol=1e-10)
    # A batch plan with one graph, or with another stack, is refused at the edge.
    with pytest.raises(LexisgError, match="BatchPlan made for a stack of 3 graphs, given one"):
        optimize(graphs[0], cfg, plan=bp)
    with pytest.raises(LexisgError, match="given a stack of 2"):
        optimize(stack_graphs(graphs[:2]), cfg, plan=bp)
    # A stack whose structure is traced cannot be planned: it stays dense (not CG).
    assert OptimizerConfig().for_batch().wants_sparse(32)
    assert OptimizerConfig().for_batch(plannable=False).uses_dense(32)


def test_batch_plan_is_found_by_identity_like_a_single_graph_plan(monkeypatch):
    from lexisg_jax.optim import api, batch_plan

    graphs = [random_room_graph(n, seed=50 + n, node_capacity=8, edge_capacity=16).graph
              for n in (5, 8, 7)]
    stacked = stack_graphs(graphs)
    cfg = OptimizerConfig(dense_max_dof=0, batch_dense_max_dof=0)
    bp = batch_plan(stacked, cfg)
    hashed = []
    real = api._structure_key
    monkeypatch.setattr(api, "_structure_key", lambda g, b: hashed.append(b) or real(g, b))
    moved = jdc.replace(stacked, poses=Sim3(stacked.poses.wxyz_xyz_logs + 0.0))
    assert batch_plan(stacked, cfg) is bp and batch_plan(moved, cfg) is bp
    assert hashed == []  # the same structure arrays: found by identity, not hashed again
    copy = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), stacked)
    assert batch_plan(copy, cfg) is bp  # new arrays of the same structure: by content
    assert len(hashed) == 1
    assert batch_plan(copy, cfg) is bp and len(hashed) == 1  # and now by identity
    # The stack's per-graph plan of the same arrays and block is another entry.
    assert isinstance(sparse_plan(stacked, cfg), sc.SparsePlan)


def test_plan_for_another_shape_is_refused():
    small = random_room_graph(8, seed=0).graph
    big = random_room_graph(40, seed=0).graph
    with pytest.raises(LexisgError, match="plan"):
        optimize(big, OptimizerConfig(linear_solver="sparse"),
                 plan=sparse_plan(small, OptimizerConfig(linear_solver="sparse")))


def test_plan_cache_reuses_plans():
    graph = random_room_graph(16, seed=9).graph
    cfg = OptimizerConfig(linear_solver="sparse")
    assert sparse_plan(graph, cfg) is sparse_plan(graph, cfg)


def test_plan_cache_by_identity_is_only_for_immutable_arrays():
    graph = random_room_graph(16, seed=9).graph
    cfg = OptimizerConfig(linear_solver="sparse")
    # Same structure in new jax arrays: found by content (hash), the same plan.
    copy = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), graph)
    assert copy.edges.i is not graph.edges.i
    assert sparse_plan(copy, cfg) is sparse_plan(graph, cfg)
    # numpy structure arrays can change in place: the changed structure gets its own plan.
    i = onp.array(graph.edges.i)
    j = onp.array(graph.edges.j)
    host = jdc.replace(graph, edges=jdc.replace(graph.edges, i=i, j=j))
    before = sparse_plan(host, cfg)
    assert sparse_plan(host, cfg) is before
    valid = onp.asarray(graph.edges.valid)
    k = int(onp.flatnonzero(valid)[-1])
    pairs = {(int(a), int(b)) for a, b in zip(i[valid], j[valid])}
    new_j = next(v for v in range(16) if v != i[k] and (int(i[k]), v) not in pairs
                 and (v, int(i[k])) not in pairs and bool(graph.node_mask[v]))
    j[k] = new_j  # one edge moved to a pair of rooms not joined before
    after = sparse_plan(host, cfg)
    assert after is not before
    moved = jdc.replace(host, edges=jdc.replace(host.edges, i=jnp.asarray(i), j=jnp.asarray(j)))
    assert sparse_plan(moved, cfg) is after  # the plan of the structure as it is now


def test_optimize_plans_when_only_values_are_traced(monkeypatch):
    """Under jax.grad of the measurements the structure is concrete: sparse, not CG."""
    from lexisg_jax.optim import api

    graph = random_room_graph(14, seed=2).graph
    cfg = OptimizerConfig(dense_max_dof=64)
    assert cfg.wants_sparse(16)
    planned = []
    real = api.sparse_plan
    monkeypatch.setattr(api, "sparse_plan", lambda g, c=None: planned.append(1) or real(g, c))

    def loss(measured):
        edges = jdc.replace(graph.edges, measured=Sim3(measured))
        solved, _ = optimize(jdc.replace(graph, edges=edges), cfg)
        return jnp.sum(solved.poses.translation() ** 2)

    shape = jax.eval_shape(jax.grad(loss), graph.edges.measured.wxyz_xyz_logs)  # traces only
    assert shape.shape == graph.edges.measured.wxyz_xyz_logs.shape
    assert planned  # structure planned on the host although the values were traced
    planned.clear()
    jax.eval_shape(lambda g: optimize(g, cfg)[0].poses.wxyz_xyz_logs, graph)
    assert not planned  # the whole graph traced: no host structure, no plan


def test_segments_cover_the_steps_in_order_and_bound_their_shapes():
    rng = onp.random.default_rng(0)
    shapes = [tuple(int(v) for v in rng.integers(1, 9, size=3)) for _ in range(30)]
    for cap in (1, 4, 10, 30, 40):
        segs = sp._segment_steps(shapes, 7, max_segments=cap)
        assert 1 <= len(segs) <= min(cap, len(shapes))
        assert segs[0][0] == 0 and segs[-1][1] == len(shapes)
        for (a, z, shape), nxt in zip(segs, segs[1:] + [(len(shapes),)]):
            assert a < z == nxt[0]  # contiguous, in order
            for k in range(a, z):
                assert all(p >= q for p, q in zip(shape, shapes[k]))
        if cap >= len(shapes):
            assert [s[2] for s in segs] == shapes  # nothing padded


def test_segmented_plan_scans_steps_and_still_matches_dense(monkeypatch):
    # Force few segments so that several steps share one padded, scanned shape.
    graph = random_room_graph(128, seed=3, loop_closure_fraction=0.3).graph
    full = sc.plan_stats(sc.plan_sparse(graph, 7))
    monkeypatch.setattr(sp, "_MAX_SEGMENTS", 3)
    plan = sc.plan_sparse(graph, 7)
    stats = sc.plan_stats(plan)
    assert stats["segments"] <= 3 < full["segments"]
    assert max(stats["steps_per_segment"]) > 1
    assert stats["steps"] == full["steps"] and stats["flops"] >= full["flops"]
    diag, hij, rhs, want = _random_system(graph, 7, seed=3)
    got = onp.asarray(_solve(plan, diag, hij, rhs))
    onp.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-10 * onp.abs(want).max())


@pytest.mark.parametrize("segments", [3, 24])
def test_factor_solve_in_one_pass_equals_factor_then_solve(monkeypatch, segments):
    monkeypatch.setattr(sp, "_MAX_SEGMENTS", segments)
    graph = random_room_graph(64, seed=8, loop_closure_fraction=0.3).graph
    plan = sc.plan_sparse(graph, 7)
    diag, hij, rhs, want = _random_system(graph, 7, seed=8)
    x, fac = jax.jit(sc.factor_solve)(plan, diag, hij, rhs)
    onp.testing.assert_allclose(onp.asarray(x), want, rtol=1e-9, atol=1e-10 * onp.abs(want).max())
    # The factor it returns is the factor: solving another right-hand side with it.
    rhs2 = rhs[::-1] * _free(graph)[:, None]
    got2 = jax.jit(sc.solve)(plan, fac, rhs2)
    onp.testing.assert_allclose(
        onp.asarray(got2), onp.asarray(_solve(plan, diag, hij, rhs2)), rtol=1e-10, atol=1e-12)


def test_level_runs_of_one_padded_shape_form_one_step():
    # Three fronts of one tree level whose cheapest split is into runs padded to
    # (4, 16), (3, 24) and (4, 16) node blocks: the two runs of one shape must become
    # one step. (Keyed by shape, one of them used to overwrite the other, so its
    # supernodes were never factorised: a wrong LM step on slambook2's sphere.g2o.)
    out = sp._split_level([3, 4, 4], [17, 16, 13], [10, 11, 12], 6)
    shapes = [shape for shape, _ in out]
    assert len(shapes) == len(set(shapes))
    assert sorted(m for _, group in out for m in group) == [10, 11, 12]
    sizes = {10: (3, 17), 11: (4, 16), 12: (4, 13)}
    for (cmax, rmax), group in out:
        assert all(sizes[m][0] <= cmax and sizes[m][1] <= rmax for m in group)


def test_plan_of_a_dense_sphere_factorises_every_node():
    # slambook2's sphere (2,500 poses, 9,799 edges; denser than sphere2500): every
    # free node is a column of exactly one planned front.
    from conftest import shared_file
    from lexisg_jax.io.g2o import read_g2o

    graph, _ = read_g2o(shared_file("slambook2", "ch10", "sphere.g2o"))
    free = _free(graph)
    _, _, _, levels, _ = sp._plan_arrays(
        onp.asarray(graph.edges.i), onp.asarray(graph.edges.j),
        onp.asarray(graph.edges.valid), free, 6,
    )
    count = onp.zeros(free.size + 1, int)
    for _, _, _, cix, _, pad in levels.values():
        for t in range(cix.shape[0]):
            count[cix[t][~pad[t]]] += 1
    assert onp.all(count[:-1][free] == 1)
