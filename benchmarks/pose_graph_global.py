"""Hard SE(3) pose graphs: local solvers from odometry against the chordal start, with
SE-Sync's optimality certificate on every answer.

Run from the repository root:

    .venv/bin/python benchmarks/pose_graph_global.py            # everything
    .venv/bin/python benchmarks/pose_graph_global.py --quick    # small graphs only (minutes)

Graphs (seeds fixed; every graph is rebuilt identically by this script). The hard
graphs are a fixed grid, every point of which is reported:

* *file structure*: the poses and edges of a public g2o file (``smallGrid3D``;
  ``sphere2500`` in the full run) taken as ground truth, new measurements
  ``Z = T_i^-1 T_j Exp(dt, dw)`` with ``dt ~ N(0, 0.05^2 I)`` m and rotation noise
  ``dw ~ N(0, sigma^2 I)``, information ``diag(1/0.05^2 I, 1/sigma^2 I)``, start composed
  along the odometry chain ``(k-1, k)`` (what a file's vertices are); ``sigma`` over
  :data:`FILE_SIGMAS`, seeds :data:`FILE_SEEDS`;
* *rooms 64*: :func:`lexisg_jax.random_room_graph` walks of 64 rooms as SE(3) graphs
  (no scale), rotation noise over :data:`ROOM_ROTATION_NOISES` rad per axis, seeds
  :data:`ROOM_SEEDS`, start along the odometry;
* *public files*: the files themselves from their vertices (easy cases).

Per graph, side by side in one process: GTSAM LM (default parameters, anchor held by
a prior of sigma 1e-8) from the start; GTSAM LM from ``InitializePose3`` (its time
includes the initialisation); ours from the start (``init="odometry"``); ours with
``init="chordal"``. For each: the final cost (GTSAM's convention, one cost function for
all), SE-Sync's objective ``f`` and its certificate (:func:`lexisg_jax.certify` on the
answer), LM iterations (ours: linear solves) and the time to the answer (median of the
repeats for all four; ours warm and blocked until ready, compile reported apart).

Per graph, once (a property of the graph): the value of SE-Sync's SDP relaxation by the
Riemannian staircase (``certify(..., bound="staircase")`` from GTSAM's answer from the
start), a proven lower bound on the global optimum ``f*``.

Outcome per graph (:func:`classify`), decided by GTSAM's answer and the graph, not by
ours: *easy* where GTSAM from the start is certified at the lowest certified cost;
otherwise *holds* (ours from chordal certified there), *FAILS* (another answer certified,
ours from chordal not), *not tight* (no answer certified, and the staircase reached the
SDP optimum below every answer's ``f`` by more than :data:`NOT_TIGHT_RTOL`: no answer
can be certified, proven; ours from chordal's proven gap to ``f*`` is reported) or
*none certified* (nothing proven either way).
GTSAM and XLA are pinned to one core (``_pinned``).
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
#: rotation noise grid (rad per axis) of the file structures, and their seeds
FILE_SIGMAS = (0.1, 0.2, 0.3, 0.33, 0.36, 0.4, 0.5)
FILE_SEEDS = (18, 19, 20)
TRANSLATION_SIGMA = 0.05
#: rotation noise grid (rad per axis) of the 64-room walks, and their seeds
ROOM_ROTATION_NOISES = (0.2, 0.25, 0.3, 0.35, 0.4)
ROOM_SEEDS = (0, 1, 2)
#: graphs up to this many poses get the staircase's SDP value (dense ``Q``)
STAIRCASE_MAX_NODES = 400
#: "not tight" where the SDP value is below every answer's f by more than this, relative
NOT_TIGHT_RTOL = 1e-5
OUTCOMES = ("easy", "holds", "not tight", "none certified", "FAILS")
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


def _median_seconds(solve, repeats):
    """``solve()``'s result and the median of its ``seconds`` over ``repeats`` runs."""
    runs = [solve() for _ in range(max(repeats, 1))]
    return runs[0], statistics.median(r[-1] for r in runs)


def run_graph(name, graph, repeats):
    """The four solvers on ``graph``; one dict per solver."""
    with_poses = lambda p: dataclasses.replace(graph, poses=Sim3(jnp.asarray(p)))  # noqa: E731
    g, g_s = _median_seconds(lambda: (lambda r: (r, r.seconds))(gtsam_solve(graph, "se3")),
                             repeats)
    runs = [("GTSAM LM from start", g[0].params, g[0].iterations, g_s, None)]
    (p, it, _), sec = _median_seconds(lambda: _gtsam_initialize_pose3(graph), repeats)
    runs.append(("GTSAM LM from InitializePose3", p, it, sec, None))
    for label, config in (("ours from odometry", SE3), ("ours from chordal", CHORDAL)):
        p, it, sec, comp = _ours(graph, config, repeats)
        runs.append((label, p, it, sec, comp))
    rows = []
    live = int(onp.asarray(graph.node_mask).sum())
    for label, p, it, sec, comp in runs:
        # The SDP value is the graph's: the staircase runs once, from GTSAM's answer.
        bound = "staircase" if not rows and live <= STAIRCASE_MAX_NODES else "dual"
        t0 = time.perf_counter()
        c = certify(graph, with_poses(p), bound=bound)
        rows.append(dict(graph=name, solver=label, cost=float(cost(with_poses(p), SE3)),
                         objective=float(c.objective), certified=bool(c.certified),
                         critical=bool(c.critical), eig=float(c.eigengap), iterations=it,
                         seconds=sec, compile=comp, certify_s=time.perf_counter() - t0,
                         lower_bound=float(c.lower_bound)))
        if bound == "staircase":
            rows[0].update(sdp_value=float(c.sdp_value), sdp_rank=int(c.sdp_rank),
                           sdp_certified=bool(c.sdp_certified), sdp_s=rows[0]["certify_s"])
    return rows


