"""Batched experiments over many scenes: generate or read scenes, stack them in
capacity buckets, solve and score them in one compiled call, sweep settings with
``jax.vmap``, shard the batch over devices and learn edge weights through the solver.

>>> from lexisg_jax import experiments as ex
>>> scenes = ex.make_scenes(64, progress=False)                  # doctest: +SKIP
>>> ex.sweep(scenes, noise_scale=[0.5, 1, 2]).table()            # doctest: +SKIP
"""

from .learning import LearnedWeights, learn_edge_weights, scene_ate
from .graphs import Knobs, build_graphs
from .run import Scores, grid, solve_and_score
from .scene_batch import SceneBatch
from .scenes import make_scenes, scenes_from_g2o, scenes_from_graphs
from .sharding import sharded_optimize, sharded_solve_and_score
from .table import SweepResult, scores_table, sweep

__all__ = [
    "Knobs", "LearnedWeights", "SceneBatch", "Scores", "SweepResult", "build_graphs", "grid",
    "learn_edge_weights", "make_scenes", "scene_ate", "scenes_from_g2o", "scenes_from_graphs",
    "scores_table", "sharded_optimize", "sharded_solve_and_score", "solve_and_score", "sweep",
]
