"""Loop closure: revisit detection and verified room merges (paper III.E).

Database
--------
:class:`RoomDatabase` holds the finalised rooms' per-image features, unit-normalised,
padded to ``(R, N, D)`` with masks, and the graph node of each room.

Detection (pure, jittable)
--------------------------
For a new room with image features ``Q`` ``(Nq, D)`` :func:`room_match_counts` counts,
per stored room ``r``, the image pairs ``(a, b)`` with cosine similarity
``<q_a, f_rb> > tau_s``. :func:`detect_loop_closure` makes room ``r`` a candidate when
that count exceeds ``tau_r``; the candidate with the largest count wins. The rooms
excluded from matching are the new room itself and its graph neighbours (they share
the overlap frames with it, so their similarity is trivially high).

Defaults (the paper gives no values): ``tau_s = 0.9`` -- same-place image pairs of
DINO/CLIP-like global features are typically above 0.9 while different rooms of one
building sit around 0.6-0.85 -- and ``tau_r = 10`` pairs (of up to 60 x 60).

Merge
-----
A candidate is merged, after geometric verification, by
:func:`lexisg_jax.rooms.loop_merge.merge_loop_closure`, which also updates this database.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from .cues import _NORM_EPS, check_features, normalize_features
from ..errors import field_error
from ..graph import RoomPoseGraph, capacity_bucket
from ..protocols import check_frame_ids
from .transition_edges import EdgeFusionParams

__all__ = [
    "DEFAULT_TAU_R",
    "DEFAULT_TAU_S",
    "LoopCandidate",
    "LoopClosureParams",
    "RoomDatabase",
    "database_add",
    "database_remove",
    "detect_loop_closure",
    "detect_loop_closure_in_graph",
    "empty_room_database",
    "incident_neighbours",
    "room_match_counts",
]

DEFAULT_TAU_S = 0.9
"""Cosine similarity above which an image pair counts as a match."""
DEFAULT_TAU_R = 10
"""A stored room is a candidate when more than this many image pairs match."""


@jdc.pytree_dataclass
class RoomDatabase:
    """Finalised rooms' image features, ``R`` room slots of ``N`` images of dim ``D``."""

    features: jax.Array
    """``(R, N, D)`` unit-norm image features (zero in padding)."""
    image_mask: jax.Array
    """``(R, N)`` bool."""
    frame_ids: jax.Array
    """``(R, N)`` int32 stream frame ids (-1 in padding)."""
    node: jax.Array
    """``(R,)`` int32 graph node of each room (-1 for a free slot)."""
    room_mask: jax.Array
    """``(R,)`` bool."""

    @property
    def dim(self) -> int:
        return int(self.features.shape[-1])


@dataclasses.dataclass(frozen=True)
class LoopClosureParams:
    """Settings of detection and of the verified merge (:mod:`lexisg_jax.rooms.loop_merge`)."""

    tau_s: float = DEFAULT_TAU_S
    tau_r: int = DEFAULT_TAU_R
    max_batch: int = 120
    """Most frames of the merged batch sent to the reconstructor (twice the paper's 60)."""
    keep_boundary: int = 3
    """First/last frames of each original room always kept in the merged batch."""
    max_pairs: int = 36
    """Most stored frame pairs fused into one re-estimated edge (the newest)."""
    max_rotation: float = 10.0
    """Geometric verification (:mod:`lexisg_jax.rooms.merge_check`): degrees between relative rotations."""
    max_scale_spread: float = 0.15
    """Geometric verification: spread of the camera-distance ratios."""
    min_overlap: float = 0.25
    """Geometric verification: share of the new room's points seen in the old room's frames."""
    fusion: EdgeFusionParams = dataclasses.field(default_factory=lambda: EdgeFusionParams(min_inliers=2))

@jdc.pytree_dataclass
class LoopCandidate:
    """Outcome of :func:`detect_loop_closure`."""

    found: jax.Array
    """``()`` bool."""
    slot: jax.Array
    """``()`` int32 database slot of the best candidate (-1 if none)."""
    node: jax.Array
    """``()`` int32 graph node of the best candidate (-1 if none)."""
    count: jax.Array
    """``()`` int32 matching pairs of the best candidate."""
    counts: jax.Array
    """``(R,)`` int32 matching pairs per slot (0 for excluded or empty slots)."""


