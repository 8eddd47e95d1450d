"""Loop closure in the mapper (paper III.E): the candidate from the room database, and a
verified merge applied to the state and the frame store.

:func:`loop_candidate` runs the one jitted
:func:`~lexisg_jax.rooms.loop_closure.detect_loop_closure` over the padded database;
:func:`~lexisg_jax.rooms.loop_merge.merge_loop_closure` (called by the driver, as it
reconstructs the merged batch) verifies the merge; :func:`merge_applied` then applies
the :func:`~lexisg_jax.mapper.transitions.rooms_merged` transition and records the
merged room and its re-estimated edges in the frame store.
"""

from __future__ import annotations

from typing import Any, Callable, List, Optional, Tuple

import numpy as onp
from jax import numpy as jnp

from ..graph import EdgeKind
from ..rooms.loop_closure import RoomDatabase
from ..rooms.loop_merge import NEW_ROOM, MergeResult
from .config import MapperConfig
from .room_batch import room_data
from .store import EdgePairs, RoomFrames
from .transitions import MapState, rooms_merged

__all__ = ["loop_candidate", "merge_applied"]


def loop_candidate(db: RoomDatabase, live: List[RoomFrames], room: RoomFrames, config: MapperConfig,
                   detect: Callable[..., Any]) -> Optional[RoomFrames]:
    """The stored live room that ``room`` revisits, or None. The room itself and the last
    ``loop_exclude_recent`` live rooms before it (they share its boundary) are excluded."""
    recent = [r for r in live if r.id < room.id]
    k = config.loop_exclude_recent
    excluded = {room.node} | {r.node for r in (recent[-k:] if k else [])}
    n = db.image_mask.shape[1]
    query = onp.zeros((n, db.dim))
    query[: room.features.shape[0]] = room.features
    cand = detect(db, jnp.asarray(query), jnp.arange(n) < room.features.shape[0],
                  jnp.asarray(onp.isin(onp.asarray(db.node), list(excluded))), config.tau_s, config.tau_r)
    if not bool(cand.found):
        return None
    node = int(cand.node)
    return next(r for r in live if r.node == node)


def merge_applied(state: MapState, store: List[RoomFrames], pairs: List[EdgePairs], old: RoomFrames,
                  new: RoomFrames, res: MergeResult, config: MapperConfig) -> Tuple[MapState, RoomFrames]:
    """Apply an accepted merge: the new state, and the merged room (appended to ``store``;
    its re-estimated edges appended to ``pairs``, the two rooms' edges retired)."""
    pos = res.positions
    merged = RoomFrames(
        id=len(store), frame_ids=onp.concatenate([old.frame_ids, new.frame_ids])[pos],
        segment=(min(old.segment[0], new.segment[0]), max(old.segment[1], new.segment[1])),
        features=onp.concatenate([old.features, new.features])[pos],
        images=onp.concatenate([old.images, new.images])[pos], merged_from=(old.id, new.id),
    )
    points = room_data(config, merged, res.reconstruction)
    merged.boundary_depth = res.boundary_depth
    merged.node = res.node
    e = state.scene.rooms.edges
    kind, z, info = onp.asarray(e.kind), onp.asarray(e.measured.wxyz_xyz_logs), onp.asarray(e.sqrt_info)
    for p in pairs:
        if p.slot >= 0 and (p.a in (old.id, new.id) or p.b in (old.id, new.id)):
            p.retire(kind[p.slot], z[p.slot], info[p.slot])  # superseded: provenance only
    state = rooms_merged(state, res.graph, res.database, old.node, new.node, res.node,
                         (int(merged.segment[0]), int(merged.segment[1]) + 1), points)
    for room in (old, new):
        room.merged_into, room.node = merged.id, -1
        room.drop_bulk()  # superseded by the merged room: keep only the small records
    store.append(merged)
    g = res.graph.edges
    gi, gj, gv, gk = (onp.asarray(g.i), onp.asarray(g.j), onp.asarray(g.valid), onp.asarray(g.kind))
    for m in res.edges:
        a = merged.id if m.a == NEW_ROOM else m.a
        b = merged.id if m.b == NEW_ROOM else m.b
        slot = int(onp.flatnonzero(gv & (gi == store[a].node) & (gj == store[b].node)
                                   & (gk == EdgeKind.LOOP_CLOSURE))[0])
        src = ", ".join(f"{x}->{y}" for x, y in m.sources)
        pairs.append(EdgePairs(a, b, slot, m.p_ids, m.q_ids, m.T_pq, m.pair_valid, inliers=m.inliers,
                               note=f"re-estimated from edge(s) {src} after merging rooms {old.id} and {new.id}"))
    return state, merged
