"""``lexisg optimize``: optimise a pose-graph file (g2o SE(3) or LEXISG Sim(3) text)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from .common import EXIT_OK, UserError, _print


def cmd_optimize(args: argparse.Namespace) -> int:
    import jax

    from ..optim import OptimizerConfig, cost, optimize

    src = Path(args.input)
    if not src.is_file():
        raise UserError(f"{src}: no such file")
    if args.output is not None and args.out is not None and args.output != args.out:
        raise UserError("give the output file once (positional or --out)")
    args.output = args.output or args.out
    if args.output is None:
        raise UserError("no output file: pass --out FILE")
    if Path(args.output).is_dir():
        raise UserError(f"--out {args.output}: is a folder, expected a file name")
    first = ""
    with open(src, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.strip() and not line.lstrip().startswith("#"):
                first = line.split()[0]
                break
    robust = None if args.robust == "none" else args.robust
    if not args.robust_scale > 0:
        raise UserError(f"--robust-scale {args.robust_scale}: must be positive")
    if first == "LEXISG_SIM3_GRAPH":
        from ..io import sim3_text as fmt

        read, write, mode = fmt.read_sim3_graph, fmt.write_sim3_graph, "sim3"
    else:
        from ..io import g2o as fmt

        read, write, mode = fmt.read_g2o, fmt.write_g2o, "se3"
    if args.certify and mode != "se3":
        raise UserError("--certify: only for SE(3) graphs (g2o files)")
    parsed = read(src)
    graph, ids = (parsed[0], parsed[1]) if isinstance(parsed, tuple) else (parsed.graph, getattr(parsed, "ids", None))
    config = OptimizerConfig(mode=mode, robust_loss=robust, robust_scale=args.robust_scale,
                             max_iterations=args.max_iterations, init=args.init)
    before = float(cost(graph, config))
    t0 = time.perf_counter()
    solved, info = jax.block_until_ready(optimize(graph, config))  # time to the answer
    seconds = time.perf_counter() - t0
    after = float(cost(solved, config))
    write(args.output, solved, ids) if ids is not None else write(args.output, solved)
    _print(f"{src.name}: {mode.upper()} graph, cost before {before:.6g}, after {after:.10g} "
           f"({int(info.iterations)} iterations, {'converged' if bool(info.converged) else 'not converged'}, {seconds:.2f} s)")
    if args.certify:
        from ..optim import certify
        from ..optim.certificate import _DENSE_MAX_NODES

        # One certificate per solve. Where Q fits densely it carries the staircase's
        # bound, which costs nothing more where the answer is certified.
        staircase = int(jax.numpy.sum(graph.node_mask)) <= _DENSE_MAX_NODES
        t0 = time.perf_counter()
        cert = jax.block_until_ready(
            certify(graph, solved, bound="staircase" if staircase else "dual"))
        _print(f"certificate: {'certified global optimum' if bool(cert.certified) else 'NOT certified'}"
               f" (min eigenvalue {float(cert.min_eigenvalue):.3e}, off the null space "
               f"{float(cert.eigengap):.3e}, tolerance {float(cert.eta):.1e}); SE-Sync objective "
               f"{float(cert.objective):.10g} (at the solution {float(cert.objective_at_solution):.10g}), "
               f"{time.perf_counter() - t0:.2f} s")
        if not bool(cert.certified):
            _print_bound(cert, staircase)
    _print(f"wrote {args.output}")
    return EXIT_OK


def _print_bound(cert, staircase: bool) -> None:
    """The proven lower bound on the global optimum of an uncertified answer: the SDP
    value by the Riemannian staircase where ``Q`` fits densely (``staircase``), else the
    dual bound."""
    how = "dual bound of the certificate matrix"
    if staircase:
        how = (f"SDP value by the Riemannian staircase at rank {int(cert.sdp_rank)}, "
               + ("the SDP optimum" if bool(cert.sdp_certified) else "not at the SDP optimum"))
    _print(f"proven lower bound on the global optimum of the SE-Sync objective "
           f"{float(cert.lower_bound):.10g} ({how}); the solution's objective is "
           f"{float(cert.gap):.3e} relative above it")
