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

from functools import partial

import jax

from ..graph import RoomPoseGraph
from ..sim3 import Sim3
from ..validation import is_traced
from .checks import check_optimizable
from .config import OptimizeInfo, OptimizerConfig
from .implicit import solve_differentiable
from .residuals import graph_cost

__all__ = ["optimize", "cost"]


def _is_batched(graph: RoomPoseGraph) -> bool:
    return graph.poses.wxyz_xyz_logs.ndim == 3


@partial(jax.jit, static_argnums=(0,))
def _solve_one(config: OptimizerConfig, graph: RoomPoseGraph):
    return solve_differentiable(config, graph)


@partial(jax.jit, static_argnums=(0,))
def _solve_batch(config: OptimizerConfig, graph: RoomPoseGraph):
    return jax.vmap(lambda g: solve_differentiable(config, g))(graph)


def _validate(graph: RoomPoseGraph) -> None:
    if is_traced(graph):
        return
    if _is_batched(graph):
        for k in range(graph.poses.wxyz_xyz_logs.shape[0]):
            check_optimizable(jax.tree_util.tree_map(lambda x: x[k], graph))
    else:
        check_optimizable(graph)


def optimize(
    graph: RoomPoseGraph,
    config: OptimizerConfig | None = None,
    *,
    validate: bool = True,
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

    Returns
    -------
    graph
        The input graph with solved ``poses`` (anchor and padded nodes unchanged).
    info
        :class:`OptimizeInfo` (per graph when batched). Never raises inside jit:
        check ``info.converged`` / ``info.status``.
    """
    config = OptimizerConfig() if config is None else config
    if validate:
        _validate(graph)
    solve = _solve_batch if _is_batched(graph) else _solve_one
    params, info = solve(config, graph)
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


