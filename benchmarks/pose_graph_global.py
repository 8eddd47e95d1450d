"""Hard SE(3) pose graphs: local solvers from odometry against the chordal start, with
SE-Sync's optimality certificate on every answer.

Run from the repository root:

    .venv/bin/python benchmarks/pose_graph_global.py            # everything
    .venv/bin/python benchmarks/pose_graph_global.py --quick    # small graphs only (minutes)

Graphs (seeds fixed; every graph is rebuilt identically by this script):

* *hard, file structure*: the poses and edges of a public g2o file (``smallGrid3D``;
  ``sphere2500`` in the full run) taken as ground truth, new measurements
  ``Z = T_i^-1 T_j Exp(dt, dw)`` with ``dt ~ N(0, 0.05^2 I)`` m and rotation noise
  ``dw ~ N(0, sigma^2 I)``, information ``diag(1/0.05^2 I, 1/sigma^2 I)``, start composed
  along the odometry chain ``(k-1, k)`` (what a file's vertices are). ``sigma`` is
  raised over ``0.05, 0.1, 0.2, 0.3, 0.4`` rad until GTSAM from that start is no
  longer certified (seed 18 for every file and sigma);
* *hard, rooms*: :func:`lexisg_jax.random_room_graph` walks (SE(3): no scale) with
  rotation noise 0.2 and 0.35 rad per axis, seeds 0, 1, 2;
* *easy*: the public files themselves, start from their vertices.

Per graph, side by side in one process: GTSAM LM (default parameters, anchor held by
a prior of sigma 1e-8) from the start; GTSAM LM from ``InitializePose3`` (its time
includes the initialisation); ours from the start (``init="odometry"``); ours with
``init="chordal"``. For each: the final cost (GTSAM's convention, one cost function for
all), SE-Sync's objective ``f`` and its certificate (:func:`lexisg_jax.certify` on the
answer), LM iterations (ours: linear solves) and the time to the answer (ours warm,
median of the repeats, blocked until ready; compile reported apart). GTSAM and XLA
are pinned to one core (``_pinned``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import _pinned  # (first: pins the process before jax is imported)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxlie  # noqa: E402
import numpy as onp  # noqa: E402
from jax import numpy as jnp  # noqa: E402

from gtsam_reference import gtsam_solve, to_gtsam, _from_value  # noqa: E402
from pose_graph import print_report  # noqa: E402
from lexisg_jax.optim import OptimizerConfig, certify, cost, optimize  # noqa: E402
from lexisg_jax.optim.initialisation import spanning_tree_params  # noqa: E402
from lexisg_jax.random_graphs import random_room_graph  # noqa: E402
from lexisg_jax.sim3 import Sim3  # noqa: E402

#: the public files laid beside the repository (``LEXISG_SHARED_DATA`` points elsewhere)
DATA = Path(os.environ.get("LEXISG_SHARED_DATA",
                           Path(__file__).resolve().parents[1].parent / "shared" / "data"))
SIGMAS = (0.05, 0.1, 0.2, 0.3, 0.4)
TRANSLATION_SIGMA = 0.05
ROOM_ROTATION_NOISES = (0.2, 0.35)
SEED = 18
SE3 = OptimizerConfig(mode="se3")
CHORDAL = OptimizerConfig(mode="se3", init="chordal")


def _odometry_start(graph):
    """Poses composed along the edges ``(k-1, k)``; a breadth-first tree where the
    chain is broken (parameters ``(N, 8)``)."""
    tree = onp.asarray(spanning_tree_params(graph, "se3"))
    ei, ej = onp.asarray(graph.edges.i), onp.asarray(graph.edges.j)
    valid = onp.asarray(graph.edges.valid)
    n = int(onp.asarray(graph.node_mask).sum())
    step = {}
    for k in onp.flatnonzero(valid & (ej == ei + 1)):
        step.setdefault(int(ej[k]), k)
    if len(step) < n - 1:
        return tree
    meas = Sim3(graph.edges.measured.wxyz_xyz_logs)
    mats = onp.asarray(meas.as_matrix())
    out = onp.asarray(graph.poses.wxyz_xyz_logs).copy()
    cur = onp.asarray(Sim3(jnp.asarray(out[0])).as_matrix())
    for k in range(1, n):
        cur = cur @ mats[step[k]]
        q = onp.asarray(jaxlie.SO3.from_matrix(jnp.asarray(cur[:3, :3])).wxyz)
        out[k] = onp.concatenate([q, cur[:3, 3], [0.0]])
    return out


def noisy_structure(graph, sigma: float, seed: int):
    """``graph``'s poses as truth, new noisy measurements, the odometry start."""
    rng = onp.random.default_rng(seed)
    p = graph.poses.wxyz_xyz_logs
    rel = Sim3(p[graph.edges.i]).inverse() @ Sim3(p[graph.edges.j])
    e = graph.edges.i.shape[0]
    noise = onp.concatenate([rng.normal(0, TRANSLATION_SIGMA, (e, 3)), rng.normal(0, sigma, (e, 3))], 1)
    z = jaxlie.SE3.from_matrix(jnp.asarray(rel.as_matrix())) @ jaxlie.SE3.exp(jnp.asarray(noise))
    meas = onp.concatenate([onp.asarray(z.rotation().wxyz), onp.asarray(z.translation()),
                            onp.zeros((e, 1))], 1)
    meas = onp.where(onp.asarray(graph.edges.valid)[:, None], meas, onp.asarray(
        graph.edges.measured.wxyz_xyz_logs))
    sq = onp.diag([1 / TRANSLATION_SIGMA] * 3 + [1 / sigma] * 3 + [1.0])
    edges = dataclasses.replace(graph.edges, measured=Sim3(jnp.asarray(meas)),
                                sqrt_info=jnp.broadcast_to(jnp.asarray(sq), (e, 7, 7)))
    g = dataclasses.replace(graph, edges=edges)
    return dataclasses.replace(g, poses=Sim3(jnp.asarray(_odometry_start(g))))


