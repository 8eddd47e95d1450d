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


def _rotation_only_cost_and_gradient(graph, params):
    """SE-Sync-weighted ``sum kappa |Log(R~^T R_i^T R_j)|^2`` in numpy (scipy's rotation
    log) and its gradient in right increments by central differences."""
    from scipy.spatial.transform import Rotation

    from lexisg_jax.optim.initialisation import isotropic_weights

    valid = np.asarray(graph.edges.valid)
    ei, ej = np.asarray(graph.edges.i)[valid], np.asarray(graph.edges.j)[valid]
    kappa = np.asarray(isotropic_weights(graph.edges.sqrt_info)[1])[valid]
    wxyz = np.asarray(graph.edges.measured.wxyz_xyz_logs)[valid, :4]
    rz = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_matrix()
    rot = Rotation.from_quat(np.asarray(params)[:, [1, 2, 3, 0]]).as_matrix()

    def cost(r):
        err = np.swapaxes(rz, 1, 2) @ np.swapaxes(r[ei], 1, 2) @ r[ej]
        return float(np.sum(kappa * np.sum(Rotation.from_matrix(err).as_rotvec() ** 2, 1)))

    free = np.asarray(graph.node_mask) & (np.arange(rot.shape[0]) != int(graph.anchor))
    grad = np.zeros((rot.shape[0], 3))
    h = 1e-6
    for n in np.flatnonzero(free):
        for a in range(3):
            d = np.zeros(3)
            d[a] = h
            up, down = rot.copy(), rot.copy()
            up[n] = rot[n] @ Rotation.from_rotvec(d).as_matrix()
            down[n] = rot[n] @ Rotation.from_rotvec(-d).as_matrix()
            grad[n, a] = (cost(up) - cost(down)) / (2 * h)
    return cost(rot), np.abs(grad).max()


def test_rotation_steps_after_the_chordal_rotations_descend_to_the_rotation_only_optimum(graphs):
    # The relaxation's rotations are off the rotation-only optimum; each Gauss-Newton
    # step lowers that cost, and the steps approach its stationary point (linearly: the
    # residuals are noise-sized, not small; a wrong Jacobian would stall with a gradient
    # left).
    g, _ = graphs
    costs, grads = zip(*[_rotation_only_cost_and_gradient(g, chordal_params(g, "se3", None, k))
                         for k in (0, 1, 6)])
    assert costs[1] < costs[0] and costs[2] <= costs[1] * (1 + 1e-12)
    assert grads[1] < 0.2 * grads[0] and grads[2] < 1e-3 * grads[0]
    plain = np.asarray(chordal_params(g, "sim3", None, 0))
    refined = np.asarray(chordal_params(g, "sim3", None, 1))
    assert np.abs(refined[:, :4] - plain[:, :4]).max() > 1e-6
    np.testing.assert_allclose(refined[:, 7], plain[:, 7], atol=1e-12)  # log-scales: unchanged


def test_chordal_start_damps_its_first_steps_with_its_own_lambda():
    assert OptimizerConfig(init="chordal").initial_lambda() == 1e-3
    assert OptimizerConfig(init="chordal", chordal_lambda_initial=None,
                           lambda_initial=2e-4).initial_lambda() == 2e-4
    assert OptimizerConfig(init="odometry").initial_lambda() == 1e-5
    with pytest.raises(LexisgError, match="config.chordal_rotation_steps"):
        OptimizerConfig(chordal_rotation_steps=-1)
