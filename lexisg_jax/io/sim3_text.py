"""A plain-text format for Sim(3) room pose graphs (this project's own).

Format (version 1)
------------------
One record per line, tokens separated by white space; blank lines and lines starting
with ``#`` are ignored. The first record must be the header::

    LEXISG_SIM3_GRAPH 1

followed, in any order, by::

    VERTEX_SIM3:QUAT id x y z qx qy qz qw s
    EDGE_SIM3:QUAT id_i id_j kind x y z qx qy qz qw s I_11 I_12 .. I_17 I_22 .. I_77
    ANCHOR id

* ``VERTEX_SIM3:QUAT``: a room, world-from-room ``T = [[s R, t], [0, 1]]`` with
  translation ``x y z``, unit quaternion ``qx qy qz qw`` (xyzw, as in g2o) and scale
  ``s > 0``. Ids are integers, unique, not necessarily contiguous; rooms take slots
  ``0..N-1`` in file order.
* ``EDGE_SIM3:QUAT``: the measurement ``Z_ij ~= T_i^-1 T_j`` (same fields as a vertex),
  ``kind`` one of ``TRANSITION``, ``LOOP_CLOSURE``, ``ODOMETRY`` (see
  :class:`~lexisg_jax.graph.EdgeKind`), then the 28 upper-triangular entries (row-major)
  of the 7x7 information ``Omega = S^T S`` in our tangent order
  ``(rho_x, rho_y, rho_z, omega_x, omega_y, omega_z, sigma)``: translation, rotation,
  log-scale.
* ``ANCHOR id``: the gauge room; exactly one, naming a vertex. If absent the first vertex
  is the anchor.

Numbers are written with ``%.17g`` so a read-write-read cycle reproduces every value
(to the rounding of ``log(exp(.))`` and of the Cholesky factorisation, ~1e-16). As with
g2o, a quaternion with ``| |q| - 1 | <= 1e-3`` is normalised on reading (hand-written
files carry few digits); anything further from unit is refused. Only live rooms and
valid edges are written. The reader stores the upper Cholesky factor of ``Omega`` as
``sqrt_info``; a graph whose ``sqrt_info`` was not upper triangular comes back with a
different factor of the same information (hence the same cost).

Malformed files raise :class:`~lexisg_jax.errors.LexisgError` with ``"path:line: problem"``.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Any

import numpy as onp

from ..errors import LexisgError
from ..graph import EdgeKind, RoomPoseGraph, make_room_graph
from .g2o import (
    LineError,
    fmt,
    iter_records,
    live_export,
    parse_floats,
    parse_int,
    pose_from_xyz_xyzw,
    upper_cholesky,
    upper_to_symmetric,
)

__all__ = ["HEADER", "read_sim3_graph", "write_sim3_graph"]

HEADER = "LEXISG_SIM3_GRAPH 1"
_KINDS = {
    "TRANSITION": EdgeKind.TRANSITION,
    "LOOP_CLOSURE": EdgeKind.LOOP_CLOSURE,
    "ODOMETRY": EdgeKind.ODOMETRY,
}
_KIND_NAMES = {v: k for k, v in _KINDS.items()}


def _sim3(values: onp.ndarray, err: LineError, line: int) -> onp.ndarray:
    """``x y z qx qy qz qw s`` -> ``(qw qx qy qz x y z log_s)``."""
    s = float(values[7])
    if not s > 0:
        raise err(line, f"scale {s!r} is not positive")
    return onp.concatenate([pose_from_xyz_xyzw(values[:7], err, line), [onp.log(s)]])


def read_sim3_graph(
    path: str | PathLike[str],
    node_capacity: int | None = None,
    edge_capacity: int | None = None,
) -> tuple[RoomPoseGraph, onp.ndarray]:
    """Read a Sim(3) text graph; returns ``(graph, vertex_ids)`` like :func:`read_g2o`.

    Raises
    ------
    LexisgError
        ``"path:line: problem"`` for a missing header, a bad token count, non-numeric or
        non-finite values, a non-positive scale, a non-unit quaternion, an unknown kind,
        a duplicate vertex id, an edge to an unknown vertex or to itself, an information
        matrix that is not positive definite, or a missing/duplicate anchor.
    """
    err = LineError(path)
    ids: list[int] = []
    id_line: dict[int, int] = {}
    poses: list[onp.ndarray] = []
    edge_ids: list[tuple[int, int]] = []
    edge_lines: list[int] = []
    kinds: list[int] = []
    measured: list[onp.ndarray] = []
    info: list[onp.ndarray] = []
    anchor: tuple[int, int] | None = None
    seen_header = False
    for line, tok in iter_records(path):
        if not seen_header:
            if " ".join(tok) != HEADER:
                raise err(line, f"expected header {HEADER!r}")
            seen_header = True
            continue
        tag = tok[0]
        if tag == "VERTEX_SIM3:QUAT":
            if len(tok) != 10:
                raise err(line, f"VERTEX_SIM3:QUAT needs 9 values, got {len(tok) - 1}")
            vid = parse_int(tok[1], err, line, "vertex id")
            if vid in id_line:
                raise err(line, f"duplicate vertex id {vid} (first on line {id_line[vid]})")
            id_line[vid] = line
            ids.append(vid)
            poses.append(_sim3(parse_floats(tok[2:], err, line, "pose"), err, line))
        elif tag == "EDGE_SIM3:QUAT":
            if len(tok) != 40:
                raise err(line, f"EDGE_SIM3:QUAT needs 39 values, got {len(tok) - 1}")
            a = parse_int(tok[1], err, line, "vertex id")
            b = parse_int(tok[2], err, line, "vertex id")
            if a == b:
                raise err(line, f"edge joins vertex {a} to itself")
            if tok[3] not in _KINDS:
                raise err(line, f"unknown edge kind {tok[3]!r} (expected one of {sorted(_KINDS)})")
            edge_ids.append((a, b))
            edge_lines.append(line)
            kinds.append(_KINDS[tok[3]])
            measured.append(_sim3(parse_floats(tok[4:12], err, line, "measurement"), err, line))
            info.append(parse_floats(tok[12:], err, line, "information"))
        elif tag == "ANCHOR":
            if len(tok) != 2:
                raise err(line, "ANCHOR needs exactly one vertex id")
            if anchor is not None:
                raise err(line, f"second ANCHOR (first on line {anchor[1]})")
            anchor = (parse_int(tok[1], err, line, "vertex id"), line)
        else:
            raise err(line, f"unsupported record {tag!r}")

    if not seen_header:
        raise LexisgError(f"{path}: empty file (expected header {HEADER!r})")
    if not ids:
        raise LexisgError(f"{path}: no VERTEX_SIM3:QUAT record")
    slot = {vid: k for k, vid in enumerate(ids)}
    for (a, b), line in zip(edge_ids, edge_lines):
        for v in (a, b):
            if v not in slot:
                raise err(line, f"edge refers to unknown vertex id {v}")
    anchor_slot = 0
    if anchor is not None:
        if anchor[0] not in slot:
            raise err(anchor[1], f"ANCHOR refers to unknown vertex id {anchor[0]}")
        anchor_slot = slot[anchor[0]]

    e = len(edge_ids)
    sqrt_info = onp.zeros((e, 7, 7))
    if e:
        sqrt_info = upper_cholesky(upper_to_symmetric(onp.stack(info), 7), err, edge_lines)
    graph = make_room_graph(
        onp.stack(poses),
        [slot[a] for a, _ in edge_ids],
        [slot[b] for _, b in edge_ids],
        onp.stack(measured) if e else onp.zeros((0, 8)),
        sqrt_info,
        kind=onp.asarray(kinds, dtype=onp.int64),
        anchor=anchor_slot,
        node_capacity=node_capacity,
        edge_capacity=edge_capacity,
    )
    return graph, onp.asarray(ids, dtype=onp.int64)


def _xyz_xyzw_s(params: onp.ndarray) -> onp.ndarray:
    return onp.concatenate([params[4:7], params[1:4], params[0:1], onp.exp(params[7:8])])


def write_sim3_graph(
    path: str | PathLike[str], graph: RoomPoseGraph, vertex_ids: Any | None = None
) -> None:
    """Write the live rooms and valid edges of ``graph`` (format in the module docstring).

    ``vertex_ids[k]`` is the id written for node slot ``k`` (default ``k``).

    Raises
    ------
    LexisgError
        If the graph does not pass :func:`~lexisg_jax.validation.validate_room_graph` or
        ``vertex_ids`` is unusable.
    """
    live, ids, slot_to_id, edges = live_export(graph, vertex_ids)
    poses = onp.asarray(graph.poses.wxyz_xyz_logs, dtype=onp.float64)
    meas = onp.asarray(graph.edges.measured.wxyz_xyz_logs, dtype=onp.float64)
    si = onp.asarray(graph.edges.sqrt_info, dtype=onp.float64)
    ei, ej = onp.asarray(graph.edges.i), onp.asarray(graph.edges.j)
    kind = onp.asarray(graph.edges.kind)
    iu = onp.triu_indices(7)
    out = [HEADER]
    for s, vid in zip(live, ids):
        out.append(f"VERTEX_SIM3:QUAT {int(vid)} {fmt(_xyz_xyzw_s(poses[s]))}")
    for k in edges:
        omega = si[k].T @ si[k]
        out.append(
            f"EDGE_SIM3:QUAT {slot_to_id[int(ei[k])]} {slot_to_id[int(ej[k])]} "
            f"{_KIND_NAMES[int(kind[k])]} {fmt(_xyz_xyzw_s(meas[k]))} {fmt(omega[iu])}"
        )
    if live.size:
        out.append(f"ANCHOR {slot_to_id[int(graph.anchor)]}")
    Path(path).write_text("\n".join(out) + "\n")
