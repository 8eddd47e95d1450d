"""Where the time of a room pose-graph solve goes, against the speed targets.

Run from the repository root:

    .venv/bin/python benchmarks/pose_graph_budget.py

For the inputs of the CPU speed targets (room graphs of 8, 32 and 128 rooms: ours
<= 1.5 x GTSAM; a batch of 256 graphs of 32 rooms: ours <= 1.0 x GTSAM per graph;
with ``--files``, parking-garage and sphere2500 as SE(3) graphs: ours <= 2.0 x
GTSAM) it times on one pinned core (as ``benchmarks/pose_graph.py``):

* GTSAM's whole LM solve (``LevenbergMarquardtOptimizer``, default parameters);
* our whole solve, ``optimize(graph, validate=False)``;
* the two pieces every LM iteration is made of, each compiled on its own: one
  linearisation (residuals, Jacobian blocks, normal-equation blocks,
  ``levenberg_marquardt._system``) and one damped linear solve (the solver ``auto``
  picks for that input: dense Cholesky, or the sparse supernodal Cholesky with the
  input's plan), vmapped for the batch;
* an empty compiled call on the same arguments (the dispatch floor).

Every one of them is timed hot: run 20 times back to back (2 for the batch), the
five taking turns over 5 rounds; medians. (Cold, interleaved one call each, every
piece costs more, e.g. one 8-room linearisation 0.20 ms instead of 0.07, and
GTSAM too; the ratios in ``benchmarks/pose_graph.py``, which interleaves one call
of each, are therefore higher than the hot ones here.)

A solve of ``k`` iterations runs ``k + 1`` linearisations and ``k`` linear solves, so
``(k + 1) (lin - empty) + k (solve - empty) + empty`` ("pieces", last two columns:
in ms and divided by the target time) estimates what they take of a solve. It is an
estimate, not a bound: a piece compiled alone also writes its outputs to fresh
buffers, which inside the loop it need not, so at 8 rooms the pieces add up to more
than the whole solve. Where pieces / target is far above 1 (the batch), the
linearisations and solves themselves, not step control or bookkeeping, are what
would have to get faster.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import statistics
import time
from collections import Counter

import _pinned  # (first: pins the process before jax is imported)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jax import numpy as jnp  # noqa: E402

from lexisg_jax.graph import stack_graphs  # noqa: E402
from lexisg_jax.optim import OptimizerConfig, optimize  # noqa: E402
from lexisg_jax.optim import api as optim_api  # noqa: E402
from lexisg_jax.optim.api import _auto_plan  # noqa: E402
from lexisg_jax.optim.levenberg_marquardt import _system, sanitize  # noqa: E402
from lexisg_jax.optim.linear_solvers import solve_dense, solve_sparse  # noqa: E402
from lexisg_jax.optim.normal_equations import damping_diagonal  # noqa: E402
from lexisg_jax.random_graphs import random_room_graph  # noqa: E402

from gtsam_reference import gtsam_solve  # noqa: E402  (from tests/, needs gtsam)


def _pieces(graph, config, batched: bool):
    """Compiled one-linearisation, one-solve and empty calls on ``graph``."""
    cfg, plan = _auto_plan(graph, config)  # what optimize solves with

    def lin(g):
        return _system(sanitize(g), g, cfg)

    def solve(system, p):
        damp = cfg.lambda_initial * damping_diagonal(system, cfg.diagonal_damping)
        if p is not None:
            return solve_sparse(p, system, damp, -system.grad)
        return solve_dense(system, damp, -system.grad)

    def empty(g):
        return g.poses.wxyz_xyz_logs[..., 0, 0] + 1.0

    if batched:
        lin, empty = jax.vmap(lin), jax.vmap(empty)
        solve = jax.vmap(solve, in_axes=(0, None))  # no plan, or one for the whole stack
    lin, solve, empty = jax.jit(lin), jax.jit(solve), jax.jit(empty)
    _, system = jax.block_until_ready(lin(graph))
    jax.block_until_ready(solve(system, plan))
    jax.block_until_ready(empty(graph))
    return (
        ("lin", lambda: lin(graph)),
        ("solve", lambda: solve(system, plan)),
        ("empty", lambda: empty(graph)),
    ), ("sparse" if plan is not None else "dense")


def _measure(name, graph, graphs, rounds, inner, target_factor, config):
    batched = graphs is not None
    mode = config.mode
    pieces, solver = _pieces(graph, config, batched)
    _, info = jax.block_until_ready(optimize(graph, config, validate=False))

    def ours():
        return optimize(graph, config, validate=False)

    def gtsam():
        if batched:
            rs = [gtsam_solve(g, mode) for g in graphs]
            return sum(r.seconds for r in rs), max(r.iterations for r in rs)
        r = gtsam_solve(graph, mode)
        return r.seconds, r.iterations

    def timed(fn):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        return time.perf_counter() - t0

    # Each piece runs `inner` times back to back (hot caches, as inside the LM loop,
    # and as GTSAM's own repeated solves), the pieces taking turns over `rounds`.
    t = {k: [] for k in ("gtsam", "ours", "lin", "solve", "empty")}
    g_iters = 0
    for _ in range(rounds):
        for _ in range(inner):
            seconds, g_iters = gtsam()
            t["gtsam"].append(seconds)
        for key, fn in (("ours", ours),) + pieces:
            t[key].extend(timed(fn) for _ in range(inner))
    per = len(graphs) if batched else 1
    med = {k: 1e3 * statistics.median(v) / per for k, v in t.items()}
    k = int(jnp.max(info.iterations))
    e = med["empty"]
    parts = (k + 1) * max(med["lin"] - e, 0.0) + k * max(med["solve"] - e, 0.0) + e
    target = target_factor * med["gtsam"]
    return (
        f"| {name} | {solver} | {g_iters} | {k} | {med['gtsam']:.3f} | {target:.3f} "
        f"| {med['ours']:.3f} | {med['lin']:.3f} | {med['solve']:.3f} | {e:.3f} "
        f"| {parts:.3f} | {parts / target:.2f} |"
    )


_NOT_KERNELS = ("parameter", "get-tuple-element", "tuple", "constant", "bitcast")


def _computations(hlo: str) -> dict:
    """Optimised HLO text -> {computation name: its instruction lines}."""
    out, name = {}, None
    for line in hlo.split("\n"):
        m = re.match(r"^(?:ENTRY )?%([\w.\-]+) \(.*\{ *$", line)
        if m:
            name = m.group(1)
            out[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None:
            out[name].append(line)
    return out


def _kernels(lines) -> Counter:
    """Kernels (thunks) among a computation's instructions, by kind."""
    kinds = Counter()
    for line in lines:
        m = re.search(r"= (?:\([^=]*\)|\S+) ([\w\-]+)\(", line)
        if not m or m.group(1) in _NOT_KERNELS:
            continue
        op = m.group(1)
        if op == "custom-call":
            op = re.search(r'custom_call_target="([^"]+)"', line).group(1)
        kinds[op] += 1
    return kinds


