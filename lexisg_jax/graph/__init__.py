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

Modules
-------
:mod:`~lexisg_jax.graph.pytree` (the types, capacities, counts),
:mod:`~lexisg_jax.graph.build` (building, padding, growing, stacking),
:mod:`~lexisg_jax.graph.validate` (the eager whole-graph check),
:mod:`~lexisg_jax.graph.edits` (adding, removing and merging rooms and edges),
:mod:`~lexisg_jax.graph.information` (square-root information matrices).
"""

from .build import empty_room_graph, grow, make_room_graph, pad_graph, reserve, stack_graphs, unstack_graphs
from .edits import (
    add_edge,
    add_room,
    merge_rooms,
    remove_rooms,
    try_add_edge,
    try_add_room,
    try_remove_rooms,
)
from .information import isotropic_sqrt_info, sqrt_info_from_information
from .pytree import (  # noqa: F401  (as_int32, index_mask, to_device: internal, not in __all__)
    EdgeKind,
    RoomEdges,
    RoomPoseGraph,
    as_int32,
    capacity_bucket,
    edge_capacity,
    index_mask,
    node_capacity,
    num_edges,
    num_rooms,
    to_device,
)
from .validate import validate_room_graph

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
