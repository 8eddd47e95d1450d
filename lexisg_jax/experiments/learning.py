"""Learn per-edge-kind information weights by gradient descent through the solver.

The weights are ``w[kind, group]`` (log scale), ``kind`` an :class:`~lexisg_jax.graph.EdgeKind`
(transition, loop closure, odometry) and ``group`` the residual rows of translation,
rotation and log-scale: edge ``e``'s square-root information becomes
``diag(exp(w[kind_e, group(row)])) S_e`` (rows scaled; ``w = 0`` is the hand-set
default, the graph's own ``S``). A common offset of all weights leaves the optimum
unchanged (it only scales the cost), so only their differences matter.

The loss is the mean over the training scenes of the room-position ATE (after a
Sim(3) alignment) of the solved graphs, differentiated through the solve by the
implicit function theorem (:mod:`lexisg_jax.optim.implicit`; the LM iterations are
not unrolled). Gradient steps are taken with an optax optimiser (Adam by default).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError
from ..graph import RoomPoseGraph
from ..metrics.ate import ate
from ..optim import OptimizerConfig, optimize
from ..sim3 import Sim3
from .graphs import build_graphs
from .scene_batch import SceneBatch

__all__ = ["KINDS", "GROUPS", "LearnedWeights", "ate_loss", "learn_edge_weights", "scene_ate", "weighted"]

KINDS = ("transition", "loop_closure", "odometry")
GROUPS = ("translation", "rotation", "log_scale")
_ROW_GROUP = onp.array([0, 0, 0, 1, 1, 1, 2])


def weighted(graphs: RoomPoseGraph, log_weights: jax.Array) -> RoomPoseGraph:
    """``graphs`` (one or stacked) with every edge's square-root information rows scaled
    by ``exp(log_weights[kind, group])``; ``log_weights`` is ``(3, 3)``."""
    rows = jnp.exp(log_weights)[graphs.edges.kind][..., _ROW_GROUP]  # (..., E, 7)
    return jdc.replace(graphs, edges=jdc.replace(graphs.edges, sqrt_info=rows[..., None] * graphs.edges.sqrt_info))


def _ate_per_scene(log_weights, graphs, ground_truth, config):
    solved, _ = optimize(weighted(graphs, log_weights), config, validate=False)
    one = lambda gt, est, m: ate(Sim3(gt), Sim3(est), "sim3", m).rmse  # noqa: E731
    return jax.vmap(one)(ground_truth, solved.poses.wxyz_xyz_logs, graphs.node_mask)


def ate_loss(log_weights, graphs: RoomPoseGraph, ground_truth: jax.Array, config: OptimizerConfig):
    """Mean room-position ATE (m) of the stacked ``graphs`` solved with the weights."""
    return jnp.mean(_ate_per_scene(log_weights, graphs, ground_truth, config))


_loss_and_grad = jax.jit(jax.value_and_grad(ate_loss), static_argnums=(3,))
_per_scene = jax.jit(_ate_per_scene, static_argnums=(3,))


@dataclass(frozen=True)
class LearnedWeights:
    """What :func:`learn_edge_weights` returns."""

    log_weights: onp.ndarray
    """``(3, 3)`` learned log weights, rows :data:`KINDS`, columns :data:`GROUPS`."""
    loss_history: onp.ndarray
    """Training loss (mean ATE, m) before each step, and after the last."""

    def table(self):
        """The weights ``exp(w)`` as a kinds-by-groups table (DataFrame if pandas)."""
        w = onp.exp(self.log_weights)
        cols = {"kind": list(KINDS), **{g: w[:, k] for k, g in enumerate(GROUPS)}}
        try:
            import pandas as pd
        except ImportError:  # pragma: no cover
            return cols
        return pd.DataFrame(cols)


def scene_ate(scenes: SceneBatch, log_weights=None, config: OptimizerConfig | None = None) -> onp.ndarray:
    """Per-scene room-position ATE (m) of ``scenes`` solved with the weights (default 0:
    the hand-set information)."""
    config = OptimizerConfig() if config is None else config
    log_weights = jnp.zeros((3, 3)) if log_weights is None else jnp.asarray(log_weights)
    graphs = build_graphs(scenes)
    return onp.asarray(_per_scene(log_weights, graphs, scenes.ground_truth, config))


def learn_edge_weights(
    train: SceneBatch,
    config: OptimizerConfig | None = None,
    *,
    steps: int = 40,
    learning_rate: float = 0.1,
    optimizer=None,
    init=None,
    progress: bool = False,
) -> LearnedWeights:
    """Fit the ``(3, 3)`` log weights on the training scenes by ``steps`` optax steps
    (``optax.adam(learning_rate)`` unless ``optimizer`` is given), from ``init``
    (default zeros: the hand-set information)."""
    import optax
    from tqdm.auto import tqdm

    if not isinstance(train, SceneBatch) or not bool(onp.all(onp.asarray(train.has_ground_truth))):
        raise LexisgError("train: a SceneBatch with ground truth for every scene")
    config = OptimizerConfig() if config is None else config
    opt = optax.adam(learning_rate) if optimizer is None else optimizer
    w = jnp.zeros((3, 3)) if init is None else jnp.asarray(init, float)
    graphs = build_graphs(train)
    state = opt.init(w)
    history = []
    for _ in tqdm(range(steps), desc="weights", disable=not progress):
        loss, g = _loss_and_grad(w, graphs, train.ground_truth, config)
        if not bool(jnp.all(jnp.isfinite(g))):
            raise LexisgError("log_weights: non-finite gradient (a solve did not converge)")
        history.append(float(loss))
        updates, state = opt.update(g, state, w)
        w = optax.apply_updates(w, updates)
    history.append(float(_loss_and_grad(w, graphs, train.ground_truth, config)[0]))
    return LearnedWeights(log_weights=onp.asarray(w), loss_history=onp.asarray(history))
