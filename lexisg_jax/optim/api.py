"""Public entry points: :func:`optimize` and :func:`cost`.

Example
-------
>>> from lexisg_jax.random_graphs import random_room_graph
>>> from lexisg_jax.optim import optimize, OptimizerConfig
>>> graph = random_room_graph(16, seed=0).graph
>>> solved, info = optimize(graph, OptimizerConfig(robust_loss="huber", robust_scale=3.0))
>>> bool(info.converged)
True

Gauge: the anchor room is held exactly at its input pose (an infinitely tight prior);
only the other live rooms move. Stacked graphs (a leading batch axis on every
leaf, e.g. from ``lexisg_jax.graph.stack_graphs``) are solved in one vmapped,
compiled call. Gradients of any function of the solved poses with respect to
``graph.edges.measured``, ``graph.edges.sqrt_info`` and ``graph.poses`` come from
the implicit function theorem (:mod:`lexisg_jax.optim.implicit`).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from functools import partial

import jax
import numpy as onp

from ..errors import LexisgError
from ..graph import RoomEdges, RoomPoseGraph
from ..sim3 import Sim3
from ..validation import is_traced
from .checks import check_optimizable, structure_arrays
from .config import OptimizeInfo, OptimizerConfig, block_size
from .identity_cache import IdentityCache
from .implicit import solve_differentiable
from .residuals import graph_cost
from .sparse_cholesky import BatchPlan, SparsePlan, plan_batch, plan_sparse

__all__ = ["optimize", "cost", "sparse_plan", "batch_plan"]

_PLAN_CACHE: "OrderedDict[bytes, SparsePlan]" = OrderedDict()
_PLAN_CACHE_SIZE = 16


def _is_batched(graph: RoomPoseGraph) -> bool:
    return graph.poses.wxyz_xyz_logs.ndim == 3


def _graph_leaves(graph: RoomPoseGraph) -> tuple:
    """The graph's nine arrays, read by attribute: the compiled solvers take these
    instead of the graph, because jax's flattening of the nested dataclasses (on every
    call, for the jit's arguments) costs up to ~10 us of a ~0.4 ms 8-room solve."""
    e = graph.edges
    return (graph.poses.wxyz_xyz_logs, graph.node_mask, graph.anchor, e.i, e.j, e.kind,
            e.measured.wxyz_xyz_logs, e.sqrt_info, e.valid)


def _graph_of(leaves: tuple) -> RoomPoseGraph:
    """Inverse of :func:`_graph_leaves`."""
    poses, mask, anchor, i, j, kind, measured, sqrt_info, valid = leaves
    edges = RoomEdges(i=i, j=j, kind=kind, measured=Sim3(measured), sqrt_info=sqrt_info,
                      valid=valid)
    return RoomPoseGraph(poses=Sim3(poses), node_mask=mask, anchor=anchor, edges=edges)


def _any_tracer(leaves: tuple) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in leaves)


def _solve_one_impl(config: OptimizerConfig, leaves: tuple, plan, init_plan=None):
    return solve_differentiable(config, _graph_of(leaves), plan, False, init_plan)


def _solve_batch_impl(config: OptimizerConfig, leaves: tuple, plan, init_plan=None):
    graph = _graph_of(leaves)
    # A BatchPlan covers the whole stack and stays unbatched; a stacked SparsePlan
    # is mapped with the graphs.
    axes = None if isinstance(plan, BatchPlan) else 0
    return jax.vmap(
        lambda g, p: solve_differentiable(config, g, p, True), in_axes=(0, axes)
    )(graph, plan)


