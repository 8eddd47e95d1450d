"""The room pose graph's pytree types, capacities and counts.

:class:`RoomPoseGraph` holds the room poses and a :class:`RoomEdges` table; every
array has a capacity along its leading axis (:func:`capacity_bucket`). Helpers here
move host values to the device without a per-shape compile and count live slots.
"""

from __future__ import annotations

from typing import Any

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..field_checks import is_traced
from ..sim3 import Sim3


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


def _sim3_params(value: Sim3 | Any, field: str) -> onp.ndarray:
    params = value.wxyz_xyz_logs if isinstance(value, Sim3) else value
    arr = onp.asarray(params)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[-1] != 8:
        raise field_error(field, None, f"wrong shape {arr.shape}, expected (*, 8) Sim3 parameters")
    return arr


def node_capacity(graph: RoomPoseGraph) -> int:
    """Number of node slots ``N`` (live or not)."""
    return int(graph.node_mask.shape[-1])


def edge_capacity(graph: RoomPoseGraph) -> int:
    """Number of edge slots ``E`` (valid or not)."""
    return int(graph.edges.valid.shape[-1])


def num_rooms(graph: RoomPoseGraph) -> jax.Array:
    """Number of live nodes (int32, batch axes kept; jittable)."""
    return jnp.sum(graph.node_mask, axis=-1, dtype=jnp.int32)


def num_edges(graph: RoomPoseGraph) -> jax.Array:
    """Number of valid edges (int32, batch axes kept; jittable)."""
    return jnp.sum(graph.edges.valid, axis=-1, dtype=jnp.int32)


def index_mask(indices: Any, size: int) -> jax.Array:
    """``(size,)`` bool, True at ``indices``; out-of-range (and negative) ones ignored."""
    idx = jnp.atleast_1d(jnp.asarray(indices, jnp.int32))
    idx = jnp.where((idx < 0) | (idx >= size), size, idx)
    return jnp.zeros((size,), bool).at[idx].set(True, mode="drop")


def _first_free(mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    free = ~mask
    return jnp.argmax(free).astype(jnp.int32), jnp.any(free)
