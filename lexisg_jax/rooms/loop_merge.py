"""A verified loop-closure merge of two rooms (paper III.E); eager, host side.

When :func:`lexisg_jax.rooms.loop_closure.detect_loop_closure` finds that a new room
revisits a stored one, :func:`merge_loop_closure`

1. picks the **merged batch**: the union of both rooms' frames, at most
   ``max_batch``, keeping each room's first and last ``keep_boundary`` frames and the
   frames of the stored pairs of every edge of either room (:func:`merged_batch`);
   the merged room must start at the old room's first frame (its anchor);
2. **reconstructs** it once (the one model call of a merge); frames the model leaves
   unregistered are dropped from the merged room (``reconstruct`` returns only the
   registered ones, re-anchored on the first), as in a room batch; a frame of the old
   room must register first (the merged room's frame is that camera);
3. **verifies** it geometrically (:func:`lexisg_jax.rooms.merge_check.merge_disagreement`):
   it agrees with each room's own reconstruction, and the two visits overlap in it;
4. **re-estimates every edge** of either room against the merged room from the
   edge's stored frame pairs (:func:`lexisg_jax.rooms.edges.fuse_stored_pairs`, the
   scale ratio from the depth of shared frames); edges to the same neighbour in the
   same direction become one edge from their newest ``max_pairs`` pairs; an edge
   between the two merged rooms disappears;
5. places the merged room at the old room's pose times its first camera's pose in the
   old room (the identity where the old anchor registered) times the two reconstructions'
   unit ratio, and applies the graph surgery (:func:`apply_merge`: both nodes
   replaced by one, every re-estimated edge added as
   :data:`~lexisg_jax.graph.EdgeKind.LOOP_CLOSURE`) and updates the database.

The merge is accepted only if every step holds; otherwise graph and database are
returned unchanged with the reason (:class:`MergeResult`).

Rooms and edges are read through small protocols (:class:`MergeRoom`,
:class:`StoredEdge`): the mapper's host-side records satisfy them.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Mapping, Optional, Protocol, Sequence, Tuple

import numpy as onp
from jax import numpy as jnp

from ..graph import EdgeKind, RoomPoseGraph, add_edge, merge_rooms, reserve
from .loop_closure import LoopClosureParams, RoomDatabase, database_add, database_remove
from .merge_check import merge_disagreement
from ..protocols import RoomReconstruction
from .edges import fuse_stored_pairs, scale_ratio
from ..sim3 import Sim3

__all__ = ["NEW_ROOM", "MergeResult", "MergeRoom", "MergedEdge", "StoredEdge", "apply_merge", "merge_loop_closure",
           "merged_batch"]

NEW_ROOM = -1
"""Stands for the merged room in :attr:`MergedEdge.a` / :attr:`MergedEdge.b`."""


class MergeRoom(Protocol):
    """What a merge reads of a room (host-side numpy)."""

    id: int
    """The caller's room id (edges refer to rooms by it)."""
    node: int
    """Its node in the room graph."""
    frame_ids: onp.ndarray
    """``(F,)`` stream ids in batch order (frame 0 anchors the room)."""
    local_poses: onp.ndarray
    """``(F, 8)`` camera-to-room Sim(3) parameters."""
    images: Optional[onp.ndarray]
    """``(F, H, W, 3)`` uint8 (needed for the two merged rooms)."""
    features: Optional[onp.ndarray]
    """``(F, D)`` image features (needed for the two merged rooms)."""
    boundary_depth: Dict[int, onp.ndarray]
    """Depth maps of its boundary frames (stream id -> ``(H, W)``)."""


class StoredEdge(Protocol):
    """A room-room edge with the frame pairs it was fused from."""

    a: int
    b: int
    p_ids: onp.ndarray
    q_ids: onp.ndarray
    T_pq: onp.ndarray
    pair_valid: onp.ndarray


@dataclasses.dataclass(frozen=True)
class MergedEdge:
    """An edge re-estimated against the merged room (``NEW_ROOM`` names it)."""

    a: int
    b: int
    measured: onp.ndarray
    """``(8,)`` fused ``Z_ab``."""
    sqrt_info: onp.ndarray
    """``(7, 7)``."""
    p_ids: onp.ndarray
    q_ids: onp.ndarray
    T_pq: onp.ndarray
    pair_valid: onp.ndarray
    inliers: int
    sources: Tuple[Tuple[int, int], ...]
    """``(a, b)`` of the stored edges it replaces."""