def room_graph(n: int, seed: int, noise: float):
    """A random room walk as an SE(3) graph (no scales; the scale row's weight 1)."""
    g = random_room_graph(n, seed=seed, rotation_noise=noise, log_scale_noise=1.0,
                          room_log_scale_range=0.0, loop_closure_fraction=0.5).graph
    meas = g.edges.measured.wxyz_xyz_logs.at[:, 7].set(0.0)
    edges = dataclasses.replace(g.edges, measured=Sim3(meas),
                                sqrt_info=g.edges.sqrt_info.at[:, 6, 6].set(1.0))
    g = dataclasses.replace(g, edges=edges)
    return dataclasses.replace(g, poses=Sim3(jnp.asarray(_odometry_start(g))))


def _gtsam_initialize_pose3(graph):
    import gtsam

    fg, prior, values, nodes = to_gtsam(graph, "se3")
    full = gtsam.NonlinearFactorGraph(fg)
    full.add(prior)
    loose = gtsam.NonlinearFactorGraph(fg)  # InitializePose3 fails with the 1e-8 prior
    a = int(graph.anchor)
    loose.add(gtsam.PriorFactorPose3(a, values.atPose3(a), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    t0 = time.perf_counter()
    init = gtsam.InitializePose3.initialize(loose)
    opt = gtsam.LevenbergMarquardtOptimizer(full, init, gtsam.LevenbergMarquardtParams())
    result = opt.optimize()
    seconds = time.perf_counter() - t0
    out = onp.array(onp.asarray(graph.poses.wxyz_xyz_logs, dtype=float))
    for n in nodes:
        out[n] = _from_value(result.atPose3(int(n)), "se3")
    return out, int(opt.iterations()), seconds


def _ours(graph, config, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(optimize(graph, config))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solved, info = jax.block_until_ready(optimize(graph, config))
        times.append(time.perf_counter() - t0)
    warm = statistics.median(times)
    return (onp.asarray(solved.poses.wxyz_xyz_logs), int(info.iterations), warm,
            max(first - warm, 0.0))


def run_graph(name, graph, repeats):
    """The four solvers on ``graph``; rows of the table."""
    with_poses = lambda p: dataclasses.replace(graph, poses=Sim3(jnp.asarray(p)))  # noqa: E731
    g = gtsam_solve(graph, "se3")
    runs = [("GTSAM LM from start", g.params, g.iterations, g.seconds, None)]
    p, it, sec = _gtsam_initialize_pose3(graph)
    runs.append(("GTSAM LM from InitializePose3", p, it, sec, None))
    for label, config in (("ours from odometry", SE3), ("ours from chordal", CHORDAL)):
        p, it, sec, comp = _ours(graph, config, repeats)
        runs.append((label, p, it, sec, comp))
    rows, certs = [], []
    for label, p, it, sec, comp in runs:
        t0 = time.perf_counter()
        c = certify(graph, with_poses(p))
        cert_s = time.perf_counter() - t0
        certs.append(c)
        rows.append(dict(graph=name, solver=label, cost=float(cost(with_poses(p), SE3)),
                         objective=float(c.objective), certified=bool(c.certified),
                         eig=float(c.eigengap), iterations=it, seconds=sec, compile=comp,
                         certify_s=cert_s))
    return rows


def _fmt_row(r, gtsam_start_s, gtsam_init_s):
    comp = "" if r["compile"] is None else f"{r['compile']:.1f}"
    return (f"| {r['graph']} | {r['solver']} | {r['cost']:.6g} | {r['objective']:.6g} | "
            f"{'yes' if r['certified'] else 'no'} ({r['eig']:+.2e}) | {r['iterations']} | "
            f"{r['seconds'] * 1e3:.1f} | {r['seconds'] / gtsam_start_s:.2f} | "
            f"{r['seconds'] / gtsam_init_s:.2f} | {comp} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small graphs only")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    from lexisg_jax.io.g2o import read_g2o

    notes = [f"{_pinned.description()} (both solvers)",
             f"machine: {platform.processor() or platform.machine()}, nproc {os.cpu_count()}, "
             f"load average at start {os.getloadavg()[0]:.1f}; jax {jax.__version__}"]
    graphs = []
    hard_files = ["smallGrid3D.g2o"] + ([] if args.quick else ["sphere2500.g2o"])
    for fname in hard_files:
        path = DATA / "se_sync_3d" / fname
        if not path.exists():
            notes.append(f"{fname}: missing, skipped")
            continue
        base, _ = read_g2o(path)
        for sigma in SIGMAS:
            g = noisy_structure(base, sigma, SEED)
            ref = gtsam_solve(g, "se3")
            c = certify(g, dataclasses.replace(g, poses=Sim3(jnp.asarray(ref.params))))
            if not bool(c.certified):
                notes.append(f"{fname} structure: GTSAM from the start first fails the "
                             f"certificate at rotation sigma {sigma} rad")
                break
        else:
            notes.append(f"{fname} structure: GTSAM from the start certified up to sigma {sigma}")
        graphs.append((f"hard: {fname[:-4]} structure, sigma {sigma}", g))
    for noise in ROOM_ROTATION_NOISES:
        for seed in (0, 1, 2):
            graphs.append((f"hard: rooms 64, rot. noise {noise}, seed {seed}",
                           room_graph(64, seed, noise)))
    easy = ["tinyGrid3D.g2o", "smallGrid3D.g2o"] + ([] if args.quick else
                                                     ["parking-garage.g2o", "sphere2500.g2o"])
    for fname in easy:
        path = DATA / "se_sync_3d" / fname
        if path.exists():
            graphs.append((f"easy: {fname[:-4]}", read_g2o(path)[0]))
        else:
            notes.append(f"{fname}: missing, skipped")

    header = ("| graph | solver | final cost | SE-Sync f | certified (eigengap) | iterations | "
              "time ms | / GTSAM from start | / GTSAM InitializePose3 | compile s |\n"
              "|---|---|---|---|---|---|---|---|---|---|")
    lines = [header]
    for name, g in graphs:
        print(f"{name} ...", flush=True)
        rows = run_graph(name, g, args.repeats)
        for r in rows:
            lines.append(_fmt_row(r, rows[0]["seconds"], rows[1]["seconds"]))
            print(lines[-1], flush=True)
        took = ", ".join(f"{r['certify_s']:.1f}" for r in rows)
        notes.append(f"{name}: certify took {took} s (first includes compile)")
    print_report(lines, notes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
