"""Room pose-graph optimiser against GTSAM 4.3 on the same inputs.

Run from the repository root:

    .venv/bin/python benchmarks/pose_graph.py            # everything
    .venv/bin/python benchmarks/pose_graph.py --quick    # skip 512 rooms and big files
    .venv/bin/python benchmarks/pose_graph.py --device gpu   # 4,096-graph batch, JSON

Prints one markdown table: final cost of both (ours relative to GTSAM's), LM
iterations, our compile time, warm wall times (median of several runs, ours and
GTSAM's measured interleaved in the same loop) and the ratio ours / GTSAM.

Setup, so costs compare: both start from the same initial values. Gauge: we hold
the anchor fixed; GTSAM gets a PriorFactor on the anchor (sigma 1e-8), and its
reported cost excludes that prior (the between-factor cost is gauge invariant).
GTSAM runs its default LevenbergMarquardtParams (lambda 1e-5, factor 10, relative
and absolute error tolerance 1e-5). Our timed call is ``optimize(graph, config,
validate=False)`` after one validated call (validation time reported separately).
float64 throughout.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import _pinned  # (first: pins the process before jax is imported)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as onp  # noqa: E402

from lexisg_jax.graph import stack_graphs  # noqa: E402
from lexisg_jax.optim import OptimizerConfig, optimize  # noqa: E402
from lexisg_jax.optim.api import _auto_plan  # noqa: E402
from lexisg_jax.optim.checks import check_optimizable  # noqa: E402
from gtsam_reference import gtsam_solve  # noqa: E402  (from tests/, needs gtsam)
from lexisg_jax.random_graphs import random_room_graph  # noqa: E402

#: the public files laid beside the repository (``LEXISG_SHARED_DATA`` points elsewhere)
DATA = Path(os.environ.get("LEXISG_SHARED_DATA",
                           Path(__file__).resolve().parents[1].parent / "shared" / "data"))
SE3_FILES = [
    "se_sync_3d/tinyGrid3D.g2o",
    "se_sync_3d/smallGrid3D.g2o",
    "se_sync_3d/parking-garage.g2o",
    "se_sync_3d/sphere2500.g2o",
    "gtsam_pose3/pose3example.txt",
    "gtsam_pose3/pose3example-grid.txt",
    "gtsam_pose3/pose3example-offdiagonal.txt",
    "gtsam_pose3/pose3Localizationexample.txt",
]


# Starts far from the optimum (file, perturb_poses seed; slambook2's sphere from its own
# vertices, 4.78e9 initial cost): ours must follow GTSAM's LM path to the same cost.
LARGE_ERROR_STARTS = [
    ("slambook2/ch10/sphere.g2o", None),
    ("se_sync_3d/tinyGrid3D.g2o", 6),
    ("gtsam_pose3/pose3example-grid.txt", 7),
]


def large_error_start(graph, seed):
    """Every non-anchor pose rotated by up to pi / 2 about a random axis and moved by
    N(0, 2^2) m per axis (:func:`perturb_poses`; scales kept)."""
    from lexisg_jax.random_graphs import perturb_poses

    return perturb_poses(graph, seed=seed, max_rotation=onp.pi / 2, max_log_scale=0.0,
                         translation_sigma=2.0)


def _block(out):
    return jax.block_until_ready(out)


_SMALL_CALL_S = 0.01
_SMALL_CALL_REPEATS = 60


def _interleaved(graph, config, repeats, reference):
    """Plan (sparse only), compile once, then interleave ours and ``reference()``'s warm
    runs. ``reference`` returns ``(result, seconds)``. Returns the last info, the last
    reference result and the timings common to every row."""
    t0 = time.perf_counter()
    _auto_plan(graph, config)  # the plan optimize will use (host side), cached
    t_plan = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, info = _block(optimize(graph, config, validate=False))
    t_first = time.perf_counter() - t0
    ours, theirs = [], []
    ref = None
    # Sub-millisecond calls are at the mercy of the shared VM's jitter: time them
    # many more times (the median of 5 swung 0.45-0.69 ms at 8 rooms across runs).
    t0 = time.perf_counter()
    _block(optimize(graph, config, validate=False))
    if time.perf_counter() - t0 < _SMALL_CALL_S:
        repeats = max(repeats, _SMALL_CALL_REPEATS)
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, info = _block(optimize(graph, config, validate=False))
        ours.append(time.perf_counter() - t0)
        ref, seconds = reference()
        theirs.append(seconds)
    t_ours = statistics.median(ours)
    times = dict(
        compile=max(t_first - t_ours, 0.0),
        ours=t_ours,
        gtsam=statistics.median(theirs),
        ours_min=min(ours),
        gtsam_min=min(theirs),
        plan=t_plan,
    )
    return info, ref, times


def _time_pair(graph, config, mode, repeats):
    """One graph: ours against GTSAM on the same input."""
    t0 = time.perf_counter()
    check_optimizable(graph)
    t_validate = time.perf_counter() - t0

    def reference():
        r = gtsam_solve(graph, mode=mode)
        return r, r.seconds

    info, ref, times = _interleaved(graph, config, repeats, reference)
    return dict(
        ours_cost=float(info.final_cost),
        ours_iters=int(info.iterations),
        converged=bool(info.converged),
        gtsam_cost=ref.final_cost,
        gtsam_iters=ref.iterations,
        validate=t_validate,
        **times,
    )


def _row(name, nodes, edges, r):
    rel = (r["ours_cost"] - r["gtsam_cost"]) / abs(r["gtsam_cost"])
    ratio = r["ours"] / r["gtsam"]
    conv = "" if r.get("converged", True) else " (not converged)"
    return (
        f"| {name} | {nodes} | {edges} | {r['gtsam_cost']:.10g} | {r['ours_cost']:.10g}{conv} "
        f"| {rel:+.2e} | {r['gtsam_iters']} | {r['ours_iters']} | {r['compile']:.1f} "
        f"| {r['gtsam'] * 1e3:.2f} | {r['ours'] * 1e3:.2f} | {ratio:.2f} "
        f"| {r['gtsam_min'] * 1e3:.2f} | {r['ours_min'] * 1e3:.2f} | {r['ours_min'] / r['gtsam_min']:.2f} |"
    )


def _batch(num_graphs, rooms, config, repeats):
    samples = [random_room_graph(rooms, seed=1000 + k) for k in range(num_graphs)]
    graphs = [s.graph for s in samples]
    stacked = stack_graphs(graphs)
    t0 = time.perf_counter()
    for g in graphs:
        check_optimizable(g)
    t_validate = time.perf_counter() - t0

    def reference():
        rs = [gtsam_solve(g) for g in graphs]
        return rs, sum(r.seconds for r in rs)

    info, refs, times = _interleaved(stacked, config, repeats, reference)
    oc = onp.asarray(info.final_cost)
    gc = onp.array([r.final_cost for r in refs])
    rel = (oc - gc) / onp.abs(gc)
    return dict(
        ours_cost=float(oc.sum()),
        gtsam_cost=float(gc.sum()),
        worst_rel=float(rel.max()),
        ours_iters=int(onp.asarray(info.iterations).max()),
        gtsam_iters=max(r.iterations for r in refs),
        converged=bool(onp.asarray(info.converged).all()),
        validate=t_validate,
        **times,
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="skip 512 rooms and large files")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--device", choices=("cpu", "gpu"), default="cpu",
                        help="gpu: only the vmapped batch (--batch graphs of 32 rooms) on the "
                             "GPU against GTSAM on one CPU core; prints a JSON summary")
    parser.add_argument("--batch", type=int, default=4096, help="graphs in the --device gpu batch")
    args = parser.parse_args(argv)
    if args.device == "gpu":
        return gpu_batch(args.batch, args.repeats)

    header = (
        "| input | nodes | edges | GTSAM cost | our cost | rel. diff | GTSAM iters | our iters "
        "| compile s | GTSAM ms (median) | ours ms (median) | ratio (median) "
        "| GTSAM ms (min) | ours ms (min) | ratio (min) |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [header]
    import platform

    notes = [
        f"{_pinned.description()} (both solvers)",
        f"machine: {platform.processor() or platform.machine()}, nproc {os.cpu_count()}, "
        f"load average at start {os.getloadavg()[0]:.1f}; jax {jax.__version__}, "
        f"backend {jax.default_backend()}"
    ]
    sim3 = OptimizerConfig()
    sizes = [8, 32, 128] if args.quick else [8, 32, 128, 512]
    for n in sizes:
        s = random_room_graph(n, seed=0)
        r = _time_pair(s.graph, sim3, "sim3", args.repeats if n <= 128 else 3)
        lines.append(_row(f"Sim(3) rooms {n}", n, s.num_edges, r))
        notes.append(f"validate {n} rooms: {r['validate'] * 1e3:.2f} ms; sparse plan "
                     f"{r['plan'] * 1e3:.1f} ms")
        print(lines[-1], flush=True)
        if n == 8:  # the opt-in tiny-graph compile (fusion emitters), same graph
            r = _time_pair(s.graph, OptimizerConfig(tiny_max_nodes=16), "sim3", args.repeats)
            lines.append(_row("Sim(3) rooms 8, tiny_max_nodes=16", n, s.num_edges, r))
            print(lines[-1], flush=True)

    b = _batch(256, 32, sim3, 3 if not args.quick else 2)
    per_ours = b["ours"] / 256
    per_gtsam = b["gtsam"] / 256
    lines.append(
        f"| batch 256 x 32 rooms (vmap vs loop), per graph | 32 | ~39 | {b['gtsam_cost'] / 256:.10g} "
        f"(mean) | {b['ours_cost'] / 256:.10g} (mean) | worst {b['worst_rel']:+.2e} "
        f"| {b['gtsam_iters']} (max) | {b['ours_iters']} (max) | {b['compile']:.1f} "
        f"| {per_gtsam * 1e3:.3f} | {per_ours * 1e3:.3f} | {per_ours / per_gtsam:.2f} "
        f"| {b['gtsam_min'] / 256 * 1e3:.3f} | {b['ours_min'] / 256 * 1e3:.3f} "
        f"| {b['ours_min'] / b['gtsam_min']:.2f} |"
    )
    notes.append(f"validate 256 graphs: {b['validate'] * 1e3:.1f} ms")
    print(lines[-1], flush=True)

    try:
        from lexisg_jax.io.g2o import read_g2o
    except ImportError:  # pragma: no cover
        read_g2o = None
        notes.append("lexisg_jax.io.g2o missing: SE(3) files skipped")
    se3 = OptimizerConfig(mode="se3")
    for rel_path in SE3_FILES:
        path = DATA / rel_path
        big = rel_path.endswith(("sphere2500.g2o", "parking-garage.g2o"))
        if read_g2o is None or not path.exists():
            notes.append(f"{rel_path}: missing, skipped")
            continue
        if args.quick and big:
            continue
        try:
            graph, _ = read_g2o(path)
        except Exception as exc:  # a file our reader refuses is reported, not hidden
            notes.append(f"{rel_path}: not read ({exc})")
            continue
        r = _time_pair(graph, se3, "se3", 3 if big else args.repeats)
        nodes = int(onp.asarray(graph.node_mask).sum())
        edges = int(onp.asarray(graph.edges.valid).sum())
        lines.append(_row(f"SE(3) {Path(rel_path).name}", nodes, edges, r))
        notes.append(f"{Path(rel_path).name}: sparse plan {r['plan'] * 1e3:.1f} ms")
        print(lines[-1], flush=True)

    for rel_path, seed in LARGE_ERROR_STARTS:
        path = DATA / rel_path
        if read_g2o is None or not path.exists():
            notes.append(f"{rel_path}: missing, skipped")
            continue
        if args.quick and seed is None:
            continue
        graph, _ = read_g2o(path)
        label = "its vertices" if seed is None else f"start rotated up to pi/2, seed {seed}"
        if seed is not None:
            graph = large_error_start(graph, seed)
        r = _time_pair(graph, se3, "se3", 3 if seed is None else args.repeats)
        nodes = int(onp.asarray(graph.node_mask).sum())
        edges = int(onp.asarray(graph.edges.valid).sum())
        lines.append(_row(f"SE(3) {Path(rel_path).name}, large error ({label})", nodes, edges, r))
        print(lines[-1], flush=True)

    print_report(lines, notes)
    return 0


def gpu_batch(num_graphs: int, repeats: int) -> int:
    """``--device gpu``: one vmapped solve of ``num_graphs`` 32-room Sim(3) graphs on the
    GPU (warm median of ``min(repeats, 3)``), GTSAM solving the same graphs one after
    another on this process's CPU core, and a JSON summary (throughput ratio: graphs per
    second, ours over GTSAM's)."""
    import json

    if jax.default_backend() != "gpu":
        print(json.dumps({"error": f"no GPU backend (jax backend {jax.default_backend()!r}); "
                                   "install jax with CUDA support"}))
        return 1
    t0 = time.perf_counter()
    b = _batch(num_graphs, 32, OptimizerConfig(), min(repeats, 3))
    summary = dict(
        device=str(jax.devices()[0]), num_graphs=num_graphs, rooms=32,
        compile_s=round(b["compile"], 2),
        ours_batch_s=b["ours"], ours_graphs_per_s=num_graphs / b["ours"],
        gtsam_graphs_per_s=num_graphs / b["gtsam"],
        throughput_ratio=b["gtsam"] / b["ours"],
        worst_relative_cost_difference=b["worst_rel"], all_converged=b["converged"],
        total_s=round(time.perf_counter() - t0, 1), cpu=_pinned.description(),
    )
    print(json.dumps(summary, indent=1))
    return 0


def print_report(lines, notes) -> None:
    """The table's lines, then the notes as a list."""
    print()
    print("\n".join(lines))
    print()
    for n in notes:
        print("-", n)


if __name__ == "__main__":
    sys.exit(main())
