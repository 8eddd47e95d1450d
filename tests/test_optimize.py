"""Room pose-graph optimiser (issue 3): GTSAM parity, robustness, masks, batching.

GTSAM 4.3 (pip) is the reference: ``BetweenFactorSimilarity3`` / ``BetweenFactorPose3``
with ``LevenbergMarquardtOptimizer`` from the same initial values (see
``tests/gtsam_reference.py``). Most graphs share one capacity bucket (8 nodes, 16
edges) so that the module compiles few programs.
"""

from __future__ import annotations

import jax
import jax_dataclasses as jdc
import numpy as onp
import pytest
from jax import numpy as jnp

from lexisg_jax import LexisgError
from lexisg_jax.graph import make_room_graph, pad_graph, stack_graphs
from lexisg_jax.optim import OptimizerConfig, cost, optimize
from lexisg_jax.optim import api as optim_api
from lexisg_jax.optim import lean_sim3 as L
from lexisg_jax.optim.levenberg_marquardt import STATUS_NONFINITE, run_lm
from lexisg_jax.random_graphs import perturb_poses, random_room_graph
from lexisg_jax.sim3 import Sim3

from conftest import shared_file

gtsam_reference = pytest.importorskip("gtsam_reference")
pytest.importorskip("gtsam")

CAP = dict(node_capacity=8, edge_capacity=16)
TIGHT = dict(relative_error_tol=1e-14, absolute_error_tol=1e-14, max_iterations=200)
#: Our solver run to full convergence (the default stops like GTSAM, at a relative
#: decrease below 1e-5).
TIGHT_CONFIG = OptimizerConfig(relative_tolerance=1e-10)


def _graph(n=8, seed=0, **kw):
    return random_room_graph(n, seed=seed, **CAP, **kw)


def _rel(a, b):
    return abs(float(a) - float(b)) / abs(float(b))


# --- GTSAM parity -----------------------------------------------------------------


def _exact_gradient(params, graph, config=None):
    """Largest entry of the autodiff gradient of the cost in right increments."""
    from lexisg_jax.optim.levenberg_marquardt import free_nodes
    from lexisg_jax.optim.residuals import graph_cost, retract

    config = config or OptimizerConfig()
    n = params.shape[0]
    grad = jax.grad(lambda d: graph_cost(retract(params, d), graph, config))(jnp.zeros((n, 7)))
    return float(jnp.max(jnp.abs(grad * free_nodes(graph)[:, None])))


