"""Building, padding, growing and stacking room pose graphs (eager, host-side)."""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import check_index_array, is_traced
from ..sim3 import Sim3
from .pytree import (
    _IDENTITY, EdgeKind, RoomEdges, RoomPoseGraph, _float_dtype, _sim3_params, capacity_bucket,
    edge_capacity, node_capacity, to_device,
)
from .validate import validate_room_graph


def pad_graph(graph: RoomPoseGraph, node_capacity: int, edge_capacity: int) -> RoomPoseGraph:
    """Return ``graph`` with ``node_capacity`` node and ``edge_capacity`` edge slots.

    Appended node slots hold the identity pose with ``node_mask`` False. Appended edge
    slots hold ``i = j = 0``, ``kind = ODOMETRY``, the identity measurement, the
    identity square-root information and ``valid`` False: if such an edge were ever
    evaluated its residual ``Log(I^-1 T_0^-1 T_0)`` would be exactly zero, so padding
    can never produce NaN or a gradient. Existing slots keep their index.

    Raises
    ------
    LexisgError
        If a capacity is smaller than the current one (shrinking would drop slots).
    """
    n0, e0 = graph.node_mask.shape[0], graph.edges.valid.shape[0]
    if node_capacity < n0:
        raise field_error("node_capacity", None, f"{node_capacity} < current capacity {n0}")
    if edge_capacity < e0:
        raise field_error("edge_capacity", None, f"{edge_capacity} < current capacity {e0}")
    dn, de = node_capacity - n0, edge_capacity - e0
    if dn == 0 and de == 0:
        return graph

    # Concrete inputs are padded in numpy (no compilation per new shape).
    xp = jnp if is_traced(graph) else onp
    if xp is onp:
        cat = lambda a, b: to_device(onp.concatenate([onp.asarray(a), b]))  # noqa: E731
    else:
        cat = lambda a, b: jnp.concatenate([a, b])  # noqa: E731
    dtype = _float_dtype(graph)
    ident = xp.broadcast_to(xp.asarray(_IDENTITY, dtype=dtype), (max(dn, de), 8))
    ed = graph.edges
    zeros = xp.zeros((de,), xp.int32)
    poses = Sim3(cat(graph.poses.wxyz_xyz_logs, ident[:dn]))
    node_mask = cat(graph.node_mask, xp.zeros((dn,), bool))
    edges = RoomEdges(
        i=cat(ed.i, zeros),
        j=cat(ed.j, zeros),
        kind=cat(ed.kind, zeros + EdgeKind.ODOMETRY),
        measured=Sim3(cat(ed.measured.wxyz_xyz_logs, ident[:de])),
        sqrt_info=cat(ed.sqrt_info, xp.broadcast_to(xp.eye(7, dtype=dtype), (de, 7, 7))),
        valid=cat(ed.valid, xp.zeros((de,), bool)),
    )
    return RoomPoseGraph(poses=poses, node_mask=node_mask, anchor=graph.anchor, edges=edges)


def empty_room_graph(
    node_capacity: int = 8, edge_capacity: int = 8, dtype: Any = None
) -> RoomPoseGraph:
    """A graph with no live node and no valid edge (anchor 0), default float dtype."""
    dtype = jax.dtypes.canonicalize_dtype(float if dtype is None else dtype)
    z = lambda shape, t: to_device(onp.zeros(shape, t))  # noqa: E731
    empty = RoomPoseGraph(
        poses=Sim3(z((0, 8), dtype)),
        node_mask=z((0,), bool),
        anchor=to_device(onp.int32(0)),
        edges=RoomEdges(
            i=z((0,), onp.int32),
            j=z((0,), onp.int32),
            kind=z((0,), onp.int32),
            measured=Sim3(z((0, 8), dtype)),
            sqrt_info=z((0, 7, 7), dtype),
            valid=z((0,), bool),
        ),
    )
    return pad_graph(empty, node_capacity, edge_capacity)