# Programs with a long sparse plan hold hundreds of small gather/scatter/copy
# kernels (~13 per factorisation step); XLA's CPU fusion emitters (MLIR) take
# ~30 ms to compile each, its classic emitters about half that (parking-garage:
# compile 19 -> 9 s). Their code is 5-25 % slower (median warm solve, same
# process: 32 rooms 1.06 vs 1.17 ms, 128 rooms 5.36 vs 5.61, 512 rooms 26.8 vs 33.5),
# so only plans of more than _CLASSIC_EMITTER_STEPS steps use them (smallGrid3D's
# 16 steps, 512 rooms, the large g2o files). With the default emitters a program of
# s steps compiles in roughly 6 + 0.6 s per step here: 128 rooms (13 steps) 14-16.5 s,
# smallGrid3D (16 steps) 15-19 s in benchmark runs, too close to the 20 s target.
_SPARSE_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_CLASSIC_EMITTER_STEPS = 13
# The longest plans (parking-garage 44 steps, sphere2500 52) are compiled at LLVM
# optimisation level 1: compile CPU 18.1 -> 12.8 s and 18.9 -> 14.4 s with warm solves
# as fast (581 vs 561 ms, 1319 vs 1077 ms; pinned, same process). Shorter plans lose
# by it (512 rooms, 25 steps: 39.6 -> 44.8 ms; the 256 x 32 batch, 19 steps: 517 ->
# 694 ms), so they keep the default level.
_LONG_PLAN_COMPILER_OPTIONS = dict(_SPARSE_COMPILER_OPTIONS, xla_backend_optimization_level=1)
_LONG_PLAN_STEPS = 32
_EMITTER_OPTIONS = {"fusion": None, "classic": _SPARSE_COMPILER_OPTIONS,
                    "long": _LONG_PLAN_COMPILER_OPTIONS}

# (batched, emitters) -> compiled entry point
_SOLVERS = {
    (batched, emitters): jax.jit(
        _solve_batch_impl if batched else _solve_one_impl,
        static_argnums=(0,),
        compiler_options=options,
    )
    for batched in (False, True)
    for emitters, options in _EMITTER_OPTIONS.items()
}


def _structure_key(graph: RoomPoseGraph, block: int) -> bytes:
    h = hashlib.blake2b(digest_size=20)
    h.update(bytes([block]))
    for x in structure_arrays(graph):
        a = onp.asarray(x)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.digest()


# The last few (structure arrays, block) -> plan lookups by object identity
# (:mod:`identity_cache`): skips copying and hashing the index arrays (~45 us of a
# ~1 ms 32-room solve).
_IDENTITY_CACHE = IdentityCache(_PLAN_CACHE_SIZE)


def _plan_of(graph: RoomPoseGraph, block: int, batch: bool = False) -> SparsePlan | BatchPlan:
    """The (cached) sparse plan of ``graph``'s structure with ``block x block`` blocks:
    looked up by identity, then by content, made if new; ``batch``: the one
    block-diagonal plan of a stack (:func:`batch_plan`)."""
    arrays = structure_arrays(graph)
    tag = ("batch", block) if batch else block
    plan = _IDENTITY_CACHE.get(tag, arrays)
    if plan is None:
        make = plan_batch if batch else plan_sparse
        key = (b"batch" if batch else b"") + _structure_key(graph, block)
        plan = _cached(key, lambda: make(graph, block))
        _IDENTITY_CACHE.put(tag, arrays, plan)
    return plan


def sparse_plan(graph: RoomPoseGraph, config: OptimizerConfig | None = None) -> SparsePlan:
    """The sparse-Cholesky plan of ``graph``'s structure (host side, cached).

    :func:`optimize` makes it itself when it can see the graph's structure (edge
    indices and validity, node mask, anchor) on the host, which includes transforms
    that trace only poses, measurements or weights; when the structure itself is
    traced (the graph is an argument of your ``jax.jit``/``jax.vmap``) it cannot, so
    make the plan once outside and pass it: ``optimize(g, config, plan=sparse_plan(g0,
    config))`` for any ``g`` with ``g0``'s edges, node mask and anchor (a stacked
    graph gives a stacked plan, for ``vmap``). The structure is ordered by nested
    dissection; see :mod:`lexisg_jax.optim.sparse_cholesky`.
    """
    config = OptimizerConfig() if config is None else config
    return _plan_of(graph, block_size(config))


