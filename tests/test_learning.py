"""Edge-kind information weights learned with optax through the implicit solve."""

from __future__ import annotations

import jax
import numpy as onp
import pytest

import lexisg_jax as lx
from lexisg_jax import experiments as ex
from lexisg_jax.experiments.learning import _loss_and_grad, learn_edge_weights, scene_ate, weighted

TIGHT = lx.OptimizerConfig(relative_tolerance=1e-14, absolute_tolerance=0.0, gradient_tolerance=1e-13)


def test_weights_scale_sqrt_info_rows_by_kind():
    scenes = ex.make_scenes(1, 5, seed=2, progress=False)
    g = jax.tree.map(lambda x: x[0], scenes.graph)
    w = onp.zeros((3, 3))
    w[1, 2] = onp.log(3.0)  # loop closures' log-scale row x3
    out = weighted(g, w)
    kind = onp.asarray(g.edges.kind)
    ratio = onp.asarray(out.edges.sqrt_info)[:, 6, 6] / onp.asarray(g.edges.sqrt_info)[:, 6, 6]
    onp.testing.assert_allclose(ratio, onp.where(kind == 1, 3.0, 1.0), rtol=1e-12)
    onp.testing.assert_array_equal(out.edges.sqrt_info[:, :6], g.edges.sqrt_info[:, :6])


@pytest.fixture(scope="module")
def train():
    """Loop closures 4x noisier than their nominal information says (SIMULATED)."""
    return ex.make_scenes(4, (5, 7), seed=0, loop_closure_noise=4.0, loop_closure_fraction=0.5,
                          progress=False)


def test_gradient_matches_central_differences(train):
    graphs = ex.build_graphs(train)
    w0 = onp.array([[0.3, -0.2, 0.1], [-0.5, 0.2, 0.0], [0.0, 0.0, 0.0]])
    value_and_grad = lambda w: _loss_and_grad(w, graphs, train.ground_truth, TIGHT)  # noqa: E731
    grad = onp.asarray(value_and_grad(w0)[1])
    h = 1e-5
    fd = onp.zeros_like(w0)
    for k in range(2):  # transition and loop-closure rows (no odometry edges here)
        for a in range(3):
            e = onp.zeros_like(w0)
            e[k, a] = h
            fd[k, a] = (float(value_and_grad(w0 + e)[0]) - float(value_and_grad(w0 - e)[0])) / (2 * h)
    assert onp.abs(grad[:2]).max() > 1e-3  # the check is not vacuous
    onp.testing.assert_allclose(grad[:2], fd[:2], rtol=2e-4, atol=1e-7)
    assert onp.all(grad[2] == 0.0)  # no odometry edges: no gradient


@pytest.mark.slow
def test_learned_weights_lower_held_out_ate(train):
    test = ex.make_scenes(8, (5, 7), seed=500, loop_closure_noise=4.0, loop_closure_fraction=0.5,
                          progress=False)
    res = learn_edge_weights(train, TIGHT, steps=10, learning_rate=0.1)
    assert res.loss_history[-1] < 0.95 * res.loss_history[0]
    default, learned = scene_ate(test, config=TIGHT), scene_ate(test, res.log_weights, TIGHT)
    assert learned.mean() < default.mean()
    w = res.log_weights
    # loop closures end up trusted less than transitions, relative to the defaults
    assert w[1, 0] - w[0, 0] < 0
