"""Saving and loading a :class:`~lexisg_jax.mapper.state.MapResult` (the scene graph).

Format: a folder with

* ``scene_graph.json``: the structure (format version, mapper config, every room
  record's scalar fields and status / reason (``areas``: how many open-plan areas the
  room was split in, 1 when whole), every edge record's scalars, object
  labels and track ids, timings, the optimiser log, and ``up``: the map's estimated
  gravity-up, world frame, with each room's in its ``rooms`` entry, room frame, and its
  source, see :mod:`lexisg_jax.rooms.gravity`);
* ``scene_graph.npz``: every array, stored with its dtype (lossless): the room
  graph (``graph/...``), per room ``rooms/<id>/<field>`` (frame ids, local poses,
  points, colours, features, open-plan area labels, boundary depths, objects), per edge
  ``edges/<k>/<field>`` and the per-frame log ``log/<field>``.

Batch images are not saved unless ``include_images=True`` (they are large and only
needed to continue mapping); everything else round-trips exactly.
"""

from __future__ import annotations

import dataclasses
import json
from os import PathLike
from pathlib import Path
from typing import Any, Dict

import numpy as onp

from ..errors import LexisgError
from ..graph import RoomEdges, RoomPoseGraph
from ..mapper.config import MapperConfig
from ..mapper.objects import ObjectConfig, RoomObjects
from ..mapper.state import EdgeRecord, MapResult, RoomRecord, Timing
from ..sim3 import Sim3

__all__ = ["FORMAT_VERSION", "load_map", "save_map"]

FORMAT_VERSION = 1
JSON_NAME = "scene_graph.json"
NPZ_NAME = "scene_graph.npz"

_OBJ_ARRAYS = ("poses", "features", "aabb", "extents", "num_frames", "points", "point_object")
_ROOM_ARRAYS = ("frame_ids", "local_poses", "points", "colors")
_EDGE_ARRAYS = ("measured", "sqrt_info", "p_ids", "q_ids", "T_pq", "pair_valid")


def _config_dict(cfg: MapperConfig) -> Dict[str, Any]:
    d = dataclasses.asdict(cfg)
    d["transition_prompts"] = list(cfg.transition_prompts)
    d["interior_prompts"] = list(cfg.interior_prompts)
    return d


def _config_from(d: Dict[str, Any]) -> MapperConfig:
    d = dict(d)
    d["objects"] = ObjectConfig(**d["objects"])
    d["transition_prompts"] = tuple(d["transition_prompts"])
    d["interior_prompts"] = tuple(d["interior_prompts"])
    return MapperConfig(**d)


