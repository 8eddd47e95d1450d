"""Batched experiments over many scenes: generate or read scenes, stack them in
capacity buckets, solve and score them in one compiled call, sweep settings with
``jax.vmap``, shard the batch over devices and learn edge weights through the solver.

>>> from lexisg_jax import experiments as ex
>>> scenes = ex.make_scenes(64, progress=False)                  # doctest: +SKIP
>>> ex.sweep(scenes, noise_scale=[0.5, 1, 2]).table()            # doctest: +SKIP
"""

from .run import Knobs, Scores, build_graphs, grid, solve_and_score, sweep
from .scenes import SceneBatch, make_scenes, scenes_from_g2o, scenes_from_graphs
from .table import SweepResult, scores_table

__all__ = [
    "Knobs", "SceneBatch", "Scores", "SweepResult", "build_graphs", "grid", "make_scenes",
    "scenes_from_g2o", "scenes_from_graphs", "scores_table", "solve_and_score", "sweep",
]
