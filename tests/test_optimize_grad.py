"""Implicit gradients of the room pose-graph optimiser against central finite differences.

A scalar ``f`` of the solved poses is differentiated with respect to the edge
measurements, the square-root information and the initial poses. Measurements and
poses are moved along tangent directions ``X exp(t v)`` (the group's own
coordinates; off-manifold parameter directions have no meaning), the square-root
information along a raw direction. float64, relative agreement 1e-6.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax_dataclasses as jdc
import numpy as onp
import pytest
from jax import numpy as jnp

from lexisg_jax.graph import stack_graphs
from lexisg_jax.optim import OptimizerConfig, batch_plan, optimize, sparse_plan
from lexisg_jax.random_graphs import random_room_graph
from lexisg_jax.sim3 import Sim3

CONFIG = OptimizerConfig(relative_tolerance=1e-15, absolute_tolerance=0.0, gradient_tolerance=1e-13)
H = 1e-5


def _graph(n, seed):
    return random_room_graph(n, seed=seed, node_capacity=8, edge_capacity=8).graph


def _objective(graph, weights):
    solved, _ = optimize(graph, CONFIG, validate=False)
    live = graph.node_mask[..., None]
    return jnp.sum(jnp.where(live, weights * solved.poses.wxyz_xyz_logs, 0.0))


_grad = eqx.filter_jit(eqx.filter_grad(_objective))
_value = eqx.filter_jit(_objective)


def _with(graph, measured=None, sqrt_info=None, poses=None):
    edges = graph.edges
    if measured is not None:
        edges = jdc.replace(edges, measured=Sim3(measured))
    if sqrt_info is not None:
        edges = jdc.replace(edges, sqrt_info=sqrt_info)
    g = jdc.replace(graph, edges=edges)
    if poses is not None:
        g = jdc.replace(g, poses=Sim3(poses))
    return g


def _along(params, tangent, t):
    return (Sim3(params) @ Sim3.exp(t * tangent)).wxyz_xyz_logs


def _central(fun, h=H):
    return (float(fun(h)) - float(fun(-h))) / (2 * h)


def _check(analytic, numeric, rel=1e-6):
    assert abs(numeric) > 1e-3  # the direction matters
    assert abs(analytic - numeric) <= rel * abs(numeric), (analytic, numeric)


@pytest.fixture(scope="module")
def setup():
    g = _graph(6, 3)
    rng = onp.random.default_rng(0)
    weights = jnp.asarray(rng.normal(size=(8, 8)))
    f = lambda graph: _value(graph, weights)  # noqa: E731
    grad = _grad(g, weights)
    return g, f, grad, rng


def test_gradient_wrt_measurements_matches_finite_differences(setup):
    g, f, grad, rng = setup
    valid = onp.asarray(g.edges.valid)[:, None]
    v = jnp.asarray(rng.normal(size=(8, 7)) * valid)
    m0 = g.edges.measured.wxyz_xyz_logs
    tangent_params = jax.jvp(lambda t: _along(m0, v, t), (0.0,), (1.0,))[1]
    analytic = float(jnp.sum(grad.edges.measured.wxyz_xyz_logs * tangent_params))
    numeric = _central(lambda t: f(_with(g, measured=_along(m0, v, t))))
    _check(analytic, numeric)


def test_gradient_wrt_sqrt_info_matches_finite_differences(setup):
    g, f, grad, rng = setup
    valid = onp.asarray(g.edges.valid)[:, None, None]
    v = jnp.asarray(onp.triu(rng.normal(size=(8, 7, 7))) * valid)
    s0 = g.edges.sqrt_info
    analytic = float(jnp.sum(grad.edges.sqrt_info * v))
    numeric = _central(lambda t: f(_with(g, sqrt_info=s0 + t * v)), h=1e-4)
    _check(analytic, numeric)


def test_gradient_wrt_initial_poses_matches_finite_differences(setup):
    g, f, grad, rng = setup
    p0 = g.poses.wxyz_xyz_logs
    # The anchor's input pose fixes the gauge: the whole solution moves with it.
    v = jnp.zeros((8, 7)).at[0].set(jnp.asarray(rng.normal(size=7)))
    tangent_params = jax.jvp(lambda t: _along(p0, v, t), (0.0,), (1.0,))[1]
    analytic = float(jnp.sum(grad.poses.wxyz_xyz_logs * tangent_params))
    numeric = _central(lambda t: f(_with(g, poses=_along(p0, v, t))))
    _check(analytic, numeric)
    # The other input poses are only the starting point: the optimum does not move.
    v = jnp.zeros((8, 7)).at[2:5].set(jnp.asarray(rng.normal(size=(3, 7))))
    tangent_params = jax.jvp(lambda t: _along(p0, v, t), (0.0,), (1.0,))[1]
    analytic = float(jnp.sum(grad.poses.wxyz_xyz_logs * tangent_params))
    numeric = _central(lambda t: f(_with(g, poses=_along(p0, v, t))), h=1e-3)
    assert analytic == 0.0
    assert abs(numeric) < 1e-6


@pytest.mark.slow  # compiles the batched backward pass (~25 s)
def test_vmapped_gradients_equal_per_graph_gradients():
    graphs = [_graph(n, 60 + n) for n in (4, 6)]
    rng = onp.random.default_rng(1)
    weights = jnp.asarray(rng.normal(size=(8, 8)))
    g_batch = _grad(stack_graphs(graphs), weights)
    for k, g in enumerate(graphs):
        _assert_same_gradients(g_batch, k, _grad(g, weights), rtol=1e-9, atol=1e-12)


def _assert_same_gradients(g_batch, k, one, rtol, atol):
    """Graph ``k``'s gradients in the batched result equal ``one`` (nonzero ones)."""
    for a, b in [
        (g_batch.edges.measured.wxyz_xyz_logs[k], one.edges.measured.wxyz_xyz_logs),
        (g_batch.edges.sqrt_info[k], one.edges.sqrt_info),
        (g_batch.poses.wxyz_xyz_logs[k], one.poses.wxyz_xyz_logs),
    ]:
        assert onp.abs(onp.asarray(b)).max() > 0
        onp.testing.assert_allclose(a, b, rtol=rtol, atol=atol)


