"""g2o 3D pose graphs: ``VERTEX_SE3:QUAT`` and ``EDGE_SE3:QUAT``.

Records
-------
``VERTEX_SE3:QUAT id x y z qx qy qz qw``
    A node; the pose is world-from-node. Quaternions are stored ``xyzw`` in the file
    and ``wxyz`` inside the library.
``EDGE_SE3:QUAT id_i id_j x y z qx qy qz qw I_11 I_12 .. I_16 I_22 .. I_66``
    Measurement ``Z_ij ~= T_i^-1 T_j`` and the 21 upper-triangular entries (row-major)
    of the 6x6 information in the order ``tx ty tz rx ry rz``, which is our tangent
    order ``rho, omega``; off-diagonal entries are kept.
``FIX id [id ...]``
    The first fixed vertex becomes the anchor (otherwise the first vertex in the file).
``PARAMS_*``, blank lines and ``#`` comments
    Ignored. Any other record raises :class:`~lexisg_jax.errors.LexisgError`: dropping an
    edge type silently would change the problem.

Mapping to :class:`~lexisg_jax.graph.RoomPoseGraph`
-----------------------------------------------------
Vertex ids need not be contiguous: vertices take slots ``0..N-1`` in file order and
:func:`read_g2o` returns the original ids. Poses become ``Sim3`` with log-scale 0. Each
edge gets a 7x7 ``sqrt_info`` whose ``[:6, :6]`` block is the upper Cholesky factor
``S`` of the information (``S^T S = Omega``) and whose ``[6, 6]`` entry is 1, kind
``ODOMETRY``.

File precision: quaternions in g2o files are rounded (usually to 6 decimals), so their
norm is off by up to a few 1e-6. The readers divide a quaternion by its norm when
``| |q| - 1 | <= QUAT_FILE_TOL`` (1e-3) and refuse it otherwise; this is the only
change made to the numbers read.

:func:`write_g2o` writes every float with ``%.17g`` (exact round trip), the live nodes
in slot order, the valid edges in slot order, the information ``(S^T S)[:6, :6]`` and a
``FIX`` line when the anchor is not the first live node. It refuses a graph whose
scales are not 1 (``|log s| > 1e-12``), which the SE(3) format cannot hold.

Malformed files raise ``LexisgError("path:line: problem")``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any, Iterator

import numpy as onp

from ..errors import LexisgError
from ..graph import EdgeKind, RoomPoseGraph, make_room_graph

__all__ = ["QUAT_FILE_TOL", "read_g2o", "write_g2o"]

QUAT_FILE_TOL = 1e-3
"""Largest ``| |q| - 1 |`` a file quaternion may have; it is then normalised."""

_SCALE_TOL = 1e-12


class LineError:
    """Builds ``LexisgError("path:line: problem")`` for one file."""

    def __init__(self, path: str | PathLike[str]) -> None:
        self.name = str(path)

    def __call__(self, line: int, problem: str) -> LexisgError:
        return LexisgError(f"{self.name}:{line}: {problem}")


def iter_records(path: str | PathLike[str]) -> Iterator[tuple[int, list[str]]]:
    """Yield ``(line_number, tokens)`` for every non-blank, non-comment line."""
    err = LineError(path)
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise LexisgError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise LexisgError(f"{path}: not a text file") from None
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if tokens and not tokens[0].startswith("#"):
            yield number, tokens


def parse_int(token: str, err: LineError, line: int, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise err(line, f"{what} {token!r} is not an integer") from None


def parse_floats(tokens: list[str], err: LineError, line: int, what: str) -> onp.ndarray:
    try:
        values = onp.array([float(t) for t in tokens], dtype=onp.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise err(line, f"{what}: {bad!r} is not a number") from None
    if not onp.all(onp.isfinite(values)):
        raise err(line, f"{what}: not finite")
    return values


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def pose_from_xyz_xyzw(values: onp.ndarray, err: LineError, line: int) -> onp.ndarray:
    """``x y z qx qy qz qw`` -> ``(qw qx qy qz x y z)`` with the quaternion normalised."""
    xyz, xyzw = values[:3], values[3:7]
    norm = float(onp.linalg.norm(xyzw))
    if abs(norm - 1.0) > QUAT_FILE_TOL:
        raise err(line, f"quaternion not unit (|q| = {norm:.9g})")
    q = xyzw / norm
    return onp.concatenate([q[3:4], q[:3], xyz])


def upper_to_symmetric(values: onp.ndarray, k: int) -> onp.ndarray:
    """Row-major upper triangles ``(*, k (k + 1) / 2)`` to symmetric ``(*, k, k)``."""
    values = onp.asarray(values)
    m = onp.zeros((*values.shape[:-1], k, k))
    m[..., onp.triu_indices(k)[0], onp.triu_indices(k)[1]] = values
    return m + onp.swapaxes(onp.triu(m, 1), -1, -2)


def upper_cholesky(omega: onp.ndarray, err: LineError, lines: list[int]) -> onp.ndarray:
    """Batched upper ``S`` (``S^T S = omega``); names the line of a non-PD matrix."""
    try:
        lower = onp.linalg.cholesky(omega)
        ok = onp.all(onp.diagonal(lower, axis1=-2, axis2=-1) > 0, axis=-1)
    except onp.linalg.LinAlgError:
        ok = onp.zeros(len(omega), bool)
        lower = onp.zeros_like(omega)
        for k, m in enumerate(omega):
            try:
                lower[k] = onp.linalg.cholesky(m)
                ok[k] = bool(onp.all(onp.diag(lower[k]) > 0))
            except onp.linalg.LinAlgError:
                pass
    if not ok.all():
        raise err(lines[int(onp.argmin(ok))], "information matrix not positive definite")
    return onp.swapaxes(lower, -1, -2)


def fmt(values: Any) -> str:
    """Space-separated ``%.17g`` (repr-exact for float64)."""
    return " ".join("%.17g" % v for v in onp.asarray(values, dtype=onp.float64).ravel())


def live_export(
    graph: RoomPoseGraph, vertex_ids: Any | None
) -> tuple[onp.ndarray, onp.ndarray, dict[int, int], onp.ndarray]:
    """Live slots, their ids, slot -> id, and the valid edge slots (all eager numpy)."""
    if graph.node_mask.ndim != 1:
        raise LexisgError("graph: cannot write a stacked graph; unstack_graphs() first")
    from ..validation import validate_room_graph

    validate_room_graph(graph)
    mask = onp.asarray(graph.node_mask)
    live = onp.flatnonzero(mask)
    if vertex_ids is None:
        ids = live.copy()
    else:
        all_ids = onp.asarray(vertex_ids)
        if all_ids.ndim != 1 or not onp.issubdtype(all_ids.dtype, onp.integer):
            raise LexisgError("vertex_ids: expected a 1-D integer array indexed by node slot")
        if live.size and all_ids.shape[0] <= live[-1]:
            raise LexisgError(
                f"vertex_ids: length {all_ids.shape[0]} does not cover node slot {live[-1]}"
            )
        ids = all_ids[live]
        uniq, counts = onp.unique(ids, return_counts=True)
        if (counts > 1).any():
            raise LexisgError(f"vertex_ids: id {int(uniq[counts > 1][0])} used twice")
    slot_to_id = {int(s): int(v) for s, v in zip(live, ids)}
    edges = onp.flatnonzero(onp.asarray(graph.edges.valid))
    return live, ids, slot_to_id, edges


@dataclass
class _Parsed:
    ids: list[int] = field(default_factory=list)
    poses: list[onp.ndarray] = field(default_factory=list)
    id_line: dict[int, int] = field(default_factory=dict)
    edge_ids: list[tuple[int, int]] = field(default_factory=list)
    edge_lines: list[int] = field(default_factory=list)
    measured: list[onp.ndarray] = field(default_factory=list)
    info: list[onp.ndarray] = field(default_factory=list)
    fixed: list[tuple[int, int]] = field(default_factory=list)


def read_g2o(
    path: str | PathLike[str],
    node_capacity: int | None = None,
    edge_capacity: int | None = None,
) -> tuple[RoomPoseGraph, onp.ndarray]:
    """Read a g2o 3D pose graph (see the module docstring).

    Returns
    -------
    graph
        Padded to the given capacities (default: power-of-two buckets).
    vertex_ids
        ``(N,)`` int64, the file's id of node slot ``k``.

    Raises
    ------
    LexisgError
        ``"path:line: problem"`` for a malformed record (token count, non-numeric or
        non-finite value, duplicate vertex id, edge to an unknown vertex or to itself,
        non-unit quaternion, information not positive definite, unknown record).
    """
    err = LineError(path)
    p = _Parsed()
    for line, tok in iter_records(path):
        tag = tok[0]
        if tag == "VERTEX_SE3:QUAT":
            if len(tok) != 9:
                raise err(line, f"VERTEX_SE3:QUAT needs 8 values, got {len(tok) - 1}")
            vid = parse_int(tok[1], err, line, "vertex id")
            if vid in p.id_line:
                raise err(line, f"duplicate vertex id {vid} (first on line {p.id_line[vid]})")
            p.id_line[vid] = line
            p.ids.append(vid)
            p.poses.append(pose_from_xyz_xyzw(parse_floats(tok[2:], err, line, "pose"), err, line))
        elif tag == "EDGE_SE3:QUAT":
            if len(tok) != 31:
                raise err(line, f"EDGE_SE3:QUAT needs 30 values, got {len(tok) - 1}")
            a = parse_int(tok[1], err, line, "vertex id")
            b = parse_int(tok[2], err, line, "vertex id")
            if a == b:
                raise err(line, f"edge joins vertex {a} to itself")
            p.edge_ids.append((a, b))
            p.edge_lines.append(line)
            p.measured.append(
                pose_from_xyz_xyzw(parse_floats(tok[3:10], err, line, "measurement"), err, line)
            )
            p.info.append(parse_floats(tok[10:], err, line, "information"))
        elif tag == "FIX":
            if len(tok) < 2:
                raise err(line, "FIX needs at least one vertex id")
            p.fixed.extend((parse_int(t, err, line, "vertex id"), line) for t in tok[1:])
        elif tag.startswith("PARAMS_"):
            continue
        else:
            raise err(line, f"unsupported record {tag!r}")

    if not p.ids:
        raise LexisgError(f"{path}: no VERTEX_SE3:QUAT record")
    slot = {vid: k for k, vid in enumerate(p.ids)}
    for (a, b), line in zip(p.edge_ids, p.edge_lines):
        for v in (a, b):
            if v not in slot:
                raise err(line, f"edge refers to unknown vertex id {v}")
    anchor = 0
    if p.fixed:
        vid, line = p.fixed[0]
        if vid not in slot:
            raise err(line, f"FIX refers to unknown vertex id {vid}")
        anchor = slot[vid]
    for vid, line in p.fixed:
        if vid not in slot:
            raise err(line, f"FIX refers to unknown vertex id {vid}")

    e = len(p.edge_ids)
    sqrt_info = onp.broadcast_to(onp.eye(7), (e, 7, 7)).copy()
    if e:
        omega = upper_to_symmetric(onp.stack(p.info), 6)
        sqrt_info[:, :6, :6] = upper_cholesky(omega, err, p.edge_lines)
    poses = onp.zeros((len(p.ids), 8))
    poses[:, :7] = onp.stack(p.poses)
    measured = onp.zeros((e, 8))
    if e:
        measured[:, :7] = onp.stack(p.measured)
    graph = make_room_graph(
        poses,
        [slot[a] for a, _ in p.edge_ids],
        [slot[b] for _, b in p.edge_ids],
        measured,
        sqrt_info,
        kind=EdgeKind.ODOMETRY,
        anchor=anchor,
        node_capacity=node_capacity,
        edge_capacity=edge_capacity,
    )
    return graph, onp.asarray(p.ids, dtype=onp.int64)


def _xyz_xyzw(params: onp.ndarray) -> onp.ndarray:
    return onp.concatenate([params[4:7], params[1:4], params[0:1]])


def write_g2o(
    path: str | PathLike[str], graph: RoomPoseGraph, vertex_ids: Any | None = None
) -> None:
    """Write the live nodes and valid edges of ``graph`` as g2o (module docstring).

    ``vertex_ids[k]`` is the id written for node slot ``k`` (default ``k``); the array
    returned by :func:`read_g2o` fits.

    Raises
    ------
    LexisgError
        If the graph is invalid, a scale is not 1, or ``vertex_ids`` is unusable.
    """
    live, ids, slot_to_id, edges = live_export(graph, vertex_ids)
    poses = onp.asarray(graph.poses.wxyz_xyz_logs, dtype=onp.float64)
    meas = onp.asarray(graph.edges.measured.wxyz_xyz_logs, dtype=onp.float64)
    for name, params, rows in (("poses", poses, live), ("edges.measured", meas, edges)):
        for k in rows:
            if abs(params[k, 7]) > _SCALE_TOL:
                raise LexisgError(
                    f"{name}[{k}]: scale {onp.exp(params[k, 7])!r} is not 1; "
                    "g2o SE3 cannot hold it (use lexisg_jax.io.sim3_text)"
                )
    si = onp.asarray(graph.edges.sqrt_info, dtype=onp.float64)
    ei = onp.asarray(graph.edges.i)
    ej = onp.asarray(graph.edges.j)
    iu = onp.triu_indices(6)
    out = []
    for s, vid in zip(live, ids):
        out.append(f"VERTEX_SE3:QUAT {int(vid)} {fmt(_xyz_xyzw(poses[s]))}")
    for k in edges:
        omega = (si[k].T @ si[k])[:6, :6]
        out.append(
            f"EDGE_SE3:QUAT {slot_to_id[int(ei[k])]} {slot_to_id[int(ej[k])]} "
            f"{fmt(_xyz_xyzw(meas[k]))} {fmt(omega[iu])}"
        )
    anchor = int(graph.anchor)
    if live.size and anchor != live[0]:
        out.append(f"FIX {slot_to_id[anchor]}")
    Path(path).write_text("\n".join(out) + "\n")
