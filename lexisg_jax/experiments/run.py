"""Solve and score a :class:`~lexisg_jax.experiments.scenes.SceneBatch` in one compiled
call, and sweep its settings with ``jax.vmap``.

:class:`Knobs` are the swept settings, all pytree leaves (so a sweep is a ``vmap``
over stacked knobs, one compile for the whole grid):

``noise_scale``
    Multiplies every measurement's noise (and the standard deviations its square-root
    information is built from); simulated scenes only. The initial guess is the
    re-drawn transitions chained from the anchor, as in
    :func:`~lexisg_jax.random_graphs.random_room_graph`.
``robust_scale``
    The robust loss's threshold ``k`` (whitened units). Huber and Cauchy satisfy
    ``rho_k(x) = k^2 rho_1(x / k)``, so the cost with scale ``k`` is ``k^2`` times the
    cost with scale 1 and square-root information ``S / k``: the same minimiser. The
    sweep solves that form (scale 1, ``S / k``) and reports costs times ``k^2``; its
    iteration counts can differ a little from ``OptimizerConfig(robust_scale=k)``
    (LM's damping is not scale invariant). Needs ``config.robust_loss``.
``fusion``
    :class:`~lexisg_jax.rooms.transition_edges.EdgeFusionParams`, or ``None``: with them every
    edge's measurement and square-root information are the robust fusion of its ``P``
    pair estimates (:func:`~lexisg_jax.rooms.transition_edges.fuse_sim3`); simulated scenes.
``hysteresis``
    :class:`~lexisg_jax.rooms.hysteresis.HysteresisParams` replayed over the stored cue
    scores, or ``None``.

What comes back (:class:`Scores`, one entry per scene, or per grid point and scene):
the room-position ATE after a Sim(3) alignment to ground truth (and of the initial
guess), the initial and final costs, LM iterations, convergence and status, and, with
hysteresis, the number of detected room changes and their precision and recall
against the true boundaries (a detection counts when a true boundary lies within
``tolerance`` frames, and a true boundary is found when a detection does).
"""

from __future__ import annotations

import dataclasses
import itertools
from functools import partial
from typing import Mapping, Sequence

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError
from ..rooms.hysteresis import hysteresis_params, run_hysteresis
from ..metrics.ate import ate
from ..optim import OptimizerConfig, optimize
from ..sim3 import Sim3
from ..rooms.transition_edges import EdgeFusionParams
from .graphs import Knobs, build_graphs
from .scene_batch import SceneBatch

__all__ = ["Scores", "grid", "solve_and_score"]


@jdc.pytree_dataclass
class Scores:
    """Per-scene results (leading axes: grid points if swept, then scenes)."""

    ate_rmse: jax.Array
    """Room-position ATE (m) of the solved poses after a Sim(3) alignment."""
    ate_initial: jax.Array
    """The same for the initial guess."""
    ate_valid: jax.Array
    """bool: ground truth known and the alignment well posed."""
    initial_cost: jax.Array
    final_cost: jax.Array
    iterations: jax.Array
    converged: jax.Array
    status: jax.Array
    num_rooms: jax.Array
    detected_changes: jax.Array
    """Room changes the hysteresis triggered (-1 without hysteresis)."""
    true_changes: jax.Array
    boundary_precision: jax.Array
    boundary_recall: jax.Array


def _boundary_scores(triggers, num_frames, boundaries, tolerance: int):
    t = jnp.arange(triggers.shape[0])
    det = triggers & (t + 1 < num_frames)  # a trigger at t: frame t + 1 starts a room
    true = boundaries >= 0
    close = jnp.abs((t[:, None] + 1) - boundaries[None, :]) <= tolerance
    close = close & det[:, None] & true[None, :]
    n_det = jnp.sum(det)
    n_true = jnp.sum(true)
    precision = jnp.sum(jnp.any(close, axis=1)) / jnp.maximum(n_det, 1)
    recall = jnp.sum(jnp.any(close, axis=0)) / jnp.maximum(n_true, 1)
    precision = jnp.where(n_det > 0, precision, 1.0)
    recall = jnp.where(n_true > 0, recall, 1.0)
    return n_det.astype(jnp.int32), n_true.astype(jnp.int32), precision, recall


def _score(scenes: SceneBatch, knobs: Knobs, config: OptimizerConfig, tolerance: int) -> Scores:
    graphs = build_graphs(scenes, knobs)
    solved, info = optimize(graphs, config, validate=False)
    k2 = jnp.asarray(knobs.robust_scale, graphs.poses.wxyz_xyz_logs.dtype) ** 2

    def one_ate(gt, est, mask):
        return ate(Sim3(gt), Sim3(est), "sim3", mask)

    mask = graphs.node_mask
    final = jax.vmap(one_ate)(scenes.ground_truth, solved.poses.wxyz_xyz_logs, mask)
    initial = jax.vmap(one_ate)(scenes.ground_truth, graphs.poses.wxyz_xyz_logs, mask)
    s = scenes.num_rooms.shape[0]
    if knobs.hysteresis is None:
        minus = jnp.full((s,), -1, jnp.int32)
        nan = jnp.full((s,), jnp.nan, final.rmse.dtype)
        hyst = (minus, minus, nan, nan)
    else:
        _, trig = jax.vmap(lambda sc: run_hysteresis(sc, knobs.hysteresis))(scenes.cue_scores)
        hyst = jax.vmap(partial(_boundary_scores, tolerance=tolerance))(
            trig, scenes.num_frames, scenes.boundaries
        )
    return Scores(
        ate_rmse=final.rmse, ate_initial=initial.rmse,
        ate_valid=final.valid & scenes.has_ground_truth,
        initial_cost=info.initial_cost * k2, final_cost=info.final_cost * k2,
        iterations=info.iterations, converged=info.converged, status=info.status,
        num_rooms=scenes.num_rooms, detected_changes=hyst[0], true_changes=hyst[1],
        boundary_precision=hyst[2], boundary_recall=hyst[3],
    )