def _cached(key: bytes, make):
    """``_PLAN_CACHE[key]``, made by ``make()`` if absent (least recently used out)."""
    plan = _PLAN_CACHE.get(key)
    if plan is None:
        plan = make()
        _PLAN_CACHE[key] = plan
        while len(_PLAN_CACHE) > _PLAN_CACHE_SIZE:
            _PLAN_CACHE.popitem(last=False)
    else:
        _PLAN_CACHE.move_to_end(key)
    return plan


def batch_plan(graph: RoomPoseGraph, config: OptimizerConfig | None = None) -> BatchPlan:
    """One sparse-Cholesky plan for a *stacked* graph solved as one block-diagonal
    system (host side, cached): what :func:`optimize` uses for stacked graphs above
    ``batch_dense_max_dof``. Under a ``jax.vmap`` of your own over the graphs, pass it
    unbatched (``in_axes=None``): ``jax.vmap(lambda g: optimize(g, config,
    plan=bp))(stacked)`` with ``bp = batch_plan(stacked, config)``; the vmapped batch
    must be exactly the planned graphs, in that order.
    """
    config = OptimizerConfig() if config is None else config
    if not _is_batched(graph):
        raise LexisgError("graph: batch_plan needs a stacked graph (use sparse_plan for one)")
    return _plan_of(graph, block_size(config), batch=True)


def _auto_plan(graph: RoomPoseGraph, config: OptimizerConfig, plan=None,
               structure_known: bool | None = None):
    """The config and plan :func:`optimize` solves ``graph`` with: the batch config for
    a stack, and (if none is given) the plan ``"auto"`` asks for, made when the
    structure is on the host. Planning needs only the structure: under a transform
    that traces poses or measurements but not the edges' indices (``jax.grad``) it works."""
    batched = _is_batched(graph)
    if structure_known is None:
        structure_known = not is_traced(*structure_arrays(graph))
    if batched:
        config = config.for_batch(plannable=plan is not None or structure_known)
    if plan is None and structure_known and config.wants_sparse(graph.node_mask.shape[-1]):
        plan = batch_plan(graph, config) if batched else sparse_plan(graph, config)
    return config, plan


def _validate(graph: RoomPoseGraph, traced: bool | None = None) -> None:
    """Host-side checks of an untraced graph (every graph of a stack); skipped when any
    of its arrays is a tracer (under ``jit``/``vmap``/``grad`` there are no values to
    check). ``traced``: that answer where the caller has it already."""
    if is_traced(graph) if traced is None else traced:
        return
    if _is_batched(graph):
        for k in range(graph.poses.wxyz_xyz_logs.shape[0]):
            # slices are new arrays every call: checked, not remembered
            check_optimizable(jax.tree_util.tree_map(lambda x: x[k], graph), remember=False)
    else:
        check_optimizable(graph)


