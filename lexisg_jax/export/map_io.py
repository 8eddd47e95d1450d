"""Saving and loading a :class:`~lexisg_jax.mapper.state.MapResult`: its scene graph and frame store.

Format: a folder with

* ``scene_graph.npz``: every array, stored with its dtype (lossless): every leaf of the
  :class:`~lexisg_jax.scene_graph.SceneGraph` pytree under ``scene/<path>`` (room poses,
  edges, frame ranges, failure flags, room and object clouds, object nodes), the frame
  store per room under ``rooms/<id>/<field>`` (stream ids, camera-to-room poses, point
  colours and open-plan area labels aligned with the room's cloud rows, features,
  boundary depths, object extras), the frame pairs of every edge under
  ``edges/<k>/<field>`` and the per-frame log under ``log/<field>``;
* ``scene_graph.json``: the structure (format version, mapper config, the object label
  table, every room's and edge's scalars, each room's status as the scene graph gives
  it (for reading; the scene graph is the record), the failure texts, timings, the optimiser log,
  merge rejections, and ``up``: the map's estimated gravity-up, world frame, with each
  room's in its ``rooms`` entry, room frame, and its source, see
  :mod:`lexisg_jax.rooms.gravity`).

:func:`load_map` rebuilds the scene graph leaf by leaf, so a loaded map is the same
pytree (numpy leaves). Batch images are not saved unless ``include_images=True`` (they
are large and only needed to continue mapping); everything else round-trips exactly.
"""

from __future__ import annotations

import dataclasses
import json
from os import PathLike
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, Tuple

import numpy as onp

from ..errors import LexisgError
from ..mapper.config import MapperConfig
from ..mapper.objects import ObjectConfig
from ..mapper.state import MapResult, Timing
from ..mapper.store import EdgePairs, RoomFrames
from ..scene_graph import LabelTable, empty_scene_graph

__all__ = ["FORMAT_VERSION", "load_map", "save_map"]

FORMAT_VERSION = 2
JSON_NAME = "scene_graph.json"
NPZ_NAME = "scene_graph.npz"

_ROOM_ARRAYS = ("frame_ids", "local_poses", "colors", "unregistered", "object_slots", "object_extents",
                "object_num_frames")
_EDGE_ARRAYS = ("p_ids", "q_ids", "T_pq", "pair_valid")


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