@dataclasses.dataclass(frozen=True)
class MergeResult:
    """Outcome of :func:`merge_loop_closure`; graph and database unchanged when rejected."""

    accepted: bool
    reason: str
    """Why the merge was rejected ("" when accepted)."""
    graph: RoomPoseGraph
    database: RoomDatabase
    node: int = -1
    """The merged room's node (-1 when rejected)."""
    reconstruction: Optional[RoomReconstruction] = None
    positions: onp.ndarray = dataclasses.field(default_factory=lambda: onp.zeros(0, onp.int64))
    """Positions of the merged batch into ``concat(old, new)`` frames."""
    boundary_depth: Dict[int, onp.ndarray] = dataclasses.field(default_factory=dict)
    """Depth of the merged room on both rooms' boundary frames."""
    edges: Tuple[MergedEdge, ...] = ()


def merged_batch(old_ids: onp.ndarray, new_ids: onp.ndarray, max_batch: int, keep_boundary: int,
                 required: Sequence[int] = ()) -> onp.ndarray:
    """Positions into ``concat(old_ids, new_ids)`` of the merged batch, in stream order.

    Each stream id once; when more than ``max_batch`` remain, each room's first and
    last ``keep_boundary`` frames and the ``required`` ids are kept and the rest
    spread evenly over the free slots.
    """
    old_ids, new_ids = onp.asarray(old_ids), onp.asarray(new_ids)
    ids = onp.concatenate([old_ids, new_ids])
    order = onp.argsort(ids, kind="stable")
    _, first = onp.unique(ids[order], return_index=True)
    uniq = order[first]  # positions of unique ids, ascending id
    if uniq.size <= max_batch:
        return uniq
    nb = int(keep_boundary)
    req_ids = {int(f) for f in required}
    for part in (old_ids, new_ids):
        f = part.size
        req_ids.update(int(part[k]) for k in list(range(min(nb, f))) + list(range(max(f - nb, 0), f)))
    req = [k for k in uniq if int(ids[k]) in req_ids]
    rest = [k for k in uniq if int(ids[k]) not in req_ids]
    slots = max(int(max_batch) - len(req), 0)
    pick = [rest[int(i)] for i in onp.linspace(0, len(rest) - 1, slots).round().astype(int)] if slots and rest else []
    return onp.asarray(sorted(set(req) | set(pick), key=lambda k: ids[k]), onp.int64)


def apply_merge(graph: RoomPoseGraph, a: int, b: int, pose: Sim3, edges: Sequence[MergedEdge]
                ) -> Tuple[RoomPoseGraph, object]:
    """Replace nodes ``a`` and ``b`` by one node at ``pose`` and add ``edges``.

    :func:`~lexisg_jax.graph.merge_rooms` deletes every edge of ``a`` and ``b``; each
    edge's ``a``/``b`` is then a graph node, or :data:`NEW_ROOM` for the merged node, and
    is added as :data:`~lexisg_jax.graph.EdgeKind.LOOP_CLOSURE`. Eager (grows the
    capacities when needed). Returns ``(graph, new_node)``.
    """
    graph = reserve(graph, extra_nodes=1, extra_edges=len(edges))
    graph, new = merge_rooms(graph, a, b, pose)
    for e in edges:
        i = new if e.a == NEW_ROOM else e.a
        j = new if e.b == NEW_ROOM else e.b
        graph = add_edge(graph, i, j, Sim3(jnp.asarray(e.measured)), jnp.asarray(e.sqrt_info), EdgeKind.LOOP_CLOSURE)
    return graph, new


def _host(x) -> onp.ndarray:
    return onp.array(x, onp.float64, copy=True)