def save_map(result: MapResult, directory: str | PathLike, include_images: bool = False) -> Path:
    """Write ``result`` to ``directory`` (created); returns the folder."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    arrays: Dict[str, onp.ndarray] = {}
    g = result.graph
    for name, value in (
        ("graph/poses", g.poses.wxyz_xyz_logs), ("graph/node_mask", g.node_mask),
        ("graph/anchor", g.anchor), ("graph/edges/i", g.edges.i), ("graph/edges/j", g.edges.j),
        ("graph/edges/kind", g.edges.kind), ("graph/edges/measured", g.edges.measured.wxyz_xyz_logs),
        ("graph/edges/sqrt_info", g.edges.sqrt_info), ("graph/edges/valid", g.edges.valid),
    ):
        arrays[name] = onp.asarray(value)
    rooms = []
    gravity = result.gravity() if result.saved_up is None else None
    room_ups = gravity.rooms if gravity is not None else {}
    for r in result.rooms:
        base = f"rooms/{r.id}/"
        for name in _ROOM_ARRAYS:
            arrays[base + name] = onp.asarray(getattr(r, name))
        if r.features is not None:
            arrays[base + "features"] = onp.asarray(r.features)
        if r.areas is not None:
            arrays[base + "areas"] = onp.asarray(r.areas)
        if include_images and r.images is not None:
            arrays[base + "images"] = onp.asarray(r.images)
        for fid, depth in r.boundary_depth.items():
            arrays[f"{base}boundary_depth/{fid}"] = onp.asarray(depth)
        for name in _OBJ_ARRAYS:
            arrays[f"{base}objects/{name}"] = onp.asarray(getattr(r.objects, name))
        rooms.append({
            "id": r.id, "segment": list(r.segment), "status": r.status, "reason": r.reason,
            "node": r.node, "merged_from": list(r.merged_from), "merged_into": r.merged_into,
            "closed": r.closed, "boundary_frames": [int(f) for f in r.boundary_depth],
            "has_features": r.features is not None,
            "areas": 1 if r.areas is None else int(onp.max(r.areas)) + 1,
            "has_images": bool(include_images and r.images is not None),
            "object_labels": list(r.objects.labels),
            "object_track_ids": [list(t) for t in r.objects.track_ids],
            **({"up": [float(v) for v in room_ups[r.id].up], "up_source": room_ups[r.id].source}
               if r.id in room_ups else {}),
        })
    edges = []
    for k, e in enumerate(result.edges):
        for name in _EDGE_ARRAYS:
            arrays[f"edges/{k}/{name}"] = onp.asarray(getattr(e, name))
        edges.append({"a": e.a, "b": e.b, "kind": e.kind, "inliers": e.inliers, "note": e.note, "live": e.live})
    for name, value in result.log.items():
        arrays[f"log/{name}"] = onp.asarray(value)
    meta = {
        "format": "lexisg_jax scene graph",
        "version": FORMAT_VERSION,
        "config": _config_dict(result.config),
        "rooms": rooms,
        "edges": edges,
        "log_fields": list(result.log),
        "timing": dataclasses.asdict(result.timing),
        "optimizer_log": result.optimizer_log,
        "object_feature_dim": result.object_feature_dim,
        "up": None if result.up is None else [float(v) for v in result.up],
    }
    (out / JSON_NAME).write_text(json.dumps(meta, indent=1), encoding="utf-8")
    onp.savez_compressed(out / NPZ_NAME, **arrays)
    return out


def load_map(directory: str | PathLike) -> MapResult:
    """Read a folder written by :func:`save_map`.

    Raises
    ------
    LexisgError
        Naming the missing or bad file (or array) when the folder is incomplete.
    """
    d = Path(directory)
    for name in (JSON_NAME, NPZ_NAME):
        if not (d / name).is_file():
            raise LexisgError(f"{d / name}: missing (not a saved scene graph folder)")
    try:
        meta = json.loads((d / JSON_NAME).read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise LexisgError(f"{d / JSON_NAME}:{err.lineno}: not valid JSON ({err.msg})") from None
    if meta.get("version") != FORMAT_VERSION:
        raise LexisgError(f"{d / JSON_NAME}: format version {meta.get('version')!r}, expected {FORMAT_VERSION}")
    with onp.load(d / NPZ_NAME, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}

    def get(name: str) -> onp.ndarray:
        if name not in arrays:
            raise LexisgError(f"{d / NPZ_NAME}: array {name!r} missing")
        return arrays[name]

    # Arrays stay numpy, exactly as saved (no cast to the JAX default dtype).
    graph = RoomPoseGraph(
        poses=Sim3(get("graph/poses")),
        node_mask=get("graph/node_mask"),
        anchor=get("graph/anchor"),
        edges=RoomEdges(
            i=get("graph/edges/i"), j=get("graph/edges/j"),
            kind=get("graph/edges/kind"),
            measured=Sim3(get("graph/edges/measured")),
            sqrt_info=get("graph/edges/sqrt_info"), valid=get("graph/edges/valid"),
        ),
    )
    rooms = []
    for m in meta["rooms"]:
        base = f"rooms/{m['id']}/"
        objects = RoomObjects(
            **{name: get(f"{base}objects/{name}") for name in _OBJ_ARRAYS},
            labels=tuple(m["object_labels"]),
            track_ids=tuple(tuple(int(v) for v in t) for t in m["object_track_ids"]),
        )
        rooms.append(RoomRecord(
            id=int(m["id"]), frame_ids=get(base + "frame_ids"), segment=tuple(m["segment"]),
            status=m["status"], reason=m["reason"], node=int(m["node"]),
            local_poses=get(base + "local_poses"), points=get(base + "points"), colors=get(base + "colors"),
            objects=objects,
            features=get(base + "features") if m["has_features"] else None,
            areas=get(base + "areas") if m.get("areas", 1) > 1 else None,
            images=get(base + "images") if m["has_images"] else None,
            boundary_depth={int(f): get(f"{base}boundary_depth/{f}") for f in m["boundary_frames"]},
            merged_from=tuple(m["merged_from"]), merged_into=int(m["merged_into"]), closed=bool(m["closed"]),
        ))
    edges = []
    for k, m in enumerate(meta["edges"]):
        edges.append(EdgeRecord(
            a=int(m["a"]), b=int(m["b"]), kind=int(m["kind"]),
            **{name: get(f"edges/{k}/{name}") for name in _EDGE_ARRAYS},
            inliers=int(m["inliers"]), note=m["note"], live=bool(m["live"]),
        ))
    log = {name: get(f"log/{name}") for name in meta["log_fields"]}
    return MapResult(
        config=_config_from(meta["config"]), graph=graph, rooms=rooms, edges=edges, log=log,
        timing=Timing(**meta["timing"]), optimizer_log=meta["optimizer_log"],
        object_feature_dim=int(meta["object_feature_dim"]),
        saved_up=None if meta.get("up") is None else onp.asarray(meta["up"], onp.float64),
    )