def make_room_graph(
    poses: Sim3,
    edges_i: Any,
    edges_j: Any,
    measured: Sim3,
    sqrt_info: Any,
    kind: Any = None,
    anchor: int = 0,
    node_capacity: int | None = None,
    edge_capacity: int | None = None,
) -> RoomPoseGraph:
    """Build a validated, padded room pose graph from arrays or lists.

    Parameters
    ----------
    poses
        ``(N,)`` Sim3 (or ``(N, 8)`` parameters), all live.
    edges_i, edges_j
        ``(E,)`` integer endpoints into ``0..N-1``.
    measured
        ``(E,)`` Sim3 ``Z_ij ~= T_i^-1 T_j`` (or ``(E, 8)`` parameters).
    sqrt_info
        ``(E, 7, 7)``, or one ``(7, 7)`` shared by every edge.
    kind
        ``(E,)`` :class:`EdgeKind` codes, or one code; ``None`` means ``ODOMETRY``.
    anchor
        The gauge node.
    node_capacity, edge_capacity
        Slots to allocate; default :func:`capacity_bucket` of the counts.

    Raises
    ------
    LexisgError
        Naming the field and index of any bad entry (see
        :func:`lexisg_jax.validation.validate_room_graph`).
    """

    pose_p = _sim3_params(poses, "poses")
    n = pose_p.shape[0]
    ei = check_index_array(edges_i, "edges.i")
    e = ei.shape[0]
    ej = check_index_array(edges_j, "edges.j")
    if ej.shape != (e,):
        raise field_error("edges.j", None, f"wrong shape {ej.shape}, expected ({e},)")
    meas_p = _sim3_params(measured, "edges.measured") if e else onp.zeros((0, 8))
    if meas_p.shape[0] != e:
        raise field_error("edges.measured", None, f"wrong shape {meas_p.shape}, expected ({e}, 8)")
    si = onp.asarray(sqrt_info)
    if si.shape == (7, 7):
        si = onp.broadcast_to(si, (e, 7, 7))
    if si.shape != (e, 7, 7):
        raise field_error("edges.sqrt_info", None, f"wrong shape {si.shape}, expected ({e}, 7, 7)")
    if kind is None:
        kind = EdgeKind.ODOMETRY
    k = onp.asarray(kind)
    k = onp.broadcast_to(k, (e,)) if k.ndim == 0 else check_index_array(k, "edges.kind")
    if k.shape != (e,):
        raise field_error("edges.kind", None, f"wrong shape {k.shape}, expected ({e},)")
    anc = onp.asarray(anchor)
    if anc.ndim != 0 or anc.dtype == bool or not onp.issubdtype(anc.dtype, onp.integer):
        raise field_error("anchor", None, f"expected an integer, got {anchor!r}")
    for value, field in ((ei, "edges.i"), (ej, "edges.j")):
        big = (value < 0) | (value >= n)
        if big.any():
            idx = int(onp.argmax(big))
            raise field_error(field, idx, f"node {int(value[idx])} out of range [0, {n})")

    dtype = jax.dtypes.canonicalize_dtype(pose_p.dtype)
    if not onp.issubdtype(dtype, onp.floating):
        raise field_error("poses", None, f"wrong dtype {pose_p.dtype}, expected floating")
    # Assemble on the host, then transfer once (no per-shape device compiles).
    host = to_device
    graph = RoomPoseGraph(
        poses=Sim3(host(pose_p, dtype)),
        node_mask=host(onp.ones((n,), bool), bool),
        anchor=host(int(anc), onp.int32),
        edges=RoomEdges(
            i=host(ei, onp.int32),
            j=host(ej, onp.int32),
            kind=host(k, onp.int32),
            measured=Sim3(host(onp.reshape(meas_p, (e, 8)), dtype)),
            sqrt_info=host(si, dtype),
            valid=host(onp.ones((e,), bool), bool),
        ),
    )
    validate_room_graph(graph)
    nc = capacity_bucket(n) if node_capacity is None else int(node_capacity)
    ec = capacity_bucket(e) if edge_capacity is None else int(edge_capacity)
    return pad_graph(graph, nc, ec)


def stack_graphs(graphs: Sequence[RoomPoseGraph]) -> RoomPoseGraph:
    """Stack graphs on a new leading axis (for ``jax.vmap``).

    Every graph is first padded to the common capacities
    ``capacity_bucket(max node capacity)`` and ``capacity_bucket(max edge capacity)``.
    """
    graphs = list(graphs)
    if not graphs:
        raise field_error("graphs", None, "nothing to stack")
    for k, g in enumerate(graphs):
        if not isinstance(g, RoomPoseGraph) or g.node_mask.ndim != 1:
            raise field_error("graphs", k, "expected an un-stacked RoomPoseGraph")
    nc = capacity_bucket(max(node_capacity(g) for g in graphs))
    ec = capacity_bucket(max(edge_capacity(g) for g in graphs))
    dtypes = {_float_dtype(g) for g in graphs}
    if len(dtypes) > 1:
        raise field_error("graphs", None, f"mixed float dtypes {sorted(map(str, dtypes))}")
    padded = [pad_graph(g, nc, ec) for g in graphs]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *padded)


def unstack_graphs(graphs: RoomPoseGraph) -> list[RoomPoseGraph]:
    """Inverse of :func:`stack_graphs` (the graphs keep the common capacity)."""
    count = graphs.node_mask.shape[0]
    return [jax.tree.map(lambda x, k=k: x[k], graphs) for k in range(count)]


def grow(
    graph: RoomPoseGraph, node_capacity: int | None = None, edge_capacity: int | None = None
) -> RoomPoseGraph:
    """Pad to larger capacities (eager).

    A capacity given explicitly is used as is (it must not shrink the graph). A capacity
    left ``None`` doubles (the next power-of-two bucket) if that part is full and is kept
    otherwise.
    """
    n, e = graph.node_mask.shape[0], graph.edges.valid.shape[0]
    if node_capacity is None:
        node_capacity = capacity_bucket(n + 1) if onp.asarray(graph.node_mask).all() else n
    if edge_capacity is None:
        edge_capacity = capacity_bucket(e + 1) if onp.asarray(graph.edges.valid).all() else e
    return pad_graph(graph, node_capacity, edge_capacity)


def reserve(graph: RoomPoseGraph, extra_nodes: int = 0, extra_edges: int = 0) -> RoomPoseGraph:
    """Grow (eagerly) to the buckets needed for ``extra_nodes`` more rooms and edges.

    Slots are counted from the last used slot, as :func:`try_add_room` fills the first
    free one. Capacities never shrink.
    """
    used_n = int(onp.asarray(graph.node_mask).sum()) + int(extra_nodes)
    used_e = int(onp.asarray(graph.edges.valid).sum()) + int(extra_edges)
    n, e = graph.node_mask.shape[0], graph.edges.valid.shape[0]
    return pad_graph(
        graph,
        n if used_n <= n else capacity_bucket(used_n),
        e if used_e <= e else capacity_bucket(used_e),
    )
