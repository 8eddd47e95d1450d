"""The eager check of a whole room pose graph (types, shapes, values, endpoints, anchor)."""

from __future__ import annotations


import numpy as onp

from ..errors import LexisgError, field_error
from ..field_checks import (
    check_bool,
    check_int,
    check_shape,
    check_sim3_params,
    check_sqrt_info,
    is_traced,
)
from ..sim3 import Sim3
from .pytree import EdgeKind, RoomEdges, RoomPoseGraph


_EDGE_KINDS = (EdgeKind.TRANSITION, EdgeKind.LOOP_CLOSURE, EdgeKind.ODOMETRY)


def validate_room_graph(graph: RoomPoseGraph) -> RoomPoseGraph:
    """Check a (single, un-stacked) room pose graph; return it unchanged.

    Checks types, shapes and dtypes of every field; finite poses, measurements and
    square-root information everywhere (padding included); unit quaternions; for
    valid edges, endpoints in range, live (not padded or removed) and distinct, a known
    kind and non-singular square-root information; a live anchor (unless the graph
    has no live node at all).

    Raises
    ------
    LexisgError
        Naming the field and index of the first problem.
    """
    if not isinstance(graph, RoomPoseGraph):
        raise field_error("graph", None, f"expected RoomPoseGraph, got {type(graph).__name__}")
    if is_traced(graph):
        raise LexisgError("graph: validate_room_graph cannot run inside jit/vmap")
    if not isinstance(graph.poses, Sim3):
        raise field_error("poses", None, f"expected Sim3, got {type(graph.poses).__name__}")
    edges = graph.edges
    if not isinstance(edges, RoomEdges):
        raise field_error("edges", None, f"expected RoomEdges, got {type(edges).__name__}")
    if not isinstance(edges.measured, Sim3):
        raise field_error(
            "edges.measured", None, f"expected Sim3, got {type(edges.measured).__name__}"
        )

    poses = check_shape(graph.poses.wxyz_xyz_logs, (None, 8), "poses")
    n = poses.shape[0]
    mask = check_bool(graph.node_mask, (n,), "node_mask")
    anchor = check_int(graph.anchor, (), "anchor")
    check_sim3_params(poses, "poses")

    e_i = check_int(edges.i, (None,), "edges.i")
    e = e_i.shape[0]
    e_j = check_int(edges.j, (e,), "edges.j")
    kind = check_int(edges.kind, (e,), "edges.kind")
    valid = check_bool(edges.valid, (e,), "edges.valid")
    meas = check_shape(edges.measured.wxyz_xyz_logs, (e, 8), "edges.measured")
    sqrt_info = check_shape(edges.sqrt_info, (e, 7, 7), "edges.sqrt_info")
    if meas.dtype != poses.dtype:
        raise field_error("edges.measured", None, f"dtype {meas.dtype} != poses dtype {poses.dtype}")
    if sqrt_info.dtype != poses.dtype:
        raise field_error(
            "edges.sqrt_info", None, f"dtype {sqrt_info.dtype} != poses dtype {poses.dtype}"
        )
    check_sim3_params(meas, "edges.measured")
    check_sqrt_info(sqrt_info, "edges.sqrt_info", rows=valid)

    for name, idx in (("edges.i", e_i), ("edges.j", e_j)):
        out = valid & ((idx < 0) | (idx >= n))
        if out.any():
            k = int(onp.argmax(out))
            raise field_error(name, k, f"node {int(idx[k])} out of range [0, {n})")
        dead = valid & ~mask[onp.clip(idx, 0, max(n - 1, 0))] if n else valid
        if dead.any():
            k = int(onp.argmax(dead))
            raise field_error(name, k, f"points at padded or removed node {int(idx[k])}")
    same = valid & (e_i == e_j)
    if same.any():
        k = int(onp.argmax(same))
        raise field_error("edges.j", k, f"edge joins node {int(e_i[k])} to itself")
    bad_kind = valid & ~onp.isin(kind, _EDGE_KINDS)
    if bad_kind.any():
        k = int(onp.argmax(bad_kind))
        raise field_error("edges.kind", k, f"unknown edge kind {int(kind[k])}")

    a = int(anchor)
    if mask.any() and not (0 <= a < n and mask[a]):
        raise field_error("anchor", None, f"node {a} is not a live node")
    return graph