def not_tight(rows) -> bool:
    """The staircase reached the SDP optimum (``S(Y) >= -eta I``) and its value ``F(Y)``
    (a feasible point's: an upper bound on the SDP value) is below every answer's ``f``
    by more than :data:`NOT_TIGHT_RTOL`: none of these answers is the SDP optimum, so
    none can be certified."""
    s = rows[0]
    if not s.get("sdp_certified"):
        return False
    best = min(r["objective"] for r in rows)
    return s["sdp_value"] < best - NOT_TIGHT_RTOL * abs(best)


def chordal_gap(rows) -> float:
    """Ours from chordal's proven relative gap to ``f*``: ``(f - f_SDP) / f_SDP``, ``f``
    the table's (its critical point of ``f``), ``f_SDP`` the staircase's bound."""
    lb = rows[0]["lower_bound"]
    if lb <= 0.0:  # the dual bound proves nothing here (large graphs, no staircase)
        return float("inf")
    return (rows[3]["objective"] - lb) / abs(lb)


def classify(rows):
    """What a graph shows about the claim "ours from chordal ends at the certified
    optimum wherever GTSAM from the start does not". GTSAM from the start ends at it
    when its answer is certified *and* its cost is the lowest certified cost (to 1e-6
    relative): the certificate is about SE-Sync's ``f`` after refinement from the answer,
    which can reach ``f``'s optimum from an answer whose own cost is a local minimum."""
    start, _, _, chordal = rows
    certified = [r["cost"] for r in rows if r["certified"]]
    best = min(certified) if certified else None

    def at_optimum(r):
        return r["certified"] and r["cost"] <= best * (1 + 1e-6)

    if at_optimum(start):
        return "easy"
    if at_optimum(chordal):
        return "holds"
    if certified:
        return "FAILS"
    return "not tight" if not_tight(rows) else "none certified"


def _cell(r):
    cert = "yes" if r["certified"] else ("no" if r["critical"] else "n.c.")
    return (f"{r['cost']:.6g} / {r['objective']:.6g} / {cert} ({r['eig']:+.2g}) / "
            f"{r['iterations']} / {r['seconds'] * 1e3:.1f}")


HEADER = ("| graph | GTSAM from start | GTSAM from InitializePose3 | ours from odometry | "
          "ours from chordal | chordal / start | chordal / InitializePose3 | "
          "SDP bound / rank / s | chordal's gap | outcome |\n"
          "|---|---|---|---|---|---|---|---|---|---|")


def _sdp_cell(rows):
    s = rows[0]
    if "sdp_value" not in s:
        return f"{s['lower_bound']:.6g} (dual) / - / -"
    mark = "" if s["sdp_certified"] else " (not at the SDP optimum)"
    return f"{s['lower_bound']:.7g}{mark} / {s['sdp_rank']} / {s['sdp_s']:.1f}"


def _row(name, rows):
    s, i3, _, ch = rows
    return (f"| {name} | " + " | ".join(_cell(r) for r in rows)
            + f" | {ch['seconds'] / s['seconds']:.2f} | {ch['seconds'] / i3['seconds']:.2f} | "
            f"{_sdp_cell(rows)} | {chordal_gap(rows):.2e} | {classify(rows)} |")


def _grid(args):
    """``(family, seed, noise, graph)`` of every graph of the hard grid."""
    from lexisg_jax.io.g2o import read_g2o

    out = []
    files = ["smallGrid3D.g2o"] + ([] if args.quick else ["sphere2500.g2o"])
    for fname in files if args.only != "rooms" else []:
        path = DATA / "se_sync_3d" / fname
        if not path.exists():
            continue
        base, _ = read_g2o(path)
        for seed in FILE_SEEDS:
            for sigma in FILE_SIGMAS:
                out.append((f"{fname[:-4]} structure", seed, sigma,
                            noisy_structure(base, sigma, seed)))
    for seed in ROOM_SEEDS if args.only != "files" else []:
        for noise in ROOM_ROTATION_NOISES:
            out.append(("rooms 64", seed, noise, room_graph(64, seed, noise)))
    return out


