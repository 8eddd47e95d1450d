"""Outputs of a map: scene-graph save/load, PLY, TUM, Spark-DSG, OpenLex3D (see modules)."""

from __future__ import annotations

import importlib.util
from os import PathLike
from pathlib import Path
from typing import Dict

from ..mapper.state import MapResult
from .formats import openlex3d_triplet, write_keyframes_tum, write_openlex3d, write_plys
from .map_io import load_map, save_map

__all__ = ["export_all", "load_map", "openlex3d_triplet", "save_map", "write_keyframes_tum",
           "write_openlex3d", "write_plys"]


def export_all(result: MapResult, directory: str | PathLike, spark: bool = True) -> Dict[str, object]:
    """Every output into ``directory``: ``scene_graph/``, ``ply/``, ``keyframes.tum``,
    ``openlex3d/`` and (if spark_dsg is installed and ``spark``) ``dsg.json``."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written: Dict[str, object] = {
        "scene_graph": save_map(result, out / "scene_graph"),
        "ply": write_plys(result, out / "ply"),
        "trajectory": write_keyframes_tum(result, out / "keyframes.tum"),
        "openlex3d": write_openlex3d(result, out / "openlex3d"),
    }
    if spark and importlib.util.find_spec("spark_dsg") is not None:
        from .spark import save_spark_dsg

        written["spark_dsg"] = save_spark_dsg(result, out / "dsg.json")
    return written
