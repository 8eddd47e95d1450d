"""Starts of LM: chordal relaxation and spanning tree (SE(3) and Sim(3)), and gradients
that do not depend on the start."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.optim import OptimizerConfig, optimize
from lexisg_jax.optim.initialisation import chordal_params, spanning_tree_params
from lexisg_jax.random_graphs import perturb_poses, random_room_graph


@pytest.fixture(scope="module")
def graphs():
    g = random_room_graph(12, seed=1, loop_closure_fraction=0.5).graph
    # Scales unperturbed: SE(3) mode holds them, so its optimum would move with them.
    return g, perturb_poses(g, seed=3, max_rotation=np.pi * 0.95, max_log_scale=0.0,
                            translation_sigma=5.0)


@pytest.mark.parametrize("mode", ["sim3", "se3"])
def test_chordal_start_ignores_the_input_poses_and_reaches_the_optimum(graphs, mode):
    g, bad = graphs
    free = np.asarray(g.node_mask) & (np.arange(g.node_mask.shape[0]) != int(g.anchor))
    a = np.asarray(chordal_params(g, mode))
    b = np.asarray(chordal_params(bad, mode))
    cols = slice(0, 8) if mode == "sim3" else slice(0, 4)  # SE(3) keeps the input scales
    np.testing.assert_allclose(a[free, cols], b[free, cols], atol=1e-9)  # only the anchor counts
    np.testing.assert_allclose(np.linalg.norm(a[:, :4], axis=1), 1.0, atol=1e-12)
    cfg = OptimizerConfig(mode=mode)
    _, ref = optimize(g, cfg)
    _, far = optimize(bad, cfg)
    _, chordal = optimize(bad, OptimizerConfig(mode=mode, init="chordal"))
    assert bool(chordal.converged)
    assert float(chordal.initial_cost) < float(far.initial_cost)
    assert float(chordal.final_cost) == pytest.approx(float(ref.final_cost), rel=1e-7)


def test_spanning_tree_start_satisfies_the_tree_edges_exactly(graphs):
    g, bad = graphs
    p = spanning_tree_params(bad)
    # Every node of the walk is reached; the odometry chain (k, k+1) holds for at least
    # the tree's edges, so the start's cost is at most the loop closures' share.
    from lexisg_jax.optim.residuals import edge_residuals

    e = np.asarray(edge_residuals(p, bad))
    valid = np.asarray(bad.edges.valid)
    exact = np.linalg.norm(e, axis=1)[valid] < 1e-9
    assert exact.sum() >= int(np.asarray(bad.node_mask).sum()) - 1
    _, info = optimize(bad, OptimizerConfig(init="spanning_tree"))
    _, ref = optimize(g, OptimizerConfig())
    assert float(info.final_cost) == pytest.approx(float(ref.final_cost), rel=1e-7)


@pytest.mark.slow
def test_gradients_through_a_chordal_start_equal_those_from_odometry(graphs):
    g, _ = graphs

    def loss(measured, init):
        gg = type(g)(poses=g.poses, node_mask=g.node_mask, anchor=g.anchor,
                     edges=g.edges.__class__(i=g.edges.i, j=g.edges.j, kind=g.edges.kind,
                                             measured=type(g.edges.measured)(measured),
                                             sqrt_info=g.edges.sqrt_info, valid=g.edges.valid))
        # Converged tightly: the implicit gradient is as accurate as the optimum.
        solved, _ = optimize(gg, OptimizerConfig(init=init, relative_tolerance=1e-14))
        return (solved.poses.wxyz_xyz_logs[:, 4:7] ** 2).sum()

    m = g.edges.measured.wxyz_xyz_logs
    ga = jax.grad(loss)(m, "odometry")
    gb = jax.grad(loss)(m, "chordal")
    assert float(np.abs(np.asarray(ga)).max()) > 1e-3
    np.testing.assert_allclose(np.asarray(gb), np.asarray(ga), rtol=1e-6, atol=1e-6)


def test_unknown_init_is_refused():
    with pytest.raises(LexisgError, match="config.init"):
        OptimizerConfig(init="random")


@pytest.mark.slow
def test_chordal_start_by_sparse_cholesky_equals_the_dense_one():
    from lexisg_jax.optim.sparse_cholesky import plan_sparse

    g = random_room_graph(40, seed=2, loop_closure_fraction=0.4).graph
    dense = np.asarray(chordal_params(g, "sim3"))
    sparse = np.asarray(chordal_params(g, "sim3", plan_sparse(g, 3)))
    np.testing.assert_allclose(sparse, dense, atol=1e-10)
