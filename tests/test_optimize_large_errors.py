"""Starts far from the optimum: public graphs that GTSAM's default LM solves in a few
steps must be solved by ours in at most GTSAM's iteration count plus 2, to GTSAM's cost."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import shared_file
from lexisg_jax.io.g2o import read_g2o
from lexisg_jax.optim import OptimizerConfig, cost, optimize


def _gtsam_lm(gtsam, path: Path, anchor_id: int, initial=None):
    """GTSAM's default LM with the anchor held exactly (our gauge); (cost, iterations)."""
    factors, values = gtsam.readG2o(str(path), True)
    values = values if initial is None else initial
    factors.add(gtsam.NonlinearEqualityPose3(anchor_id, values.atPose3(anchor_id)))
    opt = gtsam.LevenbergMarquardtOptimizer(factors, values, gtsam.LevenbergMarquardtParams())
    result = opt.optimize()
    return factors.error(result), opt.iterations()


@pytest.mark.slow  # 2,500 poses, 9,799 edges: one sparse compile and 5 steps (~1 min)
def test_slambook_sphere_reaches_gtsams_cost_in_gtsams_iterations():
    gtsam = pytest.importorskip("gtsam")
    path = shared_file("slambook2", "ch10", "sphere.g2o")
    graph, ids = read_g2o(path)
    want, iters = _gtsam_lm(gtsam, path, int(ids[int(graph.anchor)]))
    solved, info = jax.block_until_ready(optimize(graph, OptimizerConfig(mode="se3")))
    assert float(info.initial_cost) == pytest.approx(4.78072e9, rel=1e-5)
    assert bool(info.converged)
    assert int(info.iterations) <= iters + 2 <= 7
    assert float(info.final_cost) == pytest.approx(want, rel=1e-6)
    assert float(cost(solved, OptimizerConfig(mode="se3"))) == pytest.approx(63789.08, rel=1e-6)


@pytest.mark.slow  # 2,500 poses from GTSAM's wheel, composed start
def test_gtsams_own_sphere2500_txt_solves_to_gtsams_cost():
    gtsam = pytest.importorskip("gtsam")
    path = Path(gtsam.findExampleDataFile("sphere2500.txt"))
    graph, ids = read_g2o(path)
    initial = gtsam.Values()
    mats = np.asarray(graph.poses.as_matrix())
    for slot, vid in enumerate(ids):
        initial.insert(int(vid), gtsam.Pose3(mats[slot]))
    want, iters = _gtsam_lm(gtsam, path, int(ids[int(graph.anchor)]), initial)
    _, info = jax.block_until_ready(optimize(graph, OptimizerConfig(mode="se3")))
    assert bool(info.converged)
    # GTSAM counts outer iterations (one accepted step each, after any rejected tries);
    # ours counts every linear solve, so the accepted steps are the comparable count.
    assert int(info.accepted_steps) <= iters + 2
    assert float(info.final_cost) == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("parts, seed", [
    (("se_sync_3d", "tinyGrid3D.g2o"), 6),
    # 25 poses: the sparse program's compile (~50 s on the shared VM)
    pytest.param(("gtsam_pose3", "pose3example-grid.txt"), 7, marks=pytest.mark.slow)])
def test_rotated_starts_reach_gtsams_cost_in_gtsams_iterations(parts, seed):
    """Every non-anchor pose rotated by up to pi/2 and moved by N(0, 2^2) m (the starts of
    ``benchmarks/pose_graph.py``): the same cost as GTSAM's LM from there, as many steps."""
    pytest.importorskip("gtsam")
    from gtsam_reference import gtsam_solve
    from lexisg_jax.random_graphs import perturb_poses

    graph, _ = read_g2o(shared_file(*parts))
    start = perturb_poses(graph, seed=seed, max_rotation=np.pi / 2, max_log_scale=0.0,
                          translation_sigma=2.0)
    ref = gtsam_solve(start, "se3")
    assert ref.initial_cost > 500 * ref.final_cost  # a large initial error
    _, info = optimize(start, OptimizerConfig(mode="se3"))
    assert bool(info.converged)
    assert int(info.accepted_steps) <= ref.iterations + 2
    assert float(info.final_cost) == pytest.approx(ref.final_cost, rel=1e-6)