# --- database -------------------------------------------------------------------


def empty_room_database(
    room_capacity: int = 8, image_capacity: int = 64, dim: int = 1024, dtype: object = None
) -> RoomDatabase:
    """A database with no room."""
    dtype = jnp.zeros(0).dtype if dtype is None else dtype
    return RoomDatabase(
        features=jnp.zeros((room_capacity, image_capacity, dim), dtype),
        image_mask=jnp.zeros((room_capacity, image_capacity), bool),
        frame_ids=jnp.full((room_capacity, image_capacity), -1, jnp.int32),
        node=jnp.full((room_capacity,), -1, jnp.int32),
        room_mask=jnp.zeros((room_capacity,), bool),
    )


def _pad_database(db: RoomDatabase, rooms: int, images: int) -> RoomDatabase:
    r0, n0 = db.image_mask.shape
    dr, dn = rooms - r0, images - n0
    if dr == 0 and dn == 0:
        return db
    pad = lambda x, v: jnp.pad(x, [(0, dr), (0, dn)] + [(0, 0)] * (x.ndim - 2), constant_values=v)  # noqa: E731
    return RoomDatabase(
        features=pad(db.features, 0),
        image_mask=pad(db.image_mask, False),
        frame_ids=pad(db.frame_ids, -1),
        node=jnp.pad(db.node, (0, dr), constant_values=-1),
        room_mask=jnp.pad(db.room_mask, (0, dr), constant_values=False),
    )


def database_add(
    db: RoomDatabase, node: int, features: object, frame_ids: object
) -> RoomDatabase:
    """Store a room (eager; grows the capacities to powers of two when needed).

    Raises LexisgError for features that are empty, of the wrong dimension or not
    finite, frame ids that do not match them, or a node already stored.
    """
    f = check_features(features, "features", dim=db.dim)
    ids = onp.asarray(check_frame_ids(frame_ids, f.shape[0], "frame_ids"))
    if int(node) < 0:
        raise field_error("node", None, f"{node} is negative")
    stored = onp.asarray(db.node)[onp.asarray(db.room_mask)]
    if int(node) in set(stored.tolist()):
        raise field_error("node", None, f"room {int(node)} is already in the database")
    r, n = db.image_mask.shape
    free = ~onp.asarray(db.room_mask)
    rooms = r if free.any() else capacity_bucket(r + 1)
    images = n if f.shape[0] <= n else capacity_bucket(f.shape[0])
    db = _pad_database(db, rooms, images)
    slot = int(onp.argmax(~onp.asarray(db.room_mask)))
    n = db.image_mask.shape[1]
    # Rows padded to the capacity on the host and one jitted write with a traced slot:
    # a stream of rooms of any size compiles the write once per capacity.
    row = onp.zeros((n, db.dim), dtype=onp.asarray(db.features).dtype)
    f64 = onp.asarray(f, onp.float64)
    row[: f.shape[0]] = f64 / onp.maximum(onp.linalg.norm(f64, axis=1, keepdims=True), _NORM_EPS)
    id_row = onp.full((n,), -1, onp.int32)
    id_row[: f.shape[0]] = ids
    return _database_set(db, jnp.asarray(slot, jnp.int32), jnp.asarray(row), jnp.arange(n) < f.shape[0],
                         jnp.asarray(id_row), jnp.asarray(int(node), jnp.int32))


@jax.jit
def _database_set(db: RoomDatabase, slot: jax.Array, row: jax.Array, mask: jax.Array, ids: jax.Array,
                  node: jax.Array) -> RoomDatabase:
    return RoomDatabase(
        features=db.features.at[slot].set(row),
        image_mask=db.image_mask.at[slot].set(mask),
        frame_ids=db.frame_ids.at[slot].set(ids),
        node=db.node.at[slot].set(node),
        room_mask=db.room_mask.at[slot].set(True),
    )


def database_remove(db: RoomDatabase, nodes: Sequence[int]) -> RoomDatabase:
    """Free the slots of the given graph nodes (pure; unknown nodes are ignored)."""
    return _database_remove(db, jnp.atleast_1d(jnp.asarray(nodes, jnp.int32)))


