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

Merge (eager: it calls the reconstructor)
-----------------------------------------
:func:`merge_loop_closure` follows the paper: the union of both rooms' frames
(subsampled to ``max_batch`` keeping each room's first and last ``keep_boundary``
frames) is reconstructed again, giving a candidate room. For every room ``k`` with an
edge to either original, a new edge candidate->k is estimated with the transition
edge estimator (:func:`~lexisg_jax.transition_edges.estimate_transition_edge`) from
the ``pairs_per_edge`` frame pairs closest in time (boundary frames; shared overlap
frames give pairs of identical images). The merge is accepted only if the candidate is
finite, its placement in the world can be fused, and *every* neighbour edge is valid.
Then both nodes are removed, their edges deleted, the candidate added (pose from the
first original room and the frames it shares with the candidate, fused the same way),
connected to the neighbours by :data:`~lexisg_jax.graph.EdgeKind.LOOP_CLOSURE` edges,
and the database updated. Otherwise graph and database are returned unchanged.
The graph surgery itself is :func:`apply_merge` (pure given its inputs).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from .cues import check_features, normalize_features
from .errors import field_error
from .graph import (
    EdgeKind,
    RoomPoseGraph,
    add_edge,
    capacity_bucket,
    merge_rooms,
    reserve,
)
from .protocols import PairEstimate, Reconstructor, RoomReconstruction, check_frame_ids
from .sim3 import Sim3
from .transition_edges import EdgeFusionParams, FusedEdge, estimate_transition_edge, fuse_sim3

