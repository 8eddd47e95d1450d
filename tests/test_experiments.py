"""Batched experiments: scenes, one compiled solve+score call, vmapped sweeps, tables."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as onp
import pytest

import lexisg_jax as lx
from lexisg_jax import experiments as ex
from lexisg_jax.errors import LexisgError

ROOT = Path(__file__).resolve().parents[1]
HUBER = lx.OptimizerConfig(robust_loss="huber")


@pytest.fixture(scope="module")
def scenes():
    return ex.make_scenes(64, (4, 6), seed=7, progress=False)


@pytest.fixture(scope="module")
def swept(scenes):
    return ex.sweep(scenes, HUBER, noise_scale=[0.5, 2.0], robust_scale=[1.0, 2.0],
                    hysteresis={"threshold": [0.5, 0.7]})


def test_scenes_rebuild_the_generated_graphs(scenes):
    assert scenes.graph.node_mask.shape == (64, 8) and scenes.num_scenes == 64
    g = jax.jit(ex.build_graphs)(scenes)  # noise scale 1: the measurements as generated
    for a, b in [(g.edges.measured.as_matrix(), scenes.graph.edges.measured.as_matrix()),
                 (g.edges.sqrt_info, scenes.graph.edges.sqrt_info),
                 (g.poses.as_matrix(), scenes.graph.poses.as_matrix())]:
        assert onp.abs(onp.asarray(a) - onp.asarray(b)).max() < 1e-12
    # a real scene's true boundaries are its room changes
    k = 0
    n = int(scenes.num_rooms[k])
    b = onp.asarray(scenes.boundaries[k])
    assert (b >= 0).sum() == n - 1 and onp.all(onp.diff(b[: n - 1]) > 0)


def test_sweep_of_64_scenes_returns_a_table(scenes, swept):
    table = swept.table()
    assert len(table) == 8 * 64
    assert {"noise_scale", "robust_scale", "hysteresis.threshold", "scene", "ate_rmse",
            "final_cost", "iterations", "boundary_recall"} <= set(table.columns)
    assert bool(table["converged"].all())
    assert not table.isna().any().any()
    # more noise, larger error (mean over 64 scenes)
    low = table[table.noise_scale == 0.5].ate_rmse.mean()
    high = table[table.noise_scale == 2.0].ate_rmse.mean()
    assert high > 2 * low
    # the solve improves on the chained initial guess (on average; not in every tiny scene)
    assert table.ate_rmse.mean() < 0.8 * table.ate_initial.mean()
    summary = swept.summary()
    assert len(summary) == 8 and (summary.ate_rmse_worst >= summary.ate_rmse_mean).all()
    # hysteresis replay: boundaries found on the simulated cue scores
    assert table.boundary_recall.mean() > 0.8 and table.boundary_precision.mean() > 0.5
    assert (table.true_changes == table.num_rooms - 1).all()


def test_sweep_point_is_the_config_solve_and_its_ate(scenes, swept):
    """Scale k in the sweep (S / k, scale 1) has the minimiser of robust_scale=k; the
    sweep's ATE is lx.ate of those solved poses."""
    graphs = ex.build_graphs(scenes, ex.Knobs(noise_scale=2.0))
    solved, info = lx.optimize(graphs, lx.OptimizerConfig(robust_loss="huber", robust_scale=2.0))
    point = {p_["noise_scale"]: {} for p_ in swept.settings}
    for i, p_ in enumerate(swept.settings):
        point[p_["noise_scale"]][(p_["robust_scale"], p_["hysteresis.threshold"])] = i
    k = point[2.0][(2.0, 0.5)]
    onp.testing.assert_allclose(swept.scores.final_cost[k], info.final_cost, rtol=1e-6, atol=1e-9)
    for s_ in range(0, 64, 9):
        ref = lx.ate(lx.Sim3(scenes.ground_truth[s_]), lx.Sim3(solved.poses.wxyz_xyz_logs[s_]), "sim3",
                     scenes.graph.node_mask[s_])
        assert abs(float(ref.rmse) - float(swept.scores.ate_rmse[k, s_])) < 1e-6
    # scale 1 differs from scale 2 (the knob acts), the hysteresis axis does not touch the solve
    k1 = point[2.0][(1.0, 0.5)]
    assert onp.abs(onp.asarray(swept.scores.final_cost[k1] - swept.scores.final_cost[k])).max() > 1e-3
    onp.testing.assert_array_equal(swept.scores.final_cost[k], swept.scores.final_cost[point[2.0][(2.0, 0.7)]])


@pytest.mark.slow
def test_fusion_sweep_rejects_outliers():
    scenes = ex.make_scenes(4, (4, 5), seed=1, outlier_fraction=0.3, progress=False)
    result = ex.sweep(scenes, fusion={"outlier_cutoff": [4.93, 1e6], "huber_k": [1e6]})
    mean = onp.asarray(result.scores.ate_rmse).mean(axis=1)
    # with no cutoff and no Huber corner the fusion is a plain mean: outliers pull it away
    assert mean[0] < mean[1]


def test_invalid_sweeps_raise(scenes):
    with pytest.raises(LexisgError, match="robust_loss"):
        ex.sweep(scenes, robust_scale=[1.0, 2.0])
    graph, _ = lx.read_g2o(ROOT / "examples" / "data" / "rooms.g2o")
    files = ex.scenes_from_graphs([graph])
    with pytest.raises(LexisgError, match="noise_scale"):
        ex.sweep(files, noise_scale=[2.0])
    with pytest.raises(LexisgError, match="fusion"):
        ex.sweep(files, fusion={"nonsense": [1.0]})


def test_file_scenes_solve():
    path = ROOT / "examples" / "data" / "rooms.g2o"
    files = ex.scenes_from_g2o([path, path], [path, None])
    scores = ex.solve_and_score(files, lx.OptimizerConfig(mode="se3"))
    assert bool(scores.converged.all())
    assert bool(scores.ate_valid[0]) and not bool(scores.ate_valid[1])
    assert float(scores.final_cost[0]) < 0.5 * float(scores.initial_cost[0])  # 58.3 -> 10.2
    table = ex.scores_table(scores, files.seeds)
    assert len(table) == 2 and "boundary_recall" not in table.columns  # no hysteresis run
