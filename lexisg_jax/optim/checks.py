"""Host-side checks that a room graph can be optimised (before any jit work)."""

from __future__ import annotations

import numpy as onp
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import LexisgError, field_error
from ..graph import RoomPoseGraph
from ..validation import validate_room_graph
from .identity_cache import IdentityCache

__all__ = ["check_optimizable", "structure_arrays"]


def structure_arrays(graph: RoomPoseGraph) -> tuple:
    """The leaves that make a graph's structure: edge indices and validity, node mask,
    anchor (what sparse plans and the connectivity check depend on)."""
    return (graph.edges.i, graph.edges.j, graph.edges.valid, graph.node_mask, graph.anchor)


def check_optimizable(graph: RoomPoseGraph, remember: bool = True) -> None:
    """Raise :class:`LexisgError` unless ``graph`` (one, un-stacked) can be solved.

    On top of :func:`lexisg_jax.validation.validate_room_graph` (shapes, finite
    values, unit quaternions, live endpoints, non-singular information, live
    anchor), requires at least one valid edge and a single connected component of
    live nodes: the anchor fixes the gauge of its own component only, so any other
    component would be unconstrained.
    """
    validate_room_graph(graph)
    if not remember:  # ``remember=False``: arrays made for this call only (slices of a stack)
        _check_connected(graph)
        return
    structure = structure_arrays(graph)
    if _CONNECTED.get("connected", structure):
        return  # these very arrays passed the structure checks below already
    _check_connected(graph)
    _CONNECTED.put("connected", structure, True)


# Structures (by array identity) that passed the connectivity check: a graph solved
# again skips it (scipy's connected components, ~0.4 ms of a ~7 ms 64-room solve).
_CONNECTED = IdentityCache(16)


def _check_connected(graph: RoomPoseGraph) -> None:
    mask = onp.asarray(graph.node_mask)
    valid = onp.asarray(graph.edges.valid)
    live = onp.nonzero(mask)[0]
    if live.size == 0:
        raise field_error("node_mask", None, "graph has no live node")
    if not valid.any():
        raise field_error("edges.valid", None, "graph has no valid edge; nothing to optimise")
    ei = onp.asarray(graph.edges.i)[valid]
    ej = onp.asarray(graph.edges.j)[valid]
    n = mask.shape[0]
    adj = coo_matrix((onp.ones(ei.size), (ei, ej)), shape=(n, n))
    ncomp, labels = connected_components(adj, directed=False)
    anchor = int(graph.anchor)
    off = mask & (labels != labels[anchor])
    if off.any():
        k = int(onp.argmax(off))
        count = len(onp.unique(labels[mask]))
        raise LexisgError(
            f"node_mask[{k}]: node {k} is not connected to the anchor {anchor} "
            f"(the graph has {count} connected components; the anchor fixes the gauge "
            "of its own component only)"
        )