__all__ = [
    "DEFAULT_TAU_R",
    "DEFAULT_TAU_S",
    "LoopCandidate",
    "LoopClosureParams",
    "MergeResult",
    "RoomDatabase",
    "apply_merge",
    "database_add",
    "database_remove",
    "detect_loop_closure",
    "empty_room_database",
    "incident_neighbours",
    "merge_loop_closure",
    "room_match_counts",
    "verification_pairs",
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
    """Settings of detection and merge (defaults documented in the module docstring)."""

    tau_s: float = DEFAULT_TAU_S
    tau_r: int = DEFAULT_TAU_R
    max_batch: int = 60
    """Most frames the merged batch sends to the reconstructor (paper: 60)."""
    keep_boundary: int = 3
    """First/last frames of each original room always kept in the merged batch."""
    pairs_per_edge: int = 9
    """Frame pairs per neighbour edge (those closest in time)."""
    fusion: EdgeFusionParams = dataclasses.field(default_factory=EdgeFusionParams)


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
    row = onp.zeros((n, db.dim), dtype=onp.asarray(db.features).dtype)
    row[: f.shape[0]] = onp.asarray(normalize_features(jnp.asarray(f, row.dtype)))
    id_row = onp.full((n,), -1, onp.int32)
    id_row[: f.shape[0]] = ids
    return RoomDatabase(
        features=db.features.at[slot].set(jnp.asarray(row)),
        image_mask=db.image_mask.at[slot].set(jnp.arange(n) < f.shape[0]),
        frame_ids=db.frame_ids.at[slot].set(jnp.asarray(id_row)),
        node=db.node.at[slot].set(int(node)),
        room_mask=db.room_mask.at[slot].set(True),
    )


def database_remove(db: RoomDatabase, nodes: Sequence[int]) -> RoomDatabase:
    """Free the slots of the given graph nodes (pure; unknown nodes are ignored)."""
    nodes_arr = jnp.atleast_1d(jnp.asarray(nodes, jnp.int32))
    hit = jnp.any(db.node[:, None] == nodes_arr[None, :], axis=-1) & db.room_mask
    return RoomDatabase(
        features=jnp.where(hit[:, None, None], 0.0, db.features).astype(db.features.dtype),
        image_mask=db.image_mask & ~hit[:, None],
        frame_ids=jnp.where(hit[:, None], -1, db.frame_ids),
        node=jnp.where(hit, -1, db.node),
        room_mask=db.room_mask & ~hit,
    )


def _database_room(db: RoomDatabase, node: int) -> Tuple[onp.ndarray, onp.ndarray]:
    """(features (n, D), frame_ids (n,)) of a stored node (eager)."""
    hits = onp.flatnonzero(onp.asarray(db.room_mask) & (onp.asarray(db.node) == int(node)))
    if hits.size == 0:
        raise field_error("node", None, f"room {int(node)} is not in the database")
    slot = int(hits[0])
    mask = onp.asarray(db.image_mask[slot])
    return onp.asarray(db.features[slot])[mask], onp.asarray(db.frame_ids[slot])[mask]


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


__all__.append("detect_loop_closure_in_graph")


# --- merge --------------------------------------------------------------------------


def verification_pairs(
    frames_c: jax.Array, frames_k: jax.Array, num_pairs: int
) -> Tuple[jax.Array, jax.Array]:
    """The ``num_pairs`` (static) frame pairs of two rooms closest in stream time.

    ``frames_c`` ``(Fc,)`` and ``frames_k`` ``(Fk,)`` are stream frame ids; returns batch
    indices ``(p_idx, q_idx)`` into them, ordered by ``|frames_c[p] - frames_k[q]|``
    (ties by ``p`` then ``q``). ``num_pairs`` is clipped to ``Fc * Fk``. Jittable.
    """
    fc, fk = frames_c.shape[0], frames_k.shape[0]
    gap = jnp.abs(
        jnp.asarray(frames_c, jnp.int32)[:, None] - jnp.asarray(frames_k, jnp.int32)[None, :]
    ).ravel()
    count = min(int(num_pairs), fc * fk)
    order = jnp.argsort(gap, stable=True)[:count]
    return (order // fk).astype(jnp.int32), (order % fk).astype(jnp.int32)


def _merged_frames(
    ids_a: onp.ndarray, ids_b: onp.ndarray, max_batch: int, keep: int
) -> onp.ndarray:
    """Sorted union of two rooms' frame ids, at most ``max_batch``, boundaries kept."""
    union = onp.union1d(ids_a, ids_b)
    if union.size <= max_batch:
        return union
    sa, sb = onp.sort(ids_a), onp.sort(ids_b)
    k = max(int(keep), 1)
    kept = onp.union1d(
        onp.concatenate([sa[:k], sa[-k:]]), onp.concatenate([sb[:k], sb[-k:]])
    )
    if kept.size >= max_batch:
        raise field_error(
            "max_batch", None, f"{max_batch} cannot hold the {kept.size} boundary frames kept"
        )
    rest = onp.setdiff1d(union, kept)
    m = max_batch - kept.size
    pick = rest[((2 * onp.arange(m) + 1) * rest.size) // (2 * m)]
    return onp.union1d(kept, pick)


@dataclasses.dataclass(frozen=True)
class MergeResult:
    """Outcome of :func:`merge_loop_closure` (the inputs are unchanged when rejected)."""

    accepted: bool
    reason: str
    """Why the merge was rejected ("" when accepted)."""
    graph: RoomPoseGraph
    database: RoomDatabase
    node: int
    """The candidate's node index (-1 when rejected)."""
    reconstruction: Optional[RoomReconstruction]
    """The candidate room (None if the reconstructor was not reached)."""
    edges: Dict[int, FusedEdge]
    """Neighbour -> verified (or failed) edge candidate->neighbour."""


def apply_merge(
    graph: RoomPoseGraph,
    a: int,
    b: int,
    pose: Sim3,
    neighbours: Sequence[int],
    edges: Sequence[FusedEdge],
) -> Tuple[RoomPoseGraph, jax.Array]:
    """Replace rooms ``a`` and ``b`` by one room and connect it to ``neighbours``.

    Uses :func:`~lexisg_jax.graph.merge_rooms` (which deletes every edge of ``a`` and
    ``b``) and adds one :data:`EdgeKind.LOOP_CLOSURE` edge ``new -> k`` per neighbour
    with the fused measurement and square-root information. Eager (grows the edge
    capacity when needed). Returns ``(graph, new_index)``.
    """
    if len(neighbours) != len(edges):
        raise field_error("edges", None, f"{len(edges)} edges for {len(neighbours)} neighbours")
    graph = reserve(graph, extra_nodes=1, extra_edges=len(edges))
    graph, new = merge_rooms(graph, a, b, pose)
    for k, edge in zip(neighbours, edges):
        graph = add_edge(
            graph, new, int(k), edge.measured, edge.sqrt_info, EdgeKind.LOOP_CLOSURE
        )
    return graph, new


def _neighbours_of(graph: RoomPoseGraph, nodes: Sequence[int]) -> List[int]:
    ei = onp.asarray(graph.edges.i)
    ej = onp.asarray(graph.edges.j)
    valid = onp.asarray(graph.edges.valid)
    out: set[int] = set()
    for n in nodes:
        out.update(ej[valid & (ei == n)].tolist())
        out.update(ei[valid & (ej == n)].tolist())
    return sorted(out - set(int(n) for n in nodes))


def merge_loop_closure(
    graph: RoomPoseGraph,
    database: RoomDatabase,
    rooms: Mapping[int, RoomReconstruction],
    new_node: int,
    match_node: int,
    reconstructor: Reconstructor,
    load_images: Callable[[onp.ndarray], jax.Array],
    params: LoopClosureParams | None = None,
) -> MergeResult:
    """Try to merge ``new_node`` with ``match_node`` (paper III.E); eager.

    Parameters
    ----------
    graph, database
        The room pose graph and the loop-closure database (both rooms stored).
    rooms
        Graph node -> that room's reconstruction (its frame ids and camera-to-room
        poses are used); must hold both rooms and every neighbour of either.
    reconstructor
        Used for the merged batch (``reconstruct``) and the verification pairs
        (``relative_pose``).
    load_images
        Stream frame ids ``(F,)`` -> images ``(F, H, W, 3)``.

    Returns a :class:`MergeResult`; when rejected, ``graph`` and ``database`` are the
    inputs, unchanged, and ``reason`` says why. ``rooms`` is not modified: on
    acceptance the caller stores ``result.reconstruction`` under ``result.node`` and
    drops the two originals.
    """
    params = LoopClosureParams() if params is None else params
    a, b = int(new_node), int(match_node)
    if a == b:
        raise field_error("match_node", None, f"cannot merge room {a} with itself")
    mask = onp.asarray(graph.node_mask)
    for name, n in (("new_node", a), ("match_node", b)):
        if not (0 <= n < mask.shape[0]) or not mask[n]:
            raise field_error(name, None, f"room {n} is not a live node")
    neighbours = _neighbours_of(graph, [a, b])
    for n in [a, b] + neighbours:
        if n not in rooms:
            raise field_error("rooms", n, "no reconstruction for this room")
    feats_a, ids_a = _database_room(database, a)
    feats_b, ids_b = _database_room(database, b)

    def reject(reason: str, rec: Optional[RoomReconstruction] = None,
               edges: Optional[Dict[int, FusedEdge]] = None) -> MergeResult:
        return MergeResult(False, reason, graph, database, -1, rec, edges or {})

    frames = _merged_frames(
        onp.asarray(rooms[a].frame_ids), onp.asarray(rooms[b].frame_ids),
        params.max_batch, params.keep_boundary,
    )
    cand = reconstructor.reconstruct(load_images(frames), jnp.asarray(frames, jnp.int32))
    if not isinstance(cand, RoomReconstruction):
        raise field_error("reconstructor.reconstruct()", None, "did not return a RoomReconstruction")
    if not cand.is_finite():
        return reject("merged reconstruction is not finite", cand)
    cand_ids = onp.asarray(cand.frame_ids)

    # Placement: each frame shared with room a gives T_a_c = T_a_f @ T_c_f^-1 (eq. 2
    # with T_pq = identity); fused like a transition edge.
    ids_room_a = onp.asarray(rooms[a].frame_ids)
    shared, pa, pc = onp.intersect1d(ids_room_a, cand_ids, return_indices=True)
    if shared.size == 0:
        return reject("merged batch shares no frame with the new room", cand)
    dtype = cand.poses.wxyz_xyz_logs.dtype
    ident = PairEstimate(
        T_pq=Sim3(
            jnp.broadcast_to(jnp.asarray([1.0, 0, 0, 0, 0, 0, 0, 0], dtype), (shared.size, 8))
        ),
        confidence=jnp.ones((shared.size,), dtype),
        valid=jnp.ones((shared.size,), bool),
    )
    place = estimate_transition_edge(
        rooms[a].poses,
        cand.poses,
        jnp.asarray(pa, jnp.int32),
        jnp.asarray(pc, jnp.int32),
        ident,
        jdc.replace(params.fusion, min_inliers=1),
    )
    if not bool(place.valid):
        return reject("could not place the merged room in the world frame", cand)
    pose_a = jax.tree.map(lambda x: x[a], graph.poses)
    pose_c = pose_a @ place.measured

    edges: Dict[int, FusedEdge] = {}
    for k in neighbours:
        ids_k = onp.asarray(rooms[k].frame_ids)
        p_idx, q_idx = verification_pairs(
            jnp.asarray(cand_ids), jnp.asarray(ids_k), params.pairs_per_edge
        )
        pairs = reconstructor.relative_pose(
            load_images(cand_ids[onp.asarray(p_idx)]), load_images(ids_k[onp.asarray(q_idx)])
        )
        if not isinstance(pairs, PairEstimate):
            raise field_error("reconstructor.relative_pose()", None, "did not return a PairEstimate")
        if not pairs.is_finite():
            return reject(f"non-finite pair estimate for neighbour room {k}", cand, edges)
        edge = estimate_transition_edge(cand.poses, rooms[k].poses, p_idx, q_idx, pairs, params.fusion)
        edges[k] = edge
        if not bool(edge.valid):
            why = "" if bool(edge.consistent) else (
                ", inconsistent: inlier spread "
                f"{onp.round(onp.asarray(edge.spread), 3).tolist()} beyond the limits"
            )
            return reject(
                f"no valid edge to neighbour room {k} ({int(edge.inlier_count)} inlier pairs{why})",
                cand, edges,
            )

    new_graph, new_idx = apply_merge(graph, a, b, pose_c, neighbours, [edges[k] for k in neighbours])
    new_idx = int(new_idx)
    feats = onp.concatenate([feats_a, feats_b])
    ids = onp.concatenate([ids_a, ids_b])
    _, first = onp.unique(ids, return_index=True)
    lookup = dict(zip(ids[first].tolist(), feats[first]))
    missing = [f for f in cand_ids.tolist() if f not in lookup]
    if missing:
        raise field_error("reconstruction.frame_ids", None, f"frames {missing} not in either room")
    db = database_remove(database, [a, b])
    db = database_add(db, new_idx, onp.stack([lookup[f] for f in cand_ids.tolist()]), cand_ids)
    return MergeResult(True, "", new_graph, db, new_idx, cand, edges)
