"""Functional updates of a room pose graph: add rooms and edges, remove and merge rooms.

The ``try_*`` functions are pure and jittable and report failure as a status
instead of raising. The plain functions run the same code; when their inputs are
concrete (not traced) they first check the input and raise LexisgError, and inside
jit they behave like the ``try_*`` version (documented per function).
"""

from __future__ import annotations

from typing import Any

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import check_index_array, check_sim3_params, check_sqrt_info, is_traced
from ..sim3 import Sim3
from .pytree import (
    EdgeKind, RoomEdges, RoomPoseGraph, _first_free, _float_dtype, _sim3_params, as_int32,
    edge_capacity, index_mask, node_capacity,
)


@jax.jit
def try_add_room(graph: RoomPoseGraph, pose: Sim3) -> tuple[RoomPoseGraph, jax.Array, jax.Array]:
    """Put ``pose`` in the first free node slot; jittable.

    Returns ``(graph, index, ok)``. When no slot is free, ``ok`` is False, ``index`` is
    -1 and the graph is returned unchanged. If the graph had no live node, the new node
    becomes the anchor.
    """
    n = graph.node_mask.shape[0]
    idx, ok = _first_free(graph.node_mask)
    slot = jnp.where(ok, idx, n)  # out of range -> dropped
    params = jnp.asarray(pose.wxyz_xyz_logs, _float_dtype(graph)).reshape(8)
    was_empty = ~jnp.any(graph.node_mask)
    new = RoomPoseGraph(
        poses=Sim3(graph.poses.wxyz_xyz_logs.at[slot].set(params, mode="drop")),
        node_mask=graph.node_mask.at[slot].set(True, mode="drop"),
        anchor=jnp.where(ok & was_empty, idx, graph.anchor).astype(jnp.int32),
        edges=graph.edges,
    )
    return new, jnp.where(ok, idx, -1).astype(jnp.int32), ok


def add_room(graph: RoomPoseGraph, pose: Sim3) -> tuple[RoomPoseGraph, jax.Array]:
    """Add a room in the first free slot; returns ``(graph, index)``.

    Eagerly, raises LexisgError if the pose is not a finite unit-quaternion Sim3 or no
    slot is free (use :func:`grow` first). Inside jit it cannot raise: a full graph
    comes back unchanged with ``index == -1``.
    """

    if not is_traced(graph, pose):
        check_sim3_params(_sim3_params(pose, "pose"), "pose")
        if onp.asarray(graph.node_mask).all():
            raise field_error(
                "node_mask", None, f"all {node_capacity(graph)} node slots are full; grow() first"
            )
    graph, idx, _ = try_add_room(graph, pose)
    return graph, idx


@jax.jit
def try_add_edge(
    graph: RoomPoseGraph,
    i: Any,
    j: Any,
    measured: Sim3,
    sqrt_info: Any,
    kind: Any = EdgeKind.ODOMETRY,
) -> tuple[RoomPoseGraph, jax.Array]:
    """Put an edge in the first free edge slot; jittable.

    Returns ``(graph, ok)``. ``ok`` is False, and the graph unchanged, when no edge slot
    is free or when ``i``/``j`` are not two distinct live nodes.
    """
    n = graph.node_mask.shape[0]
    e = graph.edges.valid.shape[0]
    i = jnp.asarray(i, jnp.int32)
    j = jnp.asarray(j, jnp.int32)
    live = lambda k: (k >= 0) & (k < n) & graph.node_mask[jnp.clip(k, 0, n - 1)]  # noqa: E731
    slot_idx, free = _first_free(graph.edges.valid)
    ok = free & live(i) & live(j) & (i != j)
    slot = jnp.where(ok, slot_idx, e)
    dtype = _float_dtype(graph)
    ed = graph.edges
    edges = RoomEdges(
        i=ed.i.at[slot].set(i, mode="drop"),
        j=ed.j.at[slot].set(j, mode="drop"),
        kind=ed.kind.at[slot].set(jnp.asarray(kind, jnp.int32), mode="drop"),
        measured=Sim3(
            ed.measured.wxyz_xyz_logs.at[slot].set(
                jnp.asarray(measured.wxyz_xyz_logs, dtype).reshape(8), mode="drop"
            )
        ),
        sqrt_info=ed.sqrt_info.at[slot].set(jnp.asarray(sqrt_info, dtype), mode="drop"),
        valid=ed.valid.at[slot].set(True, mode="drop"),
    )
    return jdc.replace(graph, edges=edges), ok