def merge_loop_closure(
    graph: RoomPoseGraph,
    database: RoomDatabase,
    old: MergeRoom,
    new: MergeRoom,
    rooms: Mapping[int, MergeRoom],
    edges: Sequence[StoredEdge],
    reconstruct: Callable[[onp.ndarray, onp.ndarray], Tuple[Optional[RoomReconstruction], str]],
    params: LoopClosureParams = LoopClosureParams(),
) -> MergeResult:
    """Merge room ``new`` into the earlier room ``old`` if verification holds (see the module docstring).

    ``rooms`` maps room id -> room for every neighbour of either room; ``edges`` are the
    live edges of the map (those of either room are re-estimated); ``reconstruct``
    maps ``(images (F, H, W, 3), stream ids (F,))`` to ``(reconstruction, "")`` or
    ``(None, why)`` (it must not raise for a model failure); the reconstruction may hold
    only the frames that registered, in the given order. Both rooms must be stored
    in ``database`` under their nodes; on acceptance they are replaced by the merged
    room's node.
    """
    def reject(reason: str, recon: Optional[RoomReconstruction] = None) -> MergeResult:
        return MergeResult(False, reason, graph, database, reconstruction=recon)

    pair = (old.id, new.id)
    affected = [e for e in edges if e.a in pair or e.b in pair]
    required = [int(f) for e in affected if e.a in pair for f in e.p_ids]
    required += [int(f) for e in affected if e.b in pair for f in e.q_ids]
    pos = merged_batch(old.frame_ids, new.frame_ids, params.max_batch, params.keep_boundary, required)
    ids = onp.concatenate([old.frame_ids, new.frame_ids])[pos]
    if int(ids[0]) != int(old.frame_ids[0]):
        return reject(f"the merged batch starts at frame {int(ids[0])}, not at the old room's anchor "
                      f"frame {int(old.frame_ids[0])}")
    images = onp.concatenate([old.images, new.images])[pos]
    recon, why = reconstruct(images, ids)
    if recon is None:
        return reject(f"reconstruction failed: {why}")
    got = onp.asarray(recon.frame_ids)
    if got.size != ids.size:  # frames the model left unregistered were dropped from it
        keep = onp.isin(ids, got)
        if not onp.array_equal(ids[keep], got):
            return reject("the reconstruction returned frames that are not the merged batch's")
        if not keep.any() or int(ids[keep][0]) not in set(old.frame_ids.tolist()):
            return reject("no frame of the old room registered ahead of the new room's in the merged batch", recon)
        pos, ids, images = pos[keep], ids[keep], images[keep]
    why = merge_disagreement(
        ids, _host(recon.poses.wxyz_xyz_logs), _host(recon.depth), _host(recon.intrinsics), images,
        old.frame_ids, old.local_poses, new.frame_ids, new.local_poses,
        params.max_rotation, params.max_scale_spread, params.min_overlap)
    if why is not None:
        return reject(why, recon)
    poses = _host(recon.poses.wxyz_xyz_logs)
    depth = onp.asarray(recon.depth)
    all_depth = {int(f): depth[k] for k, f in enumerate(ids.tolist())}
    boundary = {f: d.astype(onp.float32) for f, d in all_depth.items()
                if f in old.boundary_depth or f in new.boundary_depth}

    # Edges to the same neighbour in the same direction: one edge from all their pairs.
    groups: Dict[Tuple[int, bool], List[StoredEdge]] = {}
    for e in affected:
        other = e.b if e.a in pair else e.a
        if other in pair:
            continue  # an edge between the two merged rooms disappears
        groups.setdefault((other, e.a == other), []).append(e)
    cap = int(params.max_pairs)
    merged: List[MergedEdge] = []  # in room ids
    on_nodes: List[MergedEdge] = []  # the same, in graph nodes
    for (other, into_new), group in groups.items():
        k = rooms[other]
        # copies, so the edge owns exactly its last `cap` pairs
        p_ids = onp.concatenate([e.p_ids for e in group])[-cap:].copy()
        q_ids = onp.concatenate([e.q_ids for e in group])[-cap:].copy()
        t_pq = onp.concatenate([e.T_pq for e in group])[-cap:].copy()
        valid = onp.concatenate([e.pair_valid for e in group])[-cap:].copy()
        if into_new:  # k -> merged
            ratio = scale_ratio(k.boundary_depth, all_depth)
            fused = fuse_stored_pairs(k.frame_ids, k.local_poses, ids, poses, p_ids, q_ids, t_pq, valid, ratio,
                                      cap, params.max_batch, params.fusion)
        else:  # merged -> k
            ratio = scale_ratio(all_depth, k.boundary_depth)
            fused = fuse_stored_pairs(ids, poses, k.frame_ids, k.local_poses, p_ids, q_ids, t_pq, valid, ratio,
                                      cap, params.max_batch, params.fusion)
        if fused is None:
            return reject(f"edge to room {other} could not be re-estimated", recon)
        edge = MergedEdge(
            k.id if into_new else NEW_ROOM, NEW_ROOM if into_new else k.id,
            _host(fused.measured.wxyz_xyz_logs), _host(fused.sqrt_info),
            p_ids, q_ids, t_pq, valid, int(fused.inlier_count), tuple((e.a, e.b) for e in group))
        merged.append(edge)
        on_nodes.append(dataclasses.replace(edge, a=k.node if into_new else NEW_ROOM,
                                            b=NEW_ROOM if into_new else k.node))

    # The merged room's frame is its first camera: the old room's anchor, or, where that
    # frame did not register, the old room's first frame that did (its pose in the old room).
    ratio = scale_ratio(old.boundary_depth, all_depth) or 1.0
    rel = Sim3(jnp.asarray([1.0, 0, 0, 0, 0, 0, 0, onp.log(ratio)]))
    first = Sim3(jnp.asarray(_host(old.local_poses[list(old.frame_ids.tolist()).index(int(ids[0]))])))
    pose = Sim3(jnp.asarray(onp.asarray(graph.poses.wxyz_xyz_logs)[old.node])) @ first @ rel
    new_graph, node = apply_merge(graph, old.node, new.node, pose, on_nodes)
    node = int(node)
    feats = onp.concatenate([old.features, new.features])[pos]
    db = database_add(database_remove(database, [old.node, new.node]), node, feats, ids)
    return MergeResult(True, "", new_graph, db, node, recon, pos, boundary, tuple(merged))
