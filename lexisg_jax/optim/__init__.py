"""Room pose-graph optimisation over Sim(3) / SE(3) (paper section III.G).

``optimize(graph, config) -> (graph, info)`` is the entry point; see
:mod:`lexisg_jax.optim.api`.
"""

from .api import batch_plan, cost, optimize, sparse_plan
from .certificate import Certificate, certify
from .config import OptimizeInfo, OptimizerConfig
from .initialisation import chordal_params, spanning_tree_params
from .levenberg_marquardt import ManifoldLevenbergMarquardt

__all__ = ["ManifoldLevenbergMarquardt", "OptimizeInfo", "OptimizerConfig", "cost", "optimize", "sparse_plan", "batch_plan",
           "chordal_params", "spanning_tree_params", "Certificate", "certify"]
