"""Sweep results as arrays and as a tidy table (one row per grid point and scene)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as onp

from ..optim import OptimizerConfig
from .run import Scores, _prepare, _sweep_jit, grid
from .scene_batch import SceneBatch

__all__ = ["SweepResult", "scores_table", "sweep"]

_METRICS = [f.name for f in fields(Scores)]
_HYSTERESIS = ("detected_changes", "true_changes", "boundary_precision", "boundary_recall")
#: metrics where larger is better (their "worst" is the smallest)
_HIGHER_BETTER = ("ate_valid", "converged", "boundary_precision", "boundary_recall")


def _metrics(scores: Scores) -> list[str]:
    """The metrics that were measured (the hysteresis ones only when it was replayed)."""
    ran = bool(onp.any(onp.asarray(scores.detected_changes) >= 0))
    return [k for k in _METRICS if ran or k not in _HYSTERESIS]


def _frame(columns: dict):
    """A pandas DataFrame when pandas is installed, else the dict of columns."""
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - pandas is optional
        return columns
    return pd.DataFrame(columns)


def scores_table(scores: Scores, seeds=None):
    """One row per scene of unswept :class:`Scores` (DataFrame, or dict of columns)."""
    cols = {"scene": onp.arange(onp.asarray(scores.ate_rmse).shape[0])}
    if seeds is not None:
        cols["seed"] = onp.asarray(seeds)
    cols.update({k: onp.asarray(getattr(scores, k)) for k in _metrics(scores)})
    return _frame(cols)


@dataclass(frozen=True)
class SweepResult:
    """What :func:`~lexisg_jax.experiments.sweep` returns."""

    scores: Scores
    """Arrays ``(G, S)``: grid points by scenes."""
    settings: list
    """``G`` dicts, the swept values of each grid point."""
    seeds: onp.ndarray
    """``(S,)`` scene seeds."""

    def table(self):
        """Tidy table: a row per (grid point, scene), setting columns then metrics."""
        g, s = onp.asarray(self.scores.ate_rmse).shape
        cols = {name: onp.repeat([p[name] for p in self.settings], s) for name in self.settings[0]}
        cols["scene"] = onp.tile(onp.arange(s), g)
        cols["seed"] = onp.tile(self.seeds, g)
        for k in _metrics(self.scores):
            cols[k] = onp.asarray(getattr(self.scores, k)).reshape(-1)
        return _frame(cols)

    def summary(self, metric: str = "ate_rmse"):
        """Per grid point: mean, standard deviation and worst of ``metric`` over the
        scenes (the largest; the smallest for precision, recall and flags), and the
        fraction converged."""
        v = onp.asarray(getattr(self.scores, metric), float)
        cols = {name: onp.asarray([p[name] for p in self.settings]) for name in self.settings[0]}
        cols[f"{metric}_mean"] = v.mean(axis=1)
        cols[f"{metric}_std"] = v.std(axis=1)
        cols[f"{metric}_worst"] = v.min(axis=1) if metric in _HIGHER_BETTER else v.max(axis=1)
        cols["converged"] = onp.asarray(self.scores.converged).mean(axis=1)
        return _frame(cols)


def sweep(
    scenes: SceneBatch,
    config: OptimizerConfig | None = None,
    *,
    tolerance: int = 10,
    **axes,
):
    """Solve and score every scene at every point of ``grid(**axes)`` in one compiled,
    vmapped call; returns :class:`~lexisg_jax.experiments.table.SweepResult` (arrays
    ``(G, S)`` and ``.table()``)."""
    knobs, points = grid(**axes)
    config = _prepare(scenes, knobs, config)
    scores = _sweep_jit(scenes, knobs, config, int(tolerance))
    return SweepResult(scores=scores, settings=points, seeds=onp.asarray(scenes.seeds))
