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
"""

from __future__ import annotations

import jax
import jax_dataclasses as jdc

from .sim3 import Sim3

__all__ = ["EdgeKind", "RoomEdges", "RoomPoseGraph"]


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
