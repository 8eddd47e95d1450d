"""Global optimisation of the map's room graph (paper III.G), as one step on the state.

:func:`optimise_map` solves :func:`~lexisg_jax.mapper.transitions.live_graph` (the live
rooms) and hands the poses to :func:`~lexisg_jax.mapper.transitions.poses_optimised`.
Exact shortcuts: a graph without a cycle is solved by composing its edges from the
anchor (zero cost); and when the only change since the last solve is a new room joined
by one transition edge at the composed pose (a leaf), the previous optimum extended by
that pose is still the optimum (the new edge's residual is zero and no other term
changed), so LM is not rerun.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import jax_dataclasses as jdc
import numpy as onp

from ..errors import LexisgError
from ..graph import EdgeKind, RoomPoseGraph
from ..optim import OptimizerConfig, optimize
from ..sim3 import Sim3
from .records import compose_params
from .transitions import MapState, live_graph, poses_optimised

__all__ = ["optimise_map"]


def _edges(graph: RoomPoseGraph) -> Tuple[onp.ndarray, onp.ndarray, onp.ndarray, onp.ndarray, onp.ndarray]:
    e = graph.edges
    valid = onp.asarray(e.valid)
    return (onp.flatnonzero(valid), onp.asarray(e.i), onp.asarray(e.j), onp.asarray(e.kind),
            onp.asarray(e.measured.wxyz_xyz_logs, onp.float64))


def _tree_poses(graph: RoomPoseGraph) -> Optional[onp.ndarray]:
    """The poses that satisfy every edge exactly, if the live graph is a spanning tree."""
    slots, i, j, _, z = _edges(graph)
    live = onp.flatnonzero(onp.asarray(graph.node_mask))
    if slots.size != live.size - 1:
        return None
    adj: Dict[int, List[Tuple[int, onp.ndarray]]] = {int(n): [] for n in live}
    for k in slots.tolist():
        adj[int(i[k])].append((int(j[k]), z[k]))
        adj[int(j[k])].append((int(i[k]), onp.asarray(Sim3(z[k]).inverse().wxyz_xyz_logs)))
    params = onp.asarray(graph.poses.wxyz_xyz_logs).copy()
    anchor = int(graph.anchor)
    poses = {anchor: params[anchor]}
    todo = [anchor]
    while todo:
        a = todo.pop()
        for b, m in adj[a]:
            if b not in poses:
                poses[b] = compose_params(poses[a], m)
                todo.append(b)
    if len(poses) != live.size:
        return None
    for n, p in poses.items():
        params[n] = p
    return params


def _is_leaf(graph: RoomPoseGraph, slot: int) -> bool:
    """Edge ``slot``'s target has no other edge and sits at the composed pose."""
    slots, i, j, _, z = _edges(graph)
    b = int(j[slot])
    if any(k != slot and b in (int(i[k]), int(j[k])) for k in slots.tolist()):
        return False
    params = onp.asarray(graph.poses.wxyz_xyz_logs, onp.float64)
    want, have = compose_params(params[int(i[slot])], z[slot]), params[b]
    return bool(onp.allclose(want, have, atol=1e-9) or onp.allclose(want[4:], have[4:], atol=1e-9)
                and onp.allclose(onp.abs(want[:4] @ have[:4]), 1.0, atol=1e-12))


def optimise_map(state: MapState, new_edges: List[int], total_edges: int, optimizer: OptimizerConfig, final: bool
                 ) -> Tuple[MapState, Optional[Dict[str, float]]]:
    """The state with optimised room poses, and the optimiser's log entry (None when a
    shortcut was exact). ``new_edges``: scene-graph slots of the edges added since the
    last solve (-1 for one a merge has superseded since); ``total_edges``: edges added so far (the next solve's baseline)."""
    graph = live_graph(state.scene)
    if not onp.asarray(graph.edges.valid).any():
        return state, None
    tree = _tree_poses(graph)
    if tree is not None:
        return jdc.replace(poses_optimised(state, tree), edges_solved=total_edges), None
    kinds = onp.asarray(graph.edges.kind)
    if state.edges_solved and len(new_edges) <= 1 and all(
            s >= 0 and kinds[s] == EdgeKind.TRANSITION for s in new_edges) and (
            not new_edges or _is_leaf(graph, new_edges[0])):
        return jdc.replace(state, edges_solved=total_edges), None
    state = jdc.replace(state, edges_solved=total_edges)
    live = int(onp.asarray(graph.edges.valid).sum())
    try:
        solved, info = optimize(graph, optimizer)
        poses = onp.asarray(solved.poses.wxyz_xyz_logs)
        ok = bool(onp.isfinite(poses).all())
        if ok:
            state = poses_optimised(state, poses)
        return state, {
            "rooms": int(onp.asarray(graph.node_mask).sum()),
            "edges": live,
            "initial_cost": float(info.initial_cost),
            "final_cost": float(info.final_cost),
            "iterations": int(info.iterations),
            "status": int(info.status),
            "final": bool(final),
            "applied": ok,
        }
    except LexisgError as err:
        return state, {"error": str(err), "final": bool(final)}