@pytest.mark.slow  # compiles the batched sparse backward pass (~30 s)
def test_vmapped_gradients_with_a_batch_plan_equal_per_graph_gradients():
    """A stack solved as one block-diagonal sparse system (``batch_plan``): the
    implicit gradients equal each graph's own, solved alone with its own plan."""
    graphs = [_graph(n, 60 + n) for n in (4, 6)]
    stacked = stack_graphs(graphs)
    cfg = OptimizerConfig(dense_max_dof=0, batch_dense_max_dof=0)  # sparse at 8 slots
    plan = batch_plan(stacked, cfg)
    weights = jnp.asarray(onp.random.default_rng(1).normal(size=(8, 8)))

    def objective(graph, weights, plan):
        solved, _ = optimize(graph, cfg, validate=False, plan=plan)
        live = graph.node_mask[..., None]
        return jnp.sum(jnp.where(live, weights * solved.poses.wxyz_xyz_logs, 0.0))

    grad = eqx.filter_jit(eqx.filter_grad(objective))
    g_batch = grad(stacked, weights, plan)
    for k, g in enumerate(graphs):
        _assert_same_gradients(g_batch, k, grad(g, weights, sparse_plan(g, cfg)),
                               rtol=1e-8, atol=1e-11)


def test_gradients_ignore_garbage_in_padded_slots(setup):
    g, f, grad, rng = setup
    e_live = int(onp.asarray(g.edges.valid).sum())
    p = onp.array(g.poses.wxyz_xyz_logs)
    p[6:] = onp.nan
    m = onp.array(g.edges.measured.wxyz_xyz_logs)
    m[e_live:] = onp.nan
    bad = _with(g, measured=jnp.asarray(m), poses=jnp.asarray(p))
    grad_bad = _grad(bad, jnp.ones((8, 8)))
    grad_ok = _grad(g, jnp.ones((8, 8)))
    live_e = onp.asarray(g.edges.valid)
    onp.testing.assert_allclose(
        grad_bad.edges.measured.wxyz_xyz_logs[live_e], grad_ok.edges.measured.wxyz_xyz_logs[live_e],
        rtol=1e-9, atol=1e-12,
    )
    onp.testing.assert_allclose(grad_bad.poses.wxyz_xyz_logs[:6], grad_ok.poses.wxyz_xyz_logs[:6], rtol=1e-9, atol=1e-12)
    assert onp.isfinite(onp.asarray(grad_bad.edges.sqrt_info)).all()


@pytest.mark.slow  # compiles the CG backward pass (~20 s)
def test_cg_backward_pass_matches_dense(setup):
    g, f, grad, rng = setup
    weights = jnp.asarray(rng.normal(size=(8, 8)))
    cg = OptimizerConfig(
        linear_solver="cg", relative_tolerance=1e-15, absolute_tolerance=0.0,
        gradient_tolerance=1e-13, cg_tolerance=1e-13,
    )

    def objective(graph, config):
        solved, _ = optimize(graph, config, validate=False)
        live = graph.node_mask[..., None]
        return jnp.sum(jnp.where(live, weights * solved.poses.wxyz_xyz_logs, 0.0))

    g_dense = eqx.filter_grad(lambda gg: objective(gg, CONFIG))(g)
    g_cg = eqx.filter_grad(lambda gg: objective(gg, cg))(g)
    for a, b in [
        (g_cg.edges.measured.wxyz_xyz_logs, g_dense.edges.measured.wxyz_xyz_logs),
        (g_cg.edges.sqrt_info, g_dense.edges.sqrt_info),
        (g_cg.poses.wxyz_xyz_logs, g_dense.poses.wxyz_xyz_logs),
    ]:
        onp.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
