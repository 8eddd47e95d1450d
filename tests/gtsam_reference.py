"""GTSAM 4.3 reference solves of room pose graphs (tests and benchmarks only).

``gtsam`` is imported lazily: the library itself never needs it. Conversion:
our Sim(3) matrix ``[[s R, t], [0, 1]]`` is GTSAM's ``Similarity3(R, t / s, s)``
(GTSAM's matrix ``[[R, t'], [0, 1/s]]``), and GTSAM's tangent ``[w, u, lambda]``
is ours ``(u, w, sigma)`` reordered, so an information matrix ``S^T S`` in our order
becomes ``P (S^T S) P^T`` in GTSAM's, with ``P`` the permutation below.

Gauge: GTSAM gets a ``PriorFactor`` on the anchor at its initial value with
standard deviation ``anchor_sigma`` (default 1e-8, i.e. practically fixed, like
our solver, which holds the anchor exactly fixed). Reported costs exclude that
prior (:func:`between_cost`), so they compare directly with ours.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as onp

from lexisg_jax.graph import RoomPoseGraph

__all__ = ["GtsamResult", "gtsam_solve", "to_gtsam"]

#: Our tangent (u, w, sigma) -> GTSAM's (w, u, lambda): gtsam_vec = ours[_PERM].
_PERM_SIM3 = onp.array([3, 4, 5, 0, 1, 2, 6])
_PERM_SE3 = onp.array([3, 4, 5, 0, 1, 2])


@dataclass
class GtsamResult:
    """Outcome of one GTSAM solve."""

    params: onp.ndarray
    """``(N, 8)`` solved poses in our parameters (padded rows copied from the input)."""
    initial_cost: float
    final_cost: float
    """Cost of the between factors only (prior excluded), GTSAM's ``0.5 |S r|^2``."""
    iterations: int
    seconds: float
    """Wall time of ``optimize()`` alone (graph building excluded)."""


def _quat_to_rot3(gtsam, wxyz):
    return gtsam.Rot3.Quaternion(*[float(x) for x in wxyz])


def _to_value(gtsam, p, mode):
    rot = _quat_to_rot3(gtsam, p[:4])
    s = float(onp.exp(p[7]))
    if mode == "se3":
        return gtsam.Pose3(rot, onp.asarray(p[4:7], dtype=float))
    return gtsam.Similarity3(rot, onp.asarray(p[4:7], dtype=float) / s, s)


def _from_value(v, mode):
    if mode == "se3":
        q = v.rotation().toQuaternion()
        return onp.array([q.w(), q.x(), q.y(), q.z(), *v.translation(), 0.0])
    m = onp.asarray(v.matrix())
    m = m / m[3, 3]
    sr = m[:3, :3]
    s = onp.cbrt(onp.linalg.det(sr))
    import gtsam

    q = gtsam.Rot3(sr / s).toQuaternion()
    return onp.array([q.w(), q.x(), q.y(), q.z(), *m[:3, 3], onp.log(s)])


def to_gtsam(graph: RoomPoseGraph, mode: str = "sim3", anchor_sigma: float = 1e-8):
    """Build ``(graph_without_prior, prior_factor, initial_values, node_ids)``."""
    import gtsam

    poses = onp.asarray(graph.poses.wxyz_xyz_logs, dtype=float)
    mask = onp.asarray(graph.node_mask)
    e = graph.edges
    valid = onp.asarray(e.valid)
    ei, ej = onp.asarray(e.i)[valid], onp.asarray(e.j)[valid]
    meas = onp.asarray(e.measured.wxyz_xyz_logs, dtype=float)[valid]
    sq = onp.asarray(e.sqrt_info, dtype=float)[valid]
    perm = _PERM_SE3 if mode == "se3" else _PERM_SIM3
    fg = gtsam.NonlinearFactorGraph()
    for k in range(len(ei)):
        s6 = sq[k][:6, :6] if mode == "se3" else sq[k]
        info = s6.T @ s6
        info_g = info[onp.ix_(perm, perm)]
        model = gtsam.noiseModel.Gaussian.Information(info_g)
        z = _to_value(gtsam, meas[k], mode)
        if mode == "se3":
            fg.add(gtsam.BetweenFactorPose3(int(ei[k]), int(ej[k]), z, model))
        else:
            fg.add(gtsam.BetweenFactorSimilarity3(int(ei[k]), int(ej[k]), z, model))
    values = gtsam.Values()
    nodes = onp.nonzero(mask)[0]
    for n in nodes:
        if mode == "se3":
            values.insert(int(n), _to_value(gtsam, poses[n], mode))
        else:
            values.insert(int(n), _to_value(gtsam, poses[n], mode))
    a = int(graph.anchor)
    dim = 6 if mode == "se3" else 7
    prior_model = gtsam.noiseModel.Isotropic.Sigma(dim, anchor_sigma)
    if mode == "se3":
        prior = gtsam.PriorFactorPose3(a, _to_value(gtsam, poses[a], mode), prior_model)
    else:
        prior = gtsam.PriorFactorSimilarity3(
            a, _to_value(gtsam, poses[a], mode), prior_model
        )
    return fg, prior, values, nodes


def gtsam_solve(
    graph: RoomPoseGraph,
    mode: str = "sim3",
    max_iterations: int = 100,
    relative_error_tol: float = 1e-5,
    absolute_error_tol: float = 1e-5,
    anchor_sigma: float = 1e-8,
) -> GtsamResult:
    """Solve with GTSAM's ``LevenbergMarquardtOptimizer`` (default parameters)."""
    import gtsam

    fg, prior, values, nodes = to_gtsam(graph, mode, anchor_sigma)
    full = gtsam.NonlinearFactorGraph(fg)
    full.add(prior)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_error_tol)
    params.setAbsoluteErrorTol(absolute_error_tol)
    opt = gtsam.LevenbergMarquardtOptimizer(full, values, params)
    t0 = time.perf_counter()
    result = opt.optimize()
    seconds = time.perf_counter() - t0
    out = onp.array(onp.asarray(graph.poses.wxyz_xyz_logs, dtype=float))
    for n in nodes:
        out[n] = _from_value(result.atPose3(int(n)) if mode == "se3"
                             else result.atSimilarity3(int(n)), mode)
    return GtsamResult(
        params=out,
        initial_cost=float(fg.error(values)),
        final_cost=float(fg.error(result)),
        iterations=int(opt.iterations()),
        seconds=seconds,
    )