def optimize(
    graph: RoomPoseGraph,
    config: OptimizerConfig | None = None,
    *,
    validate: bool = True,
    plan: SparsePlan | BatchPlan | None = None,
) -> tuple[RoomPoseGraph, OptimizeInfo]:
    """Solve the room pose graph by Levenberg-Marquardt; return ``(graph, info)``.

    Parameters
    ----------
    graph
        One graph, or a stack of graphs with a leading batch axis (solved by
        ``jax.vmap`` in one compiled call per shape and config).
    config
        :class:`OptimizerConfig`; default settings if ``None``.
    validate
        Check the input on the host first (``lexisg_jax.validation`` plus a
        connectivity check) and raise :class:`~lexisg_jax.errors.LexisgError` on
        bad input. Skipped automatically when called under a jax transform (the
        values are tracers then); pass ``False`` to skip it for inputs already
        checked.
    plan
        A :func:`sparse_plan` of the graph's structure (or a :func:`batch_plan` of a
        stack), to use sparse Cholesky when that structure is traced. Otherwise
        ``optimize`` plans (and caches) by itself when ``config`` asks for sparse
        solves (``"auto"`` above ``dense_max_dof``, or ``batch_dense_max_dof`` for a
        stack). A batch plan given with one graph or another stack size is a
        :class:`~lexisg_jax.errors.LexisgError`.

    Returns
    -------
    graph
        The input graph with solved ``poses`` (anchor and padded nodes unchanged).
    info
        :class:`OptimizeInfo` (per graph when batched). Never raises inside jit:
        check ``info.converged`` / ``info.status``.
    """
    config = OptimizerConfig() if config is None else config
    # Each look at the leaves costs a few microseconds (a warm 8-room solve takes about
    # 0.4 ms): the structure is only looked at when something is traced.
    leaves = _graph_leaves(graph)
    traced = _any_tracer(leaves)
    structure_known = not (traced and is_traced(*structure_arrays(graph)))
    if validate:
        _validate(graph, traced)
    batched = _is_batched(graph)
    if isinstance(plan, BatchPlan) and not traced:
        stack = graph.node_mask.shape[0] if batched else 1
        if not batched or plan.num_graphs != stack:
            raise LexisgError(
                f"plan: a BatchPlan made for a stack of {plan.num_graphs} graphs, given "
                + (f"a stack of {stack}" if batched else "one graph (use sparse_plan)")
            )
    config, plan = _auto_plan(graph, config, plan, structure_known)
    n = graph.node_mask.shape[-1]
    if plan is not None and (plan.num_nodes != n or plan.block != block_size(config)):
        raise LexisgError(
            f"plan: made for {plan.num_nodes} node slots of {plan.block} dof, the graph has "
            f"{n} slots of {block_size(config)} dof"
        )
    # Dense single-graph programs use the classic emitters: compile CPU time 27-40 %
    # lower (64 slots, the mapper's graph: 9.2 -> 6.8 s) for about the same run time
    # (64 slots: median 20.2 vs 17.9 ms per solve). At most ``tiny_max_nodes`` slots
    # (opt-in) keep the fusion emitters, which emit a scatter-add as one kernel where
    # the classic ones loop over the blocks (8 and 16 rooms: 3-8 % faster warm solves
    # for ~2 s more compile per program; see ``OptimizerConfig.tiny_max_nodes``).
    # Compiler options exist only on a top-level jit: under a transform of the caller's
    # (traced graph) the caller's compilation applies.
    if traced:
        classic = False
    elif plan is not None:
        classic = plan.num_steps > _CLASSIC_EMITTER_STEPS
    else:
        classic = not batched and config.uses_dense(n) and not config.uses_tiny(n)
    emitters = "classic" if classic else "fusion"
    if classic and plan is not None and plan.num_steps > _LONG_PLAN_STEPS:
        emitters = "long"
    init_plan = None
    if config.init == "chordal" and not batched and plan is not None and structure_known:
        # the start's 3x3-block solves are sparse too
        init_plan = _plan_of(graph, 3)
    args = (config, leaves, plan) if init_plan is None else (config, leaves, plan, init_plan)
    params, info = _SOLVERS[batched, emitters](*args)
    solved = RoomPoseGraph(
        poses=Sim3(params), node_mask=graph.node_mask, anchor=graph.anchor, edges=graph.edges
    )
    return solved, info


@partial(jax.jit, static_argnums=(1,))
def _cost(graph: RoomPoseGraph, config: OptimizerConfig) -> jax.Array:
    fn = lambda g: graph_cost(g.poses.wxyz_xyz_logs, g, config)
    if _is_batched(graph):
        return jax.vmap(fn)(graph)
    return fn(graph)


def cost(graph: RoomPoseGraph, config: OptimizerConfig | None = None) -> jax.Array:
    """Cost ``sum_e 0.5 rho(|S_e Log(Z_e^-1 T_i^-1 T_j)|^2)`` at the graph's poses.

    Uses the robust loss of ``config`` (none by default); per graph when batched.
    """
    config = OptimizerConfig() if config is None else config
    return _cost(graph, config)