@pytest.mark.parametrize("n,seed", [(8, 0), (7, 1), (5, 2)])
def test_same_or_lower_cost_than_gtsam_on_random_room_graphs(n, seed):
    g = _graph(n, seed).graph
    solved, info = optimize(g)
    ref = gtsam_reference.gtsam_solve(g, **TIGHT)
    assert bool(info.converged)
    # Same objective at the same initial values and at GTSAM's solution ...
    assert _rel(info.initial_cost, ref.initial_cost) < 1e-12
    at_ref = cost(jdc.replace(g, poses=Sim3(jnp.asarray(ref.params))))
    assert _rel(at_ref, ref.final_cost) < 1e-10
    # ... and an optimum at least as low as GTSAM's (within 1e-6), close to it.
    # GTSAM 4.3's Similarity3 Logmap Jacobian is approximate, so its LM stops where
    # its model, not the cost, is stationary; it can end slightly higher than us.
    assert float(info.final_cost) <= ref.final_cost * (1 + 1e-6)
    assert _rel(info.final_cost, ref.final_cost) < 1e-3
    assert float(info.final_cost) < 0.5 * float(info.initial_cost)
    # Our solution is a stationary point of the exact cost (autodiff gradient).
    g0 = _exact_gradient(g.poses.wxyz_xyz_logs, g)
    assert _exact_gradient(solved.poses.wxyz_xyz_logs, g) < 1e-3 * g0
    tight, info_tight = optimize(g, TIGHT_CONFIG)
    assert _exact_gradient(tight.poses.wxyz_xyz_logs, g) < 1e-8 * g0
    assert _rel(info.final_cost, info_tight.final_cost) < 1e-6
    # The returned poses carry the reported cost; the anchor did not move.
    assert _rel(cost(solved), info.final_cost) < 1e-12
    onp.testing.assert_array_equal(solved.poses.wxyz_xyz_logs[0], g.poses.wxyz_xyz_logs[0])
    # Close to GTSAM's poses.
    live = onp.asarray(g.node_mask)
    ours = onp.asarray(solved.poses.wxyz_xyz_logs)[live]
    theirs = ref.params[live]
    sign = onp.sign(onp.sum(ours[:, :4] * theirs[:, :4], axis=1, keepdims=True))
    onp.testing.assert_allclose(ours[:, :4] * sign, theirs[:, :4], atol=1e-2)
    onp.testing.assert_allclose(ours[:, 4:], theirs[:, 4:], atol=5e-2)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_converges_from_90_degree_and_3x_scale_perturbations(seed):
    base = _graph(8, seed).graph
    start = perturb_poses(base, seed, max_rotation=onp.pi / 2, max_log_scale=onp.log(3.0))
    # The perturbation really is large.
    q0 = onp.asarray(base.poses.wxyz_xyz_logs[1:8, :4])
    q1 = onp.asarray(start.poses.wxyz_xyz_logs[1:8, :4])
    angles = 2 * onp.arccos(onp.clip(onp.abs(onp.sum(q0 * q1, axis=1)), 0, 1))
    dlogs = onp.abs(onp.asarray(start.poses.wxyz_xyz_logs[1:8, 7] - base.poses.wxyz_xyz_logs[1:8, 7]))
    assert angles.max() > 1.0 and dlogs.max() > 0.5
    optimum = gtsam_reference.gtsam_solve(base, **TIGHT).final_cost
    ref = gtsam_reference.gtsam_solve(start, **TIGHT)
    if _rel(ref.final_cost, optimum) > 1e-6:
        pytest.skip("GTSAM itself does not reach the optimum from this start")
    _, info = optimize(start, TIGHT_CONFIG)
    _, info_base = optimize(base, TIGHT_CONFIG)
    assert bool(info.converged)
    assert float(info.final_cost) <= ref.final_cost * (1 + 1e-6)
    # The same optimum as from the unperturbed start.
    assert _rel(info.final_cost, info_base.final_cost) < 1e-6


def test_cg_solver_matches_cholesky():
    g = _graph(8, 5).graph
    _, dense = optimize(g, OptimizerConfig(linear_solver="cholesky"))
    _, cg = optimize(g, OptimizerConfig(linear_solver="cg"))
    assert bool(cg.converged)
    assert _rel(cg.final_cost, dense.final_cost) < 1e-9


# --- robust losses ------------------------------------------------------------------


def _with_outliers(sample, fraction, seed):
    g = sample.graph
    kind = onp.asarray(g.edges.kind)
    valid = onp.asarray(g.edges.valid)
    lc = onp.nonzero(valid & (kind == 1))[0]
    rng = onp.random.default_rng(seed)
    k = max(1, int(round(fraction * lc.size)))
    bad = rng.choice(lc, size=k, replace=False)
    meas = onp.array(g.edges.measured.wxyz_xyz_logs)
    tang = onp.concatenate(
        [rng.uniform(-6, 6, (k, 3)), rng.normal(size=(k, 3)), rng.uniform(-0.7, 0.7, (k, 1))], 1
    )
    tang[:, 3:6] *= (rng.uniform(1.0, 3.0, (k, 1)) / onp.linalg.norm(tang[:, 3:6], axis=1, keepdims=True))
    meas[bad] = onp.asarray(Sim3.exp(jnp.asarray(tang)).wxyz_xyz_logs)
    edges = jdc.replace(g.edges, measured=Sim3(jnp.asarray(meas)))
    return jdc.replace(g, edges=edges), bad


