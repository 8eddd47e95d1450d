"""lexisg_jax: a JAX-functional, differentiable back end for LEXI-SG."""

from .alignment import umeyama
from .errors import LexisgError
from .graph import EdgeKind, RoomEdges, RoomPoseGraph
from .sim3 import Sim3

__all__ = ["EdgeKind", "LexisgError", "RoomEdges", "RoomPoseGraph", "Sim3", "umeyama"]