def _scene_arrays(obj: Any, prefix: str = "scene") -> Iterator[Tuple[str, Any]]:
    """``(scene/<field>/..., leaf)`` of every leaf of the scene graph pytree."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            yield from _scene_arrays(getattr(obj, f.name), f"{prefix}/{f.name}")
    else:
        yield prefix, obj


def _scene_from(template: Any, get: Callable[[str], onp.ndarray], prefix: str = "scene") -> Any:
    """``template`` (a scene graph) with every leaf read by its name."""
    if dataclasses.is_dataclass(template):
        return dataclasses.replace(template, **{f.name: _scene_from(getattr(template, f.name), get, f"{prefix}/{f.name}")
                                                for f in dataclasses.fields(template)})
    return get(prefix)


def save_map(result: MapResult, directory: str | PathLike, include_images: bool = False) -> Path:
    """Write ``result`` to ``directory`` (created); returns the folder."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    sg = result.scene_graph
    arrays: Dict[str, onp.ndarray] = {name: onp.asarray(x) for name, x in _scene_arrays(sg)}
    rooms = []
    gravity = result.gravity() if result.saved_up is None else None
    room_ups = gravity.rooms if gravity is not None else {}
    for r, view in zip(result.frames, result.rooms):
        base = f"rooms/{r.id}/"
        for name in _ROOM_ARRAYS:
            arrays[base + name] = onp.asarray(getattr(r, name))
        for name, value in (("features", r.features), ("areas", r.areas),
                            ("images", r.images if include_images else None)):
            if value is not None:
                arrays[base + name] = onp.asarray(value)
        for fid, depth in r.boundary_depth.items():
            arrays[f"{base}boundary_depth/{fid}"] = onp.asarray(depth)
        rooms.append({
            "id": r.id, "status": view.status, "segment": list(view.segment), "node": r.node, "reason": r.reason,
            "merged_from": list(r.merged_from), "merged_into": r.merged_into, "closed": r.closed,
            "boundary_frames": [int(f) for f in r.boundary_depth],
            "has": [n for n, v in (("features", r.features), ("areas", r.areas),
                                   ("images", r.images if include_images else None)) if v is not None],
            "object_track_ids": [list(t) for t in r.object_track_ids],
            **({"up": [float(v) for v in room_ups[r.id].up], "up_source": room_ups[r.id].source}
               if r.id in room_ups else {}),
        })
    edges = []
    for k, e in enumerate(result.pairs):
        for name in _EDGE_ARRAYS:
            arrays[f"edges/{k}/{name}"] = onp.asarray(getattr(e, name))
        if e.superseded is not None:
            arrays[f"edges/{k}/superseded_measured"] = e.superseded[1]
            arrays[f"edges/{k}/superseded_sqrt_info"] = e.superseded[2]
        edges.append({"a": e.a, "b": e.b, "slot": e.slot, "inliers": e.inliers, "note": e.note,
                      "superseded_kind": None if e.superseded is None else e.superseded[0]})
    for name, value in result.log.items():
        arrays[f"log/{name}"] = onp.asarray(value)
    meta = {
        "format": "lexisg_jax scene graph",
        "version": FORMAT_VERSION,
        "config": _config_dict(result.config),
        "labels": list(result.labels.names),
        "object_feature_dim": result.object_feature_dim,
        "rooms": rooms,
        "edges": edges,
        "log_fields": list(result.log),
        "timing": dataclasses.asdict(result.timing),
        "optimizer_log": result.optimizer_log,
        "merge_rejections": [list(m) for m in result.merge_rejections],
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

    # The scene graph leaf by leaf; arrays stay numpy, exactly as saved.
    scene = _scene_from(empty_scene_graph(int(meta["object_feature_dim"]), 1, 1, 1, 1, 1), get)
    frames = []
    for m in meta["rooms"]:
        base = f"rooms/{m['id']}/"
        opt = {name: get(base + name) if name in m["has"] else None for name in ("features", "areas", "images")}
        frames.append(RoomFrames(
            id=int(m["id"]), segment=tuple(int(v) for v in m["segment"]), node=int(m["node"]), reason=m["reason"],
            **{name: get(base + name) for name in _ROOM_ARRAYS}, **opt,
            boundary_depth={int(f): get(f"{base}boundary_depth/{f}") for f in m["boundary_frames"]},
            object_track_ids=tuple(tuple(int(v) for v in t) for t in m["object_track_ids"]),
            merged_from=tuple(m["merged_from"]), merged_into=int(m["merged_into"]), closed=bool(m["closed"]),
        ))
    pairs = []
    for k, m in enumerate(meta["edges"]):
        sup = None
        if m["superseded_kind"] is not None:
            sup = (int(m["superseded_kind"]), get(f"edges/{k}/superseded_measured"),
                   get(f"edges/{k}/superseded_sqrt_info"))
        pairs.append(EdgePairs(a=int(m["a"]), b=int(m["b"]), slot=int(m["slot"]),
                               **{name: get(f"edges/{k}/{name}") for name in _EDGE_ARRAYS},
                               inliers=int(m["inliers"]), note=m["note"], superseded=sup))
    return MapResult(
        config=_config_from(meta["config"]), scene_graph=scene, labels=LabelTable(meta["labels"]), frames=frames,
        pairs=pairs, log={name: get(f"log/{name}") for name in meta["log_fields"]},
        timing=Timing(**meta["timing"]), optimizer_log=meta["optimizer_log"],
        merge_rejections=[tuple(m) for m in meta["merge_rejections"]],
        saved_up=None if meta.get("up") is None else onp.asarray(meta["up"], onp.float64),
    )