@jax.jit
def _database_remove(db: RoomDatabase, nodes_arr: jax.Array) -> RoomDatabase:
    hit = jnp.any(db.node[:, None] == nodes_arr[None, :], axis=-1) & db.room_mask
    return RoomDatabase(
        features=jnp.where(hit[:, None, None], 0.0, db.features).astype(db.features.dtype),
        image_mask=db.image_mask & ~hit[:, None],
        frame_ids=jnp.where(hit[:, None], -1, db.frame_ids),
        node=jnp.where(hit, -1, db.node),
        room_mask=db.room_mask & ~hit,
    )


# --- detection ------------------------------------------------------------------


def room_match_counts(
    db: RoomDatabase,
    features: jax.Array,
    mask: jax.Array | None = None,
    tau_s: float | jax.Array = DEFAULT_TAU_S,
) -> jax.Array:
    """``(R,)`` int32: image pairs with cosine similarity above ``tau_s``, per slot.

    ``features`` ``(Nq, D)`` (any norm), ``mask`` ``(Nq,)`` marks real rows. Jittable.
    Eagerly, raises LexisgError for empty, mismatched-dimension or non-finite features.
    """
    if not isinstance(features, jax.core.Tracer):
        check_features(features, "features", dim=db.dim)
    q = normalize_features(jnp.asarray(features, db.features.dtype))
    if mask is None:
        mask = jnp.ones(q.shape[:1], bool)
    r, n, d = db.features.shape
    # One (Nq, D) x (D, R N) product (faster than a batched einsum over rooms).
    sim = (q @ db.features.reshape(r * n, d).T).reshape(q.shape[0], r, n)
    hit = (sim > tau_s) & mask[:, None, None] & db.image_mask[None, :, :]
    counts = jnp.sum(hit, axis=(0, 2), dtype=jnp.int32)
    return jnp.where(db.room_mask, counts, 0)


def incident_neighbours(graph: RoomPoseGraph, node: jax.Array) -> jax.Array:
    """``(N,)`` bool: live nodes sharing a valid edge with ``node``; jittable."""
    n = graph.node_mask.shape[0]
    e = graph.edges
    nb = jnp.zeros((n,), bool)
    nb = nb.at[jnp.where(e.valid & (e.i == node), e.j, n)].set(True, mode="drop")
    nb = nb.at[jnp.where(e.valid & (e.j == node), e.i, n)].set(True, mode="drop")
    return nb & graph.node_mask


def detect_loop_closure(
    db: RoomDatabase,
    features: jax.Array,
    mask: jax.Array | None = None,
    exclude: jax.Array | None = None,
    tau_s: float | jax.Array = DEFAULT_TAU_S,
    tau_r: int | jax.Array = DEFAULT_TAU_R,
) -> LoopCandidate:
    """Best stored room with more than ``tau_r`` matching pairs; jittable.

    ``exclude`` ``(R,)`` bool removes slots from matching (see
    :func:`detect_loop_closure_in_graph` for the usual exclusions).
    """
    counts = room_match_counts(db, features, mask, tau_s)
    if exclude is not None:
        counts = jnp.where(exclude, 0, counts)
    eligible = db.room_mask & (counts > tau_r)
    best = jnp.argmax(jnp.where(eligible, counts, -1)).astype(jnp.int32)
    found = jnp.any(eligible)
    return LoopCandidate(
        found=found,
        slot=jnp.where(found, best, -1),
        node=jnp.where(found, db.node[best], -1),
        count=jnp.where(found, counts[best], 0),
        counts=counts,
    )


def detect_loop_closure_in_graph(
    db: RoomDatabase,
    graph: RoomPoseGraph,
    node: jax.Array,
    features: jax.Array,
    mask: jax.Array | None = None,
    tau_s: float | jax.Array = DEFAULT_TAU_S,
    tau_r: int | jax.Array = DEFAULT_TAU_R,
) -> LoopCandidate:
    """:func:`detect_loop_closure` excluding ``node`` and its graph neighbours; jittable."""
    nb = incident_neighbours(graph, node)
    n = nb.shape[0]
    slot_node = db.node
    exclude = (slot_node == node) | nb[jnp.clip(slot_node, 0, n - 1)] & (slot_node >= 0)
    return detect_loop_closure(db, features, mask, exclude, tau_s, tau_r)