def _prepare(scenes: SceneBatch, knobs: Knobs, config: OptimizerConfig | None) -> OptimizerConfig:
    config = OptimizerConfig() if config is None else config
    if not isinstance(scenes, SceneBatch):
        raise LexisgError("scenes: expected a SceneBatch (make_scenes, scenes_from_graphs)")
    if not scenes.simulated:
        if knobs.fusion is not None:
            raise LexisgError("knobs.fusion: file scenes have no pair estimates to fuse")
        if not onp.all(onp.asarray(knobs.noise_scale) == 1.0):
            raise LexisgError("knobs.noise_scale: file scenes cannot re-draw their noise")
        if knobs.hysteresis is not None:
            raise LexisgError("knobs.hysteresis: file scenes have no cue scores")
    scale = onp.asarray(knobs.robust_scale)
    if not onp.all(scale > 0):
        raise LexisgError("knobs.robust_scale: must be positive")
    if not onp.all(scale == 1.0) and config.robust_loss is None:
        raise LexisgError("knobs.robust_scale: set config.robust_loss ('huber' or 'cauchy') to sweep it")
    if not onp.all(onp.asarray(knobs.noise_scale) > 0):
        raise LexisgError("knobs.noise_scale: must be positive")
    if config.robust_loss is not None:
        config = dataclasses.replace(config, robust_scale=1.0)
    return config


@partial(jax.jit, static_argnums=(2, 3))
def _score_jit(scenes, knobs, config, tolerance):
    return _score(scenes, knobs, config, tolerance)


@partial(jax.jit, static_argnums=(2, 3))
def _sweep_jit(scenes, knobs, config, tolerance):
    return jax.vmap(lambda k: _score(scenes, k, config, tolerance))(knobs)


def solve_and_score(
    scenes: SceneBatch,
    config: OptimizerConfig | None = None,
    knobs: Knobs | None = None,
    *,
    tolerance: int = 10,
) -> Scores:
    """Build, solve and score every scene in one compiled call (see the module docstring).

    ``config.robust_scale`` is replaced by ``knobs.robust_scale`` (default 1).
    """
    knobs = Knobs() if knobs is None else knobs
    config = _prepare(scenes, knobs, config)
    return _score_jit(scenes, knobs, config, int(tolerance))


def grid(
    noise_scale: Sequence[float] = (1.0,),
    robust_scale: Sequence[float] = (1.0,),
    fusion: Mapping[str, Sequence[float]] | None = None,
    hysteresis: Mapping[str, Sequence[float]] | None = None,
) -> tuple[Knobs, list[dict]]:
    """The Cartesian product of the given values as stacked :class:`Knobs`, with one
    dict of the swept values per grid point (the table's setting columns).

    ``fusion`` maps float fields of :class:`EdgeFusionParams` to values (e.g.
    ``{"outlier_cutoff": [3, 5, 8]}``); ``hysteresis`` maps arguments of
    :func:`~lexisg_jax.rooms.hysteresis.hysteresis_params` to values (``threshold``,
    ``release``, ``persistence``, ``decay``, ``min_room_length``).
    """
    axes: list[tuple[str, Sequence]] = [("noise_scale", noise_scale), ("robust_scale", robust_scale)]
    axes += [(f"fusion.{k}", v) for k, v in (fusion or {}).items()]
    axes += [(f"hysteresis.{k}", v) for k, v in (hysteresis or {}).items()]
    names = [a for a, _ in axes]
    points = [dict(zip(names, combo)) for combo in itertools.product(*[list(v) for _, v in axes])]
    if not points:
        raise LexisgError("grid: an axis has no values")
    col = lambda name: onp.asarray([p[name] for p in points])  # noqa: E731
    fusion_params = None
    if fusion is not None:
        fields = {f.name for f in dataclasses.fields(EdgeFusionParams)}
        for k in fusion:
            if k not in fields:
                raise LexisgError(f"fusion.{k}: not a field of EdgeFusionParams")
        fusion_params = EdgeFusionParams(**{k: jnp.asarray(col(f"fusion.{k}"), float) for k in fusion})
        # fields not swept: broadcast the defaults to the grid
        fusion_params = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(points),)), fusion_params)
    hyst = None
    if hysteresis is not None:
        kwargs = {k: col(f"hysteresis.{k}") for k in hysteresis}
        if "min_room_length" in kwargs:
            kwargs["min_room_length"] = kwargs["min_room_length"].astype(int)
        kwargs.setdefault("threshold", onp.full(len(points), 0.5))
        hyst = hysteresis_params(**kwargs)
        hyst = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(points),)), hyst)
    knobs = Knobs(
        noise_scale=jnp.asarray(col("noise_scale"), float),
        robust_scale=jnp.asarray(col("robust_scale"), float),
        fusion=fusion_params, hysteresis=hyst,
    )
    return knobs, points