def add_edge(
    graph: RoomPoseGraph,
    i: Any,
    j: Any,
    measured: Sim3,
    sqrt_info: Any,
    kind: Any = EdgeKind.ODOMETRY,
) -> RoomPoseGraph:
    """Add edge ``i -> j`` (``Z_ij ~= T_i^-1 T_j``) in the first free edge slot.

    Eagerly, raises LexisgError for endpoints that are not distinct live nodes, a bad
    measurement, singular/non-finite ``sqrt_info``, an unknown kind, or when every edge
    slot is full (use :func:`grow`). Inside jit it cannot raise: such an edge is not
    added and the graph comes back unchanged (use :func:`try_add_edge` for the status).
    """

    if not is_traced(graph, i, j, measured, sqrt_info, kind):
        n = node_capacity(graph)
        mask = onp.asarray(graph.node_mask)
        for name, k in (("i", i), ("j", j)):
            k_arr = onp.asarray(k)
            if k_arr.ndim != 0 or not onp.issubdtype(k_arr.dtype, onp.integer):
                raise field_error(name, None, f"expected an integer node index, got {k!r}")
            if not (0 <= int(k_arr) < n) or not mask[int(k_arr)]:
                raise field_error(name, None, f"node {int(k_arr)} is not a live node")
        if int(i) == int(j):
            raise field_error("j", None, f"edge joins node {int(i)} to itself")
        check_sim3_params(_sim3_params(measured, "measured"), "measured")
        si = onp.asarray(sqrt_info)
        if si.shape != (7, 7):
            raise field_error("sqrt_info", None, f"wrong shape {si.shape}, expected (7, 7)")
        check_sqrt_info(si, "sqrt_info")
        if int(kind) not in (EdgeKind.TRANSITION, EdgeKind.LOOP_CLOSURE, EdgeKind.ODOMETRY):
            raise field_error("kind", None, f"unknown edge kind {int(kind)}")
        if onp.asarray(graph.edges.valid).all():
            raise field_error(
                "edges.valid", None, f"all {edge_capacity(graph)} edge slots are full; grow() first"
            )
    graph, _ = try_add_edge(graph, i, j, measured, sqrt_info, kind)
    return graph


@jax.jit
def try_remove_rooms(graph: RoomPoseGraph, indices: Any) -> RoomPoseGraph:
    """Mask the nodes ``indices`` and invalidate every incident edge; jittable.

    Indices out of range are ignored. If the anchor is removed, the first remaining
    live node becomes the anchor (the anchor is unchanged if none remains).
    """
    n = graph.node_mask.shape[0]
    removed = index_mask(indices, n)
    node_mask = graph.node_mask & ~removed
    ed = graph.edges
    incident = removed[jnp.clip(ed.i, 0, n - 1)] | removed[jnp.clip(ed.j, 0, n - 1)]
    valid = ed.valid & ~incident
    anchor_gone = removed[jnp.clip(graph.anchor, 0, n - 1)]
    first_live, any_live = _first_free(~node_mask)
    anchor = jnp.where(anchor_gone & any_live, first_live, graph.anchor).astype(jnp.int32)
    return RoomPoseGraph(
        poses=graph.poses,
        node_mask=node_mask,
        anchor=anchor,
        edges=jdc.replace(ed, valid=valid),
    )


def _check_live_indices(graph: RoomPoseGraph, indices: Any, field: str) -> onp.ndarray:

    idx = check_index_array(indices, field)
    n = node_capacity(graph)
    mask = onp.asarray(graph.node_mask)
    for k, v in enumerate(idx):
        if not (0 <= v < n):
            raise field_error(field, k, f"node {int(v)} out of range [0, {n})")
        if not mask[v]:
            raise field_error(field, k, f"node {int(v)} is not a live node")
    return idx


def remove_rooms(graph: RoomPoseGraph, indices: Any) -> RoomPoseGraph:
    """Remove rooms and all their edges (see :func:`try_remove_rooms`).

    Eagerly, raises LexisgError for an index out of range or not live; inside jit such
    indices are ignored.
    """

    if not is_traced(graph, indices):
        _check_live_indices(graph, indices, "indices")
    return try_remove_rooms(graph, as_int32(indices, at_least_1d=True))


def merge_rooms(
    graph: RoomPoseGraph, a: Any, b: Any, pose: Sim3
) -> tuple[RoomPoseGraph, jax.Array]:
    """Replace rooms ``a`` and ``b`` by one room with ``pose``; returns ``(graph, index)``.

    Both rooms and all their incident edges are removed and the merged room takes the
    first free slot (so it never fails for lack of room); the caller adds the new
    edges. If ``a`` or ``b`` was the anchor, the merged room becomes the anchor.
    Eagerly, raises LexisgError unless ``a`` and ``b`` are distinct live nodes and
    ``pose`` is valid; jittable (the checks are skipped under tracing).
    """

    if not is_traced(graph, a, b, pose):
        ab = _check_live_indices(graph, [a, b] if onp.ndim(a) == 0 else a, "a, b")
        if ab[0] == ab[1]:
            raise field_error("b", None, f"cannot merge node {int(ab[0])} with itself")
        check_sim3_params(_sim3_params(pose, "pose"), "pose")
    return _merge_rooms(graph, as_int32(a), as_int32(b), pose)


@jax.jit
def _merge_rooms(
    graph: RoomPoseGraph, a: jax.Array, b: jax.Array, pose: Sim3
) -> tuple[RoomPoseGraph, jax.Array]:
    was_anchor = (graph.anchor == a) | (graph.anchor == b)
    g = try_remove_rooms(graph, jnp.stack([a, b]))
    g, idx, _ = try_add_room(g, pose)
    return jdc.replace(g, anchor=jnp.where(was_anchor, idx, g.anchor).astype(jnp.int32)), idx
