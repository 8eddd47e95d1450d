"""The room pose graph as a pure pytree (paper section III.B, "Room Pose Graph").

Nodes are room reference poses ``T_ri`` (world-from-room, ``Sim3``), padded to a
capacity with a boolean ``node_mask``. Edges carry the measured relative pose
``Z_ij ~= T_i^-1 T_j`` (pose of room ``j`` in the frame of room ``i``, the convention
of g2o's ``EDGE_SE3:QUAT`` and GTSAM's ``BetweenFactor``), a 7x7 square-root
information ``S`` (whitened residual ``S r``, cost ``0.5 |S r|^2 = 0.5 r^T (S^T S) r``,
rows and columns in tangent order ``rho, omega, sigma``), a kind and a validity mask.

Every array has a fixed capacity along its leading axis, so a stream of growing
graphs compiles a bounded number of times and many graphs stack on a leading axis
for ``jax.vmap``.

Capacities and padding
----------------------
:func:`make_room_graph` validates its input and pads to :func:`capacity_bucket` of the
counts (the next power of two, at least 8). Padded node slots hold the identity pose
with ``node_mask`` False; padded edge slots hold ``i = j = 0``, kind ``ODOMETRY``, the
identity measurement, the identity ``sqrt_info`` and ``valid`` False, so evaluating
one would give the residual ``Log(I^-1 T_0^-1 T_0) = 0``: padding never makes NaN.
:func:`pad_graph`, :func:`grow` and :func:`reserve` enlarge capacities (eagerly);
:func:`stack_graphs` pads to a common bucket and stacks.

Functional updates
------------------
:func:`add_room`, :func:`add_edge`, :func:`remove_rooms` and :func:`merge_rooms`
return new graphs; new rooms and edges take the *first free* slot, so freed slots
are reused. Called eagerly they validate their input and raise
:class:`~lexisg_jax.errors.LexisgError` (also when the graph is full). Under ``jit``
they cannot raise: a full graph or a bad endpoint leaves the graph unchanged (a room
index of -1); the ``try_*`` variants return the ``ok`` flag explicitly. Removing the
anchor moves it to the first remaining live node; a merge of the anchor makes the
merged room the anchor.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from .errors import LexisgError, field_error
from .field_checks import (
    check_bool,
    check_finite,
    check_index_array,
    check_int,
    check_positive,
    check_shape,
    check_sim3_params,
    check_sqrt_info,
    is_traced,
)
from .sim3 import Sim3

__all__ = [
    "EdgeKind",
    "RoomEdges",
    "RoomPoseGraph",
    "add_edge",
    "add_room",
    "capacity_bucket",
    "edge_capacity",
    "empty_room_graph",
    "grow",
    "isotropic_sqrt_info",
    "make_room_graph",
    "merge_rooms",
    "node_capacity",
    "num_edges",
    "num_rooms",
    "pad_graph",
    "validate_room_graph",
    "remove_rooms",
    "reserve",
    "sqrt_info_from_information",
    "stack_graphs",
    "try_add_edge",
    "try_add_room",
    "try_remove_rooms",
    "unstack_graphs",
]


class EdgeKind:
    """Integer codes stored in ``RoomEdges.kind``."""

    TRANSITION = 0
    """Between temporally adjacent rooms (paper III.D)."""
    LOOP_CLOSURE = 1
    """Verified after a merge (paper III.E)."""
    ODOMETRY = 2
    """Generic between-factor (e.g. an edge read from a g2o file)."""


@jdc.pytree_dataclass
class RoomEdges:
    """Room-to-room edges, capacity ``E`` along the leading axis."""

    i: jax.Array
    """``(E,)`` int32, source node index."""
    j: jax.Array
    """``(E,)`` int32, target node index."""
    kind: jax.Array
    """``(E,)`` int32, an :class:`EdgeKind` code."""
    measured: Sim3
    """``(E,)`` measured relative pose ``Z_ij ~= T_i^-1 T_j``."""
    sqrt_info: jax.Array
    """``(E, 7, 7)`` square-root information (upper triangular by convention)."""
    valid: jax.Array
    """``(E,)`` bool; padded or deleted edges are ``False`` and contribute nothing."""


@jdc.pytree_dataclass
class RoomPoseGraph:
    """Room reference poses and the edges between them, capacity ``N`` nodes."""

    poses: Sim3
    """``(N,)`` world-from-room poses ``T_ri``."""
    node_mask: jax.Array
    """``(N,)`` bool; padded or removed nodes are ``False``."""
    anchor: jax.Array
    """``()`` int32, the node whose pose fixes the gauge."""
    edges: RoomEdges
    """The edges."""


# --- capacities and padding ----------------------------------------------------


def capacity_bucket(n: int, minimum: int = 8) -> int:
    """Smallest power of two ``>= max(n, minimum)`` (``minimum`` is rounded up too)."""
    n = max(int(n), int(minimum), 1)
    return 1 << (n - 1).bit_length()


def to_device(x: Any, dtype: Any = None) -> jax.Array:
    """A host value as a jax array of (canonical) ``dtype``, without a device compile.

    ``jnp.asarray`` of a numpy array compiles a small program per new shape; building
    arrays on the host and transferring them with ``jax.device_put`` does not.
    """
    arr = onp.asarray(x)
    dtype = arr.dtype if dtype is None else dtype
    return jax.device_put(onp.asarray(arr, dtype=jax.dtypes.canonicalize_dtype(dtype)))


def as_int32(x: Any, at_least_1d: bool = False) -> jax.Array:
    """``x`` as int32 (a tracer stays a tracer; a host value goes by :func:`to_device`)."""

    if is_traced(x):
        out = jnp.asarray(x, jnp.int32)
        return jnp.atleast_1d(out) if at_least_1d else out
    arr = onp.asarray(x)
    return to_device(onp.atleast_1d(arr) if at_least_1d else arr, onp.int32)


def _float_dtype(graph: RoomPoseGraph) -> jnp.dtype:
    return graph.poses.wxyz_xyz_logs.dtype


_IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def node_capacity(graph: RoomPoseGraph) -> int:
    """Number of node slots ``N`` (live or not)."""
    return int(graph.node_mask.shape[-1])


def edge_capacity(graph: RoomPoseGraph) -> int:
    """Number of edge slots ``E`` (valid or not)."""
    return int(graph.edges.valid.shape[-1])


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


def _sim3_params(value: Sim3 | Any, field: str) -> onp.ndarray:
    params = value.wxyz_xyz_logs if isinstance(value, Sim3) else value
    arr = onp.asarray(params)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[-1] != 8:
        raise field_error(field, None, f"wrong shape {arr.shape}, expected (*, 8) Sim3 parameters")
    return arr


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


# --- stacking ------------------------------------------------------------------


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


# --- counts --------------------------------------------------------------------


def num_rooms(graph: RoomPoseGraph) -> jax.Array:
    """Number of live nodes (int32, batch axes kept; jittable)."""
    return jnp.sum(graph.node_mask, axis=-1, dtype=jnp.int32)


def num_edges(graph: RoomPoseGraph) -> jax.Array:
    """Number of valid edges (int32, batch axes kept; jittable)."""
    return jnp.sum(graph.edges.valid, axis=-1, dtype=jnp.int32)


# --- functional updates ----------------------------------------------------------
#
# The ``try_*`` functions are pure and jittable and report failure as a status
# instead of raising. The plain functions run the same code; when their inputs are
# concrete (not traced) they first check the input and raise LexisgError, and inside
# jit they behave like the ``try_*`` version (documented per function).


def index_mask(indices: Any, size: int) -> jax.Array:
    """``(size,)`` bool, True at ``indices``; out-of-range (and negative) ones ignored."""
    idx = jnp.atleast_1d(jnp.asarray(indices, jnp.int32))
    idx = jnp.where((idx < 0) | (idx >= size), size, idx)
    return jnp.zeros((size,), bool).at[idx].set(True, mode="drop")


def _first_free(mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    free = ~mask
    return jnp.argmax(free).astype(jnp.int32), jnp.any(free)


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


# --- square-root information helpers --------------------------------------------


def isotropic_sqrt_info(sigma_t: float, sigma_r: float, sigma_s: float) -> jax.Array:
    """``diag(1/sigma_t (x3), 1/sigma_r (x3), 1/sigma_s)``: metres, radians, log-scale.

    Raises LexisgError for a non-positive or non-finite sigma.
    """

    for name, value in (("sigma_t", sigma_t), ("sigma_r", sigma_r), ("sigma_s", sigma_s)):
        check_positive(value, name)
    diag = [1.0 / sigma_t] * 3 + [1.0 / sigma_r] * 3 + [1.0 / sigma_s]
    return to_device(onp.diag(diag), float)


def sqrt_info_from_information(omega: Any) -> jax.Array:
    """Upper-triangular ``S`` with ``S^T S = omega`` for ``(*, k, k)`` information.

    Raises LexisgError if ``omega`` is not finite, not symmetric (relative 1e-9) or not
    positive definite.
    """

    om = check_finite(onp.asarray(omega, dtype=onp.float64), "information")
    if om.ndim < 2 or om.shape[-1] != om.shape[-2]:
        raise field_error("information", None, f"wrong shape {om.shape}, expected (*, k, k)")
    scale = onp.maximum(onp.abs(om).max(axis=(-2, -1), keepdims=True), 1e-300)
    asym = onp.abs(om - onp.swapaxes(om, -1, -2)) > 1e-9 * scale
    if asym.any():
        idx = ", ".join(str(int(v)) for v in onp.argwhere(asym)[0])
        raise field_error("information", idx, "not symmetric")
    sym = 0.5 * (om + onp.swapaxes(om, -1, -2))
    flat = sym.reshape(-1, *sym.shape[-2:])
    lower = onp.empty_like(flat)
    for k, m in enumerate(flat):
        try:
            lower[k] = onp.linalg.cholesky(m)
        except onp.linalg.LinAlgError:
            lower[k] = onp.nan
        if not onp.all(onp.diag(lower[k]) > 0):
            idx = None if sym.ndim == 2 else ", ".join(
                str(int(v)) for v in onp.unravel_index(k, sym.shape[:-2])
            )
            raise field_error("information", idx, "not positive definite")
    lower = lower.reshape(sym.shape)
    return to_device(onp.swapaxes(lower, -1, -2), float)