def _trajectory_error(params, truth, mask):
    p = onp.asarray(params)[mask]
    t = onp.asarray(truth.wxyz_xyz_logs)[mask]
    return float(onp.sqrt(onp.mean(onp.sum((p[:, 4:7] - t[:, 4:7]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def outlier_case():
    sample = random_room_graph(
        40, seed=7, loop_closure_fraction=0.5, node_capacity=64, edge_capacity=64
    )
    mask = onp.asarray(sample.graph.node_mask)
    clean, _ = optimize(sample.graph)
    err_clean = _trajectory_error(clean.poses.wxyz_xyz_logs, sample.ground_truth, mask)
    dirty, bad = _with_outliers(sample, 0.10, seed=1)
    plain, _ = optimize(dirty)
    err_plain = _trajectory_error(plain.poses.wxyz_xyz_logs, sample.ground_truth, mask)
    return sample, mask, dirty, bad, err_clean, err_plain


@pytest.mark.slow  # 40 rooms, two extra compiles (~20 s)
def test_cauchy_loss_rejects_ten_percent_outlier_loop_closures(outlier_case):
    sample, mask, dirty, bad, err_clean, err_plain = outlier_case
    assert bad.size >= 2
    robust, info = optimize(dirty, OptimizerConfig(robust_loss="cauchy", robust_scale=2.0))
    err_robust = _trajectory_error(robust.poses.wxyz_xyz_logs, sample.ground_truth, mask)
    assert bool(info.converged)
    # The outliers do hurt a plain least-squares solve ...
    assert err_plain > 1.5 * err_clean
    # ... and the robust loss keeps the error within 1.5x of the outlier-free solve.
    assert err_robust <= 1.5 * err_clean


@pytest.mark.slow
def test_huber_loss_is_consistent_but_not_enough_for_gross_outliers(outlier_case):
    """Huber's influence is bounded but never vanishes: with gross rotation outliers
    (1-3 rad against a 0.02 rad sigma) its optimum is still far off. We check that
    the solve reaches that optimum: the Huber cost there is below its value at the
    outlier-free solution, so the error is the loss's, not the solver's."""
    sample, mask, dirty, bad, err_clean, err_plain = outlier_case
    config = OptimizerConfig(robust_loss="huber", robust_scale=1.345)
    robust, info = optimize(dirty, config)
    assert bool(info.converged)
    clean, _ = optimize(sample.graph)
    assert float(info.final_cost) < float(cost(jdc.replace(dirty, poses=clean.poses), config))
    # Iterative reweighting converges only linearly on Huber's linear branch: the
    # stop at a relative decrease of 1e-5 leaves a gradient ~3e-3 of the initial one.
    g0 = _exact_gradient(dirty.poses.wxyz_xyz_logs, dirty, config)
    assert _exact_gradient(robust.poses.wxyz_xyz_logs, dirty, config) < 1e-2 * g0


# --- bad input ----------------------------------------------------------------------


def _replace_pose(g, k, params):
    p = onp.array(g.poses.wxyz_xyz_logs)
    p[k] = params
    return jdc.replace(g, poses=Sim3(jnp.asarray(p)))


def test_connectivity_is_checked_once_per_structure_and_again_for_a_new_one(monkeypatch):
    from lexisg_jax.optim import checks

    g = _graph(6, 0).graph
    checks.check_optimizable(g)  # these arrays pass: remembered by identity
    calls = []
    real = checks.connected_components
    monkeypatch.setattr(checks, "connected_components",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    checks.check_optimizable(g)
    checks.check_optimizable(jdc.replace(g, poses=Sim3(g.poses.wxyz_xyz_logs + 0.0)))
    assert calls == []  # same structure arrays: not checked again
    # A new validity array that cuts the walk after its first node is checked, and refused.
    valid = onp.asarray(g.edges.valid) & ~((onp.asarray(g.edges.i) == 0)
                                           | (onp.asarray(g.edges.j) == 0))
    cut = jdc.replace(g, edges=jdc.replace(g.edges, valid=jnp.asarray(valid)))
    with pytest.raises(LexisgError, match="not connected to the anchor"):
        checks.check_optimizable(cut)
    assert calls == [1]


def test_bad_graphs_raise_before_solving():
    g = _graph(6, 0).graph
    ident = onp.eye(7)
    pose = onp.array([[1.0, 0, 0, 0, 0, 0, 0, 0]] * 4)
    pose[:, 4] = onp.arange(4)
    meas = onp.array([[1.0, 0, 0, 0, 1, 0, 0, 0]] * 2)
    two = make_room_graph(Sim3(jnp.asarray(pose)), [0, 2], [1, 3], Sim3(jnp.asarray(meas)), ident)
    with pytest.raises(LexisgError, match="not connected to the anchor"):
        optimize(two)
    none = make_room_graph(Sim3(jnp.asarray(pose[:2])), [], [], Sim3(jnp.zeros((0, 8))), ident)
    with pytest.raises(LexisgError, match="no valid edge"):
        optimize(none)
    with pytest.raises(LexisgError, match=r"poses"):
        optimize(_replace_pose(g, 2, [1.0, 0, 0, 0, onp.nan, 0, 0, 0]))
    meas = onp.array(g.edges.measured.wxyz_xyz_logs)
    meas[1, 5] = onp.inf
    with pytest.raises(LexisgError, match=r"measured"):
        optimize(jdc.replace(g, edges=jdc.replace(g.edges, measured=Sim3(jnp.asarray(meas)))))
    for scale in (0.0, -2.0):  # log of a zero / negative scale: -inf / nan
        bad = Sim3.from_rotation_translation_scale(
            Sim3(g.poses.wxyz_xyz_logs[3]).rotation(), jnp.zeros(3), scale
        )
        with pytest.raises(LexisgError, match=r"poses"):
            optimize(_replace_pose(g, 3, onp.asarray(bad.wxyz_xyz_logs)))
    si = onp.array(g.edges.sqrt_info)
    si[2] = 0.0
    with pytest.raises(LexisgError, match=r"sqrt_info"):
        optimize(jdc.replace(g, edges=jdc.replace(g.edges, sqrt_info=jnp.asarray(si))))
    # A stack is checked graph by graph.
    with pytest.raises(LexisgError):
        optimize(stack_graphs([g, _replace_pose(g, 2, [1.0, 0, 0, 0, onp.nan, 0, 0, 0])]))


def test_validation_is_skipped_under_jit_and_vmap_and_raises_a_field_error_outside():
    g, h = _graph(6, 0).graph, _graph(6, 1).graph
    solved, _ = optimize(g)
    jitted = jax.jit(lambda x: optimize(x)[0].poses.wxyz_xyz_logs)(g)
    onp.testing.assert_allclose(onp.asarray(jitted), onp.asarray(solved.poses.wxyz_xyz_logs),
                                atol=1e-9)
    stacked = stack_graphs([g, h])
    mapped = jax.vmap(lambda x: optimize(x)[1].final_cost)(stacked)
    want = [float(optimize(x)[1].final_cost) for x in (g, h)]
    onp.testing.assert_allclose(onp.asarray(mapped), want, rtol=1e-8)
    # The edge's check itself passes tracers by (there are no values to check) ...
    assert jax.eval_shape(lambda x: optim_api._validate(x) or x.node_mask, g).shape == (8,)
    # ... and names the field and index of bad values outside a transform.
    bad = _replace_pose(g, 2, [1.0, 0, 0, 0, onp.nan, 0, 0, 0])
    with pytest.raises(LexisgError, match=r"poses\[2, 4\]: not finite"):
        optim_api._validate(bad)
    with pytest.raises(LexisgError, match=r"poses\[2, 4\]: not finite"):
        optimize(bad)


def test_unvalidated_nan_reports_status_instead_of_silent_nan():
    g = _replace_pose(_graph(6, 0).graph, 2, [1.0, 0, 0, 0, onp.nan, 0, 0, 0])
    _, info = optimize(g, validate=False)
    assert not bool(info.converged)
    assert int(info.status) == STATUS_NONFINITE
    # The report says so too: no zero cost that looks like a perfect solve.
    assert not onp.isfinite(float(info.final_cost))
    assert not onp.isfinite(float(info.initial_cost))


# --- masks, compiles, batching --------------------------------------------------------


def test_padding_contributes_nothing_and_leaks_no_nan():
    sample = random_room_graph(5, seed=11)
    g = sample.graph
    n, e = g.node_mask.shape[0], g.edges.valid.shape[0]
    assert (n, e) == (8, 8)
    big = pad_graph(g, 8, 16)
    e_live = int(onp.asarray(g.edges.valid).sum())
    # Garbage in every padded slot: NaN poses and measurements, huge weights, edges
    # between live nodes.
    p = onp.array(big.poses.wxyz_xyz_logs)
    p[5:] = onp.nan
    m = onp.array(big.edges.measured.wxyz_xyz_logs)
    m[e_live:] = onp.nan
    ei = onp.array(big.edges.i)
    ej = onp.array(big.edges.j)
    ei[e_live:], ej[e_live:] = 1, 3
    si = onp.array(big.edges.sqrt_info)
    si[e_live:] = 1e6 * onp.eye(7)
    edges = jdc.replace(
        big.edges, measured=Sim3(jnp.asarray(m)), i=jnp.asarray(ei), j=jnp.asarray(ej),
        sqrt_info=jnp.asarray(si),
    )
    garbage = jdc.replace(big, poses=Sim3(jnp.asarray(p)), edges=edges)
    clean, info_clean = optimize(big)
    solved, info = optimize(garbage, validate=False)
    assert bool(info.converged)
    assert int(info.iterations) == int(info_clean.iterations)
    assert _rel(info.final_cost, info_clean.final_cost) < 1e-12
    out = onp.asarray(solved.poses.wxyz_xyz_logs)
    onp.testing.assert_allclose(out[:5], onp.asarray(clean.poses.wxyz_xyz_logs)[:5], atol=1e-12)
    assert onp.isnan(out[5:]).all()  # padded rows come back as given, untouched
    assert onp.isfinite(float(info.final_cost)) and onp.isfinite(float(info.max_gradient))


@pytest.mark.parametrize("n", [8, 40])
def test_first_linearisation_in_the_loop_takes_the_same_steps(n):
    """Single graphs linearise at the start inside the LM loop (one copy of the
    linearisation in the program); batches linearise in ``init``. Same path either way."""
    g = random_room_graph(n, seed=3, rotation_noise=0.2).graph
    cfg = OptimizerConfig()
    plan = optim_api.sparse_plan(g, cfg) if cfg.wants_sparse(n) else None
    assert (plan is not None) == (n == 40)
    run = jax.jit(lambda g, p, v: run_lm(g, cfg, p, v), static_argnums=(2,))
    p_loop, i_loop = run(g, plan, False)
    p_init, i_init = run(g, plan, True)
    assert int(i_loop.iterations) == int(i_init.iterations) >= 2
    assert int(i_loop.accepted_steps) == int(i_init.accepted_steps)
    assert bool(i_loop.converged) and bool(i_init.converged)
    assert _rel(i_loop.initial_cost, i_init.initial_cost) < 1e-12
    assert _rel(i_loop.final_cost, i_init.final_cost) < 1e-10
    onp.testing.assert_allclose(onp.asarray(p_loop), onp.asarray(p_init), atol=1e-9)


def test_one_compile_per_bucket():
    def compiled() -> int:  # programs of every entry point (default and classic emitters)
        return sum(f._cache_size() for f in optim_api._SOLVERS.values())

    before = compiled()
    optimize(_graph(5, 20).graph)
    after_first = compiled()
    assert after_first - before <= 1  # 0 if an earlier test compiled this bucket
    for n, seed in [(6, 21), (8, 22), (4, 23)]:  # other true sizes, same bucket
        optimize(_graph(n, seed).graph)
    assert compiled() == after_first


@pytest.mark.slow  # compiles an 8-slot program with the fusion emitters (~6 s)
def test_tiny_graphs_compile_with_the_fusion_emitters_and_solve_as_the_classic_program():
    """With ``tiny_max_nodes`` covering it, an 8-slot graph compiles with the fusion
    emitters (scatter-adds as single kernels); by default with the classic ones
    (scatter loops). Same arithmetic: equal to rounding."""
    fusion, classic = optim_api._SOLVERS[False, "fusion"], optim_api._SOLVERS[False, "classic"]
    g = _graph(8, 3).graph
    plain, info_plain = optimize(g)
    before = (fusion._cache_size(), classic._cache_size())
    tiny, info_tiny = optimize(g, OptimizerConfig(tiny_max_nodes=16))
    assert (fusion._cache_size(), classic._cache_size()) == (before[0] + 1, before[1])
    assert int(info_tiny.iterations) == int(info_plain.iterations) >= 2
    assert _rel(info_tiny.final_cost, info_plain.final_cost) < 1e-9
    onp.testing.assert_allclose(
        tiny.poses.wxyz_xyz_logs, plain.poses.wxyz_xyz_logs, rtol=1e-9, atol=1e-12
    )
    with pytest.raises(LexisgError, match="tiny_max_nodes"):
        OptimizerConfig(tiny_max_nodes=-1)


def test_vmap_over_graphs_of_different_sizes_equals_per_graph_solves():
    samples = [_graph(n, 30 + n) for n in (4, 6, 8)]
    graphs = [s.graph for s in samples]
    batch, info = optimize(stack_graphs(graphs))
    assert info.final_cost.shape == (3,)
    for k, g in enumerate(graphs):
        one, info_one = optimize(g)
        assert int(info.iterations[k]) == int(info_one.iterations)
        # Trees (4 rooms, 3 edges) solve to cost ~1e-27: rounding, compared absolutely.
        diff = abs(float(info.final_cost[k]) - float(info_one.final_cost))
        assert diff <= 1e-12 * abs(float(info_one.final_cost)) + 1e-20
        onp.testing.assert_allclose(
            batch.poses.wxyz_xyz_logs[k], one.poses.wxyz_xyz_logs, atol=1e-12
        )


# --- SE(3) and float32 ------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["pose3example.txt", pytest.param("pose3example-grid.txt", marks=pytest.mark.slow)]
)
def test_se3_mode_on_g2o_file_matches_gtsam(name):
    from lexisg_jax.io.g2o import read_g2o

    graph, _ = read_g2o(shared_file("gtsam_pose3", name))
    solved, info = optimize(graph, OptimizerConfig(mode="se3"))
    default = gtsam_reference.gtsam_solve(graph, mode="se3")
    assert bool(info.converged)
    assert _rel(info.initial_cost, default.initial_cost) < 1e-9
    # Both with the same stopping rule (relative decrease 1e-5) ...
    assert float(info.final_cost) <= default.final_cost * (1 + 1e-6)
    # ... and both run to full convergence: the same optimum (Pose3's Jacobians in
    # GTSAM are exact, unlike Similarity3's).
    _, tight = optimize(graph, OptimizerConfig(mode="se3", relative_tolerance=1e-10))
    ref = gtsam_reference.gtsam_solve(graph, mode="se3", **TIGHT)
    assert _rel(tight.final_cost, ref.final_cost) < 1e-6
    # Scale stays exactly fixed in SE(3) mode.
    onp.testing.assert_array_equal(solved.poses.wxyz_xyz_logs[:, 7], graph.poses.wxyz_xyz_logs[:, 7])


def test_float32_solves():
    g64 = _graph(8, 40).graph
    g32 = jax.tree.map(lambda x: x.astype(jnp.float32) if x.dtype == jnp.float64 else x, g64)
    solved, info = optimize(g32)
    _, info64 = optimize(g64)
    assert solved.poses.wxyz_xyz_logs.dtype == jnp.float32
    assert info.final_cost.dtype == jnp.float32
    assert onp.isfinite(onp.asarray(solved.poses.wxyz_xyz_logs)).all()
    assert int(info.status) in (0, 2)  # converged, or stopped at float32 resolution
    assert _rel(info.final_cost, info64.final_cost) < 1e-3


# --- the lean Sim(3) arithmetic equals lexisg_jax.sim3.Sim3 -------------------------------


def test_lean_sim3_matches_sim3():
    @jax.jit
    def both(x):
        ref = Sim3.exp(x)
        mine = jax.vmap(lambda d: L.to_params(L.exp_params(d)))(x)
        back = jax.vmap(lambda p: L.log_vector(L.from_params(p)))(ref.wxyz_xyz_logs)
        b = Sim3.exp(x[::-1])
        ab = jax.vmap(
            lambda p, q: L.to_params(L.compose(L.inverse(L.from_params(p)), L.from_params(q)))
        )(ref.wxyz_xyz_logs, b.wxyz_xyz_logs)
        return mine, ref.wxyz_xyz_logs, back, ref.log(), ab, (ref.inverse() @ b).wxyz_xyz_logs

    key = jax.random.PRNGKey(0)
    for scale in (1e-7, 1e-2, 0.5, 2.0):
        x = jax.random.normal(key, (200, 7)) * scale
        x = x.at[:100, 3:6].multiply(0.01)  # small angles with large log-scale
        mine, ref, back, log_ref, ab, ab_ref = both(x)
        onp.testing.assert_allclose(mine, ref, atol=1e-12)
        onp.testing.assert_allclose(back, log_ref, atol=1e-12)
        onp.testing.assert_allclose(ab, ab_ref, atol=1e-12)


@pytest.mark.slow
def test_analytic_jacobians_match_autodiff():
    from lexisg_jax.optim.residuals import edge_residuals, linearize

    g = _graph(8, 50).graph
    p = g.poses.wxyz_xyz_logs
    lin = linearize(p, g, OptimizerConfig())
    e0 = edge_residuals(p, g)
    onp.testing.assert_allclose(lin.e, e0, atol=1e-14)

    def moved(d):
        from lexisg_jax.optim.residuals import retract

        return edge_residuals(retract(p, d), g)

    jac = jax.jacfwd(moved)(jnp.zeros((8, 7)))  # (E, 7, N, 7)
    ei, ej = onp.asarray(g.edges.i), onp.asarray(g.edges.j)
    for k in onp.nonzero(onp.asarray(g.edges.valid))[0]:
        onp.testing.assert_allclose(lin.a[k], jac[k, :, ei[k]], atol=1e-9)
        onp.testing.assert_allclose(lin.b[k], jac[k, :, ej[k]], atol=1e-9)


def test_public_entry_point_and_no_gtsam_in_the_library():
    import sys

    import lexisg_jax
    from lexisg_jax import optim

    assert lexisg_jax.optimize is optim.optimize
    assert lexisg_jax.OptimizerConfig is optim.OptimizerConfig
    assert not hasattr(optim, "gtsam_reference")
    mods = [m for m in sys.modules if m.startswith("lexisg_jax.optim")]
    assert "lexisg_jax.optim.gtsam_reference" not in mods