def lm_iteration_kernels(graph, config) -> tuple[Counter, int]:
    """Kernels in one LM iteration of the compiled single-graph solve: the top-level
    instructions of the largest while body (the LM loop; the solve sits in a
    conditional inside it, counted with it), and how many while loops are nested in
    it (scatter-adds under the classic emitters: ~5 kernels per scattered block)."""
    cfg, plan = _auto_plan(graph, config)
    n = graph.node_mask.shape[-1]
    if plan is not None:
        emitters = "classic" if plan.num_steps > optim_api._CLASSIC_EMITTER_STEPS else "fusion"
        if emitters == "classic" and plan.num_steps > optim_api._LONG_PLAN_STEPS:
            emitters = "long"
    else:
        emitters = "classic" if cfg.uses_dense(n) and not cfg.uses_tiny(n) else "fusion"
    hlo = optim_api._SOLVERS[False, emitters].lower(
        cfg, optim_api._graph_leaves(graph), plan).compile().as_text()
    comps = _computations(hlo)
    bodies = [re.search(r"body=%([\w.\-]+)", ln).group(1) for lines in comps.values()
              for ln in lines if " while(" in ln]
    body = max(bodies, key=lambda b: len(comps[b]))
    kinds = _kernels(comps[body])
    for line in comps[body]:  # the solve's branch of the conditional
        m = re.search(r"branch_computations=\{([^}]*)\}", line)
        if m:
            branch = max((b.strip().lstrip("%") for b in m.group(1).split(",")),
                         key=lambda b: len(comps[b]))
            kinds.update(_kernels(comps[branch]))
    nested = kinds.pop("while", 0) + sum(
        1 for line in comps[body] if " call(" in line and "while" in line)
    return kinds, nested


