"""lexisg_jax: a JAX-functional, differentiable back end for LEXI-SG.

The public API, re-exported here. Only the error type loads with the package; the Lie
group, graph pytrees, optimiser, mapper, metrics and I/O load on first use
(``lexisg_jax.optimize`` imports :mod:`lexisg_jax.optim` then), so ``import lexisg_jax``
(and ``lexisg --help``) loads no JAX.
"""

from importlib import import_module
from typing import Any

from .errors import LexisgError

#: name -> submodule that defines it (imported on first access: ``import lexisg_jax``
#: and the ``lexisg`` command line load no JAX until something needs it)
_LAZY = {
    "umeyama": "alignment",
    "Sim3": "sim3",
    **{name: "graph" for name in (
        "EdgeKind", "RoomEdges", "RoomPoseGraph", "add_edge", "add_room", "capacity_bucket",
        "make_room_graph", "merge_rooms", "pad_graph", "remove_rooms", "stack_graphs",
        "unstack_graphs")},
    "optimize": "optim",
    "cost": "optim",
    "certify": "optim",
    "OptimizerConfig": "optim",
    "OptimizeInfo": "optim",
    "sparse_plan": "optim",
    "batch_plan": "optim",
    "SceneGraph": "scene_graph",
    "StreamingMapper": "mapper",
    "MapperConfig": "mapper",
    "MapResult": "mapper",
    "map_sequence": "mapper",
    "map_sliding_window": "mapper",
    "ate": "metrics",
    "chamfer_distance": "metrics",
    "hydra_room_metrics": "metrics",
    "hovsg_room_metrics": "metrics",
    "openlex3d_frequencies": "metrics",
    "read_g2o": "io.g2o",
    "write_g2o": "io.g2o",
    "read_tum": "io.trajectory",
    "write_tum": "io.trajectory",
    "load_dataset": "io.dataset",
    "save_map": "export",
    "load_map": "export",
}

__all__ = sorted(["LexisgError", *_LAZY])


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
