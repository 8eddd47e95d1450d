"""Export to Spark-DSG (MIT SPARK's ``spark_dsg``, the scene-graph format of Hydra).

Layout of the :class:`spark_dsg.DynamicSceneGraph`:

* ``ROOMS`` layer: one node per room of the output
  (:func:`lexisg_jax.rooms.open_plan.map_areas`): a live room, symbol ``R<id>`` (the
  room record id), ``position`` = the room frame's origin in the world, ``name`` =
  ``room_<id>``, metadata ``{"room_id", "scale", "pose_wxyz_xyz_logs", "frames",
  "merged_from", "area", "areas"}``; the bounding box is the room cloud's axis-aligned
  box in the world. A room the open-plan split divided is one node per area: area 0 is
  ``R<id>`` and area ``a >= 1`` is ``A<n>`` (running index), ``name`` =
  ``room_<id><letter>`` (``room_3a``, ``room_3b``), each with its own points' box and
  objects, the room's pose, ``"area"`` its index and ``"areas"`` the room's count
  (1 for an unsplit room); an edge with ``kind`` ``open_plan_area`` joins area 0 to
  each further area.
* ``OBJECTS`` layer: one node per object, symbol ``O<n>`` (running index), ``name``
  = label, ``position`` = centroid (world), ``world_R_object`` = the principal axes
  in the world, ``semantic_feature`` = the mean feature ``(D, 1)``, the bounding box
  (world-axis aligned), metadata ``{"room_id", "label", "track_ids"}``.
* Edges: room-room for every live room-graph edge (metadata ``kind``:
  ``transition`` / ``loop_closure``; two edges between the same rooms are one
  Spark-DSG edge, which is undirected and unique per pair), and room-object for
  every object (parent).
* Graph metadata: ``{"source": "lexisg_jax", "failed_rooms": {id: reason}, "up": [x, y, z]}``
  (``up``: the map's estimated gravity-up in the world frame, :mod:`lexisg_jax.rooms.gravity`;
  empty without a live room).

``spark_dsg`` is imported lazily: only this module needs it.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Any, Dict, Tuple

import numpy as onp

from ..errors import LexisgError
from ..mapper.state import MapResult
from ..rooms.gravity import quat_wxyz_to_matrix
from ..rooms.open_plan import map_areas

__all__ = ["save_spark_dsg", "to_spark_dsg"]


def _dsg() -> Any:
    try:
        import spark_dsg  # noqa: PLC0415
    except ImportError:
        raise LexisgError("spark_dsg is not installed: pip install spark-dsg") from None
    return spark_dsg


def _quat(dsg: Any, rot: onp.ndarray) -> Any:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return dsg.Quaternion(float(w), float(x), float(y), float(z))


def _bbox(dsg: Any, points: onp.ndarray) -> Any:
    if points.shape[0] == 0:
        return dsg.BoundingBox()
    lo, hi = points.min(axis=0), points.max(axis=0)
    return dsg.BoundingBox(
        dsg.BoundingBoxType.AABB,
        ((hi - lo)).astype(onp.float32).reshape(3, 1),
        ((hi + lo) / 2).astype(onp.float32).reshape(3, 1),
        onp.eye(3, dtype=onp.float32),
    )


def to_spark_dsg(result: MapResult) -> Tuple[Any, Dict[str, int]]:
    """Build the DynamicSceneGraph; returns it and counts ``{rooms, objects, room_edges, object_edges}``."""
    dsg = _dsg()
    graph = dsg.DynamicSceneGraph()
    counts = {"rooms": 0, "objects": 0, "room_edges": 0, "object_edges": 0}
    symbols: Dict[int, int] = {}
    n_obj = n_area = 0
    for area in map_areas(result):
        room = area.room
        params = result.room_pose(room)
        attrs = dsg.RoomNodeAttributes()
        attrs.position = onp.asarray(params[4:7], onp.float64)
        attrs.name = f"room_{area.name[1:]}"
        attrs.bounding_box = _bbox(dsg, result.room_points_world(room)[area.rows])
        attrs.metadata.add({
            "room_id": int(room.id), "scale": float(onp.exp(params[7])),
            "pose_wxyz_xyz_logs": [float(v) for v in params],
            "frames": [int(f) for f in room.frame_ids], "merged_from": [int(v) for v in room.merged_from],
            "area": int(area.area), "areas": int(area.areas),
        })
        sym = dsg.NodeSymbol("R", room.id).value if area.area == 0 else dsg.NodeSymbol("A", n_area).value
        graph.add_node(dsg.DsgLayers.ROOMS, sym, attrs)
        if area.area == 0:
            symbols[room.id] = sym
        else:
            n_area += 1
            edge = dsg.EdgeAttributes()
            edge.metadata.add({"kind": "open_plan_area", "inliers": 0})
            graph.insert_edge(symbols[room.id], sym, edge)
            counts["room_edges"] += 1
        counts["rooms"] += 1
        for k in area.objects.tolist():
            pts = result.object_points_world(room, k)
            pose = result.object_pose_world(room, k)
            rot = quat_wxyz_to_matrix(onp.asarray(pose)[:4])
            o = dsg.ObjectNodeAttributes()
            o.position = onp.asarray(pose[4:7], onp.float64)
            o.name = room.objects.labels[k]
            o.world_R_object = _quat(dsg, rot)
            o.semantic_feature = onp.asarray(room.objects.features[k], onp.float64).reshape(-1, 1)
            o.bounding_box = _bbox(dsg, pts)
            o.metadata.add({"room_id": int(room.id), "area": int(area.area), "label": room.objects.labels[k],
                            "track_ids": [int(t) for t in room.objects.track_ids[k]]})
            osym = dsg.NodeSymbol("O", n_obj).value
            n_obj += 1
            graph.add_node(dsg.DsgLayers.OBJECTS, osym, o)
            graph.insert_edge(sym, osym)
            counts["objects"] += 1
            counts["object_edges"] += 1
    for e in result.live_edges():
        a, b = symbols.get(e.a), symbols.get(e.b)
        if a is None or b is None or graph.has_edge(a, b):
            continue
        attrs = dsg.EdgeAttributes()
        attrs.metadata.add({"kind": e.kind_name, "inliers": int(e.inliers)})
        graph.insert_edge(a, b, attrs)
        counts["room_edges"] += 1
    graph.metadata.add({
        "source": "lexisg_jax",
        "failed_rooms": {str(r.id): r.reason for r in result.failed_rooms()},
        "up": [] if result.up is None else [float(v) for v in result.up],
    })
    return graph, counts


def save_spark_dsg(result: MapResult, path: str | PathLike) -> Dict[str, int]:
    """Write the Spark-DSG JSON file (``DynamicSceneGraph.save``); returns the counts."""
    graph, counts = to_spark_dsg(result)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    graph.save(str(p))
    return counts