def _kernel_table(inputs, config) -> None:
    print("| input | kernels per LM iteration | of which fusions | dots | LAPACK calls | copies | nested while loops |")
    print("|---|---|---|---|---|---|---|")
    for name, graph, cfg in inputs:
        kinds, nested = lm_iteration_kernels(graph, cfg)
        lapack = sum(v for k, v in kinds.items() if k.startswith("lapack"))
        print(f"| {name} | {sum(kinds.values())} | {kinds['fusion']} | {kinds['dot']} "
              f"| {lapack} | {kinds['copy']} | {nested} |", flush=True)


def _iteration_slope(graph, config, rounds: int, inner: int = 20) -> str:
    """Hot solve times capped at 1, 2 and 3 LM iterations (and an empty call), taking
    turns: per-iteration cost (slope) against the rest of a call."""
    cfgs = [dataclasses.replace(config, max_iterations=k) for k in (1, 2, 3)]
    calls = [lambda c=c: optimize(graph, c, validate=False) for c in cfgs]
    empty = jax.jit(lambda x: x + 1.0)
    x = graph.poses.wxyz_xyz_logs
    calls.append(lambda: empty(x))
    for f in calls:
        jax.block_until_ready(f())
    t = [[] for _ in calls]
    for r in range(rounds):
        for k in list(range(len(calls)))[r % len(calls):] + list(range(len(calls)))[:r % len(calls)]:
            for _ in range(inner):
                t0 = time.perf_counter()
                jax.block_until_ready(calls[k]())
                t[k].append(time.perf_counter() - t0)
    med = [1e3 * statistics.median(v) for v in t]
    slope = (med[2] - med[0]) / 2
    return (f"| {med[0]:.3f} | {med[1]:.3f} | {med[2]:.3f} | {slope:.3f} | "
            f"{med[0] - slope:.3f} | {med[3]:.3f} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--files", action="store_true",
                        help="also parking-garage and sphere2500 (SE(3), target 2.0x)")
    parser.add_argument("--kernels", action="store_true",
                        help="only count the XLA kernels of one LM iteration per input")
    args = parser.parse_args(argv)
    config = OptimizerConfig()
    if args.kernels:
        g8 = random_room_graph(8, seed=0).graph
        tiny = OptimizerConfig(tiny_max_nodes=16)
        inputs = []
        for n in (8, 16, 32, 128):
            g = random_room_graph(n, seed=0).graph
            inputs.append((f"Sim(3) rooms {n}", g, config))
            if n <= 16:
                inputs.append((f"Sim(3) rooms {n}, tiny_max_nodes=16 (fusion emitters)", g, tiny))
        _kernel_table(inputs, config)
        print(f"\n- jax {jax.__version__}")
        return 0
    print(
        "| input | our solver | GTSAM iters | our iters | GTSAM ms | target ms "
        "| ours ms | 1 linearisation ms | 1 linear solve ms | empty call ms "
        "| pieces alone ms | pieces / target |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in (8, 32, 128):
        g = random_room_graph(n, seed=0).graph
        print(_measure(f"Sim(3) rooms {n}", g, None, args.rounds, 20, 1.5, config), flush=True)
    graphs = [random_room_graph(32, seed=1000 + k).graph for k in range(args.batch)]
    print(
        _measure(
            f"batch {args.batch} x 32 rooms, per graph", stack_graphs(graphs), graphs,
            args.rounds, 2, 1.0, config,
        ),
        flush=True,
    )
    if args.files:
        from pose_graph import DATA
        from lexisg_jax.io.g2o import read_g2o

        for fname in ("parking-garage.g2o", "sphere2500.g2o"):
            path = DATA / "se_sync_3d" / fname
            if not path.exists():
                print(f"| SE(3) {fname} | missing, skipped |")
                continue
            g = read_g2o(path)[0]
            print(_measure(f"SE(3) {fname}", g, None, args.rounds, 2, 2.0,
                           OptimizerConfig(mode="se3")), flush=True)
    print()
    print("Solve time against the LM iteration cap, Sim(3) rooms 8 (hot, ms):\n")
    print("| 1 iteration | 2 | 3 | per iteration | rest of a call | empty call |")
    print("|---|---|---|---|---|---|")
    print(_iteration_slope(random_room_graph(8, seed=0).graph, config, args.rounds), flush=True)
    print()
    print(
        f"- {_pinned.description()}, jax {jax.__version__}, float64; "
        f"load average at the end {os.getloadavg()[0]:.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