def summarise(results):
    """Lines on the claim over the grid: per family and seed, the lowest noise at which
    GTSAM from the start fails the certificate; per outcome, the graphs; the time
    ratios of ours from chordal where GTSAM from the start is not certified."""
    lines = []
    fam_seeds = sorted({(f, s) for f, s, _, _ in results})
    for f, s in fam_seeds:
        fails = [x for ff, ss, x, rows in results if (ff, ss) == (f, s) and classify(rows) != "easy"]
        lines.append(f"{f}, seed {s}: GTSAM from the start first ends away from the certified optimum at "
                     f"noise {min(fails) if fails else 'none of the grid'}"
                     + (f" (and at {', '.join(str(x) for x in sorted(fails))})"
                        if fails else ""))
    for outcome in OUTCOMES:
        names = [f"{f} s{s} {x}" for f, s, x, rows in results if classify(rows) == outcome]
        lines.append(f"{outcome}: {len(names)} graph(s)" + (f": {'; '.join(names)}" if names else ""))
    loose = [rows for _, _, _, rows in results if classify(rows) == "not tight"]
    if loose:
        gaps = [chordal_gap(rows) for rows in loose]
        lowest = sum(rows[3]["objective"] <= min(r["objective"] for r in rows) * (1 + 1e-6)
                     for rows in loose)
        sdp_gaps = [(min(r["objective"] for r in rows) - rows[0]["sdp_value"])
                    / abs(rows[0]["sdp_value"]) for rows in loose]
        lines.append(f"not tight ({len(loose)} graphs): best answer's f above the SDP value by "
                     f"{min(sdp_gaps):.2e}-{max(sdp_gaps):.2e} relative; ours from chordal's proven gap "
                     f"to f*: median {statistics.median(gaps):.2e}, worst {max(gaps):.2e}; ours "
                     f"from chordal has the lowest f (1e-6) on {lowest} of {len(loose)}")
    sdp_s = [rows[0]["sdp_s"] for _, _, _, rows in results if "sdp_s" in rows[0]]
    if sdp_s:
        lines.append(f"staircase (certify(..., bound='staircase') from GTSAM's answer, first call "
                     f"compiles): median {statistics.median(sdp_s):.1f} s, worst {max(sdp_s):.1f} s;"
                     f" reached the SDP optimum on "
                     f"{sum(rows[0]['sdp_certified'] for _, _, _, rows in results if 'sdp_s' in rows[0])}"
                     f" of {len(sdp_s)}")
    hard = [rows for _, _, _, rows in results if classify(rows) == "holds"]
    if hard:
        r0 = [rows[3]["seconds"] / rows[0]["seconds"] for rows in hard]
        r1 = [rows[3]["seconds"] / rows[1]["seconds"] for rows in hard]
        lines.append(f"ours from chordal where it holds ({len(hard)} graphs): time / GTSAM from "
                     f"start median {statistics.median(r0):.2f}, worst {max(r0):.2f}, "
                     f"{sum(x <= 0.25 for x in r0)} of {len(r0)} at most 0.25; / InitializePose3 "
                     f"median {statistics.median(r1):.2f}, worst {max(r1):.2f}, "
                     f"{sum(x <= 1.5 for x in r1)} of {len(r1)} at most 1.5")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small graphs only")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--only", choices=("files", "rooms"), default=None,
                        help="run one family of the hard grid (and no public files)")
    args = parser.parse_args(argv)
    from lexisg_jax.io.g2o import read_g2o

    notes = [f"{_pinned.description()} (both solvers)",
             f"machine: {platform.processor() or platform.machine()}, nproc {os.cpu_count()}, "
             f"load average at start {os.getloadavg()[0]:.1f}; jax {jax.__version__}"]
    lines = [HEADER]
    results = []
    compiles = {}
    for family, seed, noise, g in _grid(args):
        name = f"{family}, seed {seed}, rot. noise {noise}"
        print(f"{name} ...", flush=True)
        rows = run_graph(name, g, args.repeats)
        results.append((family, seed, noise, rows))
        for r in rows[2:]:
            compiles[r["solver"]] = max(compiles.get(r["solver"], 0.0), r["compile"])
        lines.append(_row(name, rows))
        print(lines[-1], flush=True)
    easy = ["tinyGrid3D.g2o", "smallGrid3D.g2o"] + ([] if args.quick else
                                                     ["parking-garage.g2o", "sphere2500.g2o"])
    for fname in easy if args.only is None else []:
        path = DATA / "se_sync_3d" / fname
        if not path.exists():
            notes.append(f"{fname}: missing, skipped")
            continue
        rows = run_graph(f"public file {fname[:-4]}", read_g2o(path)[0], args.repeats)
        lines.append(_row(f"public file {fname[:-4]}", rows))
        print(lines[-1], flush=True)
    notes.append("largest compile (first call minus warm median): " + ", ".join(
        f"{k} {v:.1f} s" for k, v in compiles.items()))
    notes.append(f"load average at the end {os.getloadavg()[0]:.1f}")
    print_report(lines, notes + summarise(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
