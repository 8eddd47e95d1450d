"""g2o 3D pose graphs: ``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT`` (and ``VERTEX3`` / ``EDGE3``).

Records
-------
``VERTEX_SE3:QUAT id x y z qx qy qz qw``
    A node; the pose is world-from-node. Quaternions are stored ``xyzw`` in the file
    and ``wxyz`` inside the library.
``EDGE_SE3:QUAT id_i id_j x y z qx qy qz qw I_11 I_12 .. I_16 I_22 .. I_66``
    Measurement ``Z_ij ~= T_i^-1 T_j`` and the 21 upper-triangular entries (row-major)
    of the 6x6 information in the order ``tx ty tz rx ry rz``, which is our tangent
    order ``rho, omega``; off-diagonal entries are kept.
``VERTEX3 id x y z roll pitch yaw`` and ``EDGE3 id_i id_j x y z roll pitch yaw I_11 .. I_66``
    The older variant GTSAM's ``sphere2500.txt`` uses, read as GTSAM reads it: the
    rotation is ``Rz(yaw) Ry(pitch) Rx(roll)`` and the 21 information entries are the
    upper triangle of the 6x6 information in GTSAM's tangent order (rotation first),
    which the reader reorders to ours (translation first).
``FIX id [id ...]``
    The first fixed vertex becomes the anchor (otherwise the first vertex in the file).

A file with edges but no vertex records (GTSAM's ``sphere2500.txt``) gets its
initial poses by composing the measurements along a breadth-first spanning tree
from the first vertex named by an edge, which is also the anchor; vertices then
take slots in order of first mention.

Information matrices that are not positive definite
-----------------------------------------------------
Some public files store such matrices. ``information=`` names what the reader does
with them (positive-definite ones are never changed):

``"project"`` (default)
    Replace each by the nearest positive-definite matrix: the symmetric
    eigendecomposition with every eigenvalue raised to at least ``1e-6`` times the
    largest (the Frobenius-nearest positive semidefinite matrix, kept invertible).
``"isotropic"``
    Replace each by ``diag(tau I_3, 2 kappa I_3)`` with SE-Sync's weights
    ``tau = 3 / tr(Omega_tt^-1)`` and ``kappa = 3 / (2 tr(Omega_RR^-1))`` of the file's
    matrix (SE-Sync's ``SESync_utils.cpp``): SE-Sync reads the same weights from the
    repaired matrix as from the original. Refused (``LexisgError``) where a weight is
    not positive.
``"strict"``
    Refuse the file (``LexisgError`` naming the first such line).

Either repair emits one ``UserWarning`` that counts the repaired edges.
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
import warnings

import numpy as onp
from scipy.spatial.transform import Rotation

from ..errors import LexisgError
from ..graph import EdgeKind, RoomPoseGraph, make_room_graph

__all__ = ["QUAT_FILE_TOL", "INFORMATION_POLICIES", "read_g2o", "write_g2o"]

QUAT_FILE_TOL = 1e-3
"""Largest ``| |q| - 1 |`` a file quaternion may have; it is then normalised."""

_SCALE_TOL = 1e-12

INFORMATION_POLICIES = ("project", "isotropic", "strict")
"""Values of ``read_g2o(..., information=)``."""

_PROJECT_FLOOR = 1e-6
# GTSAM's tangent order (rotation, translation) -> ours (translation, rotation).
_GTSAM_TO_OURS = onp.array([3, 4, 5, 0, 1, 2])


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


def pose_from_xyz_rpy(values: onp.ndarray) -> onp.ndarray:
    """``x y z roll pitch yaw`` -> ``(qw qx qy qz x y z)``, rotation ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    xyzw = Rotation.from_euler("ZYX", values[5:2:-1]).as_quat()
    return onp.concatenate([xyzw[3:4], xyzw[:3], values[:3]])


def _positive_definite(omega: onp.ndarray) -> onp.ndarray:
    """``(E,)`` bool: each symmetric matrix has a Cholesky factor."""
    ok = onp.ones(len(omega), bool)
    for k, m in enumerate(omega):
        try:
            ok[k] = bool(onp.all(onp.diag(onp.linalg.cholesky(m)) > 0))
        except onp.linalg.LinAlgError:
            ok[k] = False
    return ok


def sesync_weights(omega: onp.ndarray) -> tuple[onp.ndarray, onp.ndarray]:
    """SE-Sync's isotropic weights ``(tau, kappa)`` of ``(E, 6, 6)`` information
    matrices in our order (translation first): ``tau = 3 / tr(Omega_tt^-1)``,
    ``kappa = 3 / (2 tr(Omega_RR^-1))`` (``SESync_utils.cpp``)."""
    omega = onp.asarray(omega, onp.float64)
    tau = 3.0 / onp.trace(onp.linalg.inv(omega[:, :3, :3]), axis1=-2, axis2=-1)
    kappa = 3.0 / (2.0 * onp.trace(onp.linalg.inv(omega[:, 3:, 3:]), axis1=-2, axis2=-1))
    return tau, kappa


def repair_information(
    omega: onp.ndarray, policy: str, err: LineError, lines: list[int], path: Any
) -> onp.ndarray:
    """The information matrices with those that are not positive definite repaired
    by ``policy`` (module docstring), and one warning counting them."""
    bad = ~_positive_definite(omega)
    if not bad.any():
        return omega
    if policy == "strict":
        raise err(lines[int(onp.argmax(bad))], "information matrix not positive definite")
    out = omega.copy()
    sub = omega[bad]
    if policy == "project":
        lam, vec = onp.linalg.eigh(sub)
        floor = _PROJECT_FLOOR * onp.max(onp.abs(lam), axis=-1, keepdims=True)
        lam = onp.maximum(lam, floor)
        out[bad] = onp.einsum("eij,ej,ekj->eik", vec, lam, vec)
    else:
        with onp.errstate(all="ignore"):
            tau, kappa = sesync_weights(sub)
        nonpos = ~((tau > 0) & (kappa > 0) & onp.isfinite(tau) & onp.isfinite(kappa))
        if nonpos.any():
            k = int(onp.flatnonzero(bad)[int(onp.argmax(nonpos))])
            raise err(lines[k], "information matrix gives a non-positive SE-Sync weight "
                                "(use information='project')")
        iso = onp.zeros_like(sub)
        iso[:, [0, 1, 2], [0, 1, 2]] = tau[:, None]
        iso[:, [3, 4, 5], [3, 4, 5]] = 2.0 * kappa[:, None]
        out[bad] = iso
    warnings.warn(
        f"{path}: {int(bad.sum())} of {len(omega)} edges have an information matrix that "
        f"is not positive definite; repaired by information={policy!r}",
        UserWarning,
        stacklevel=3,
    )
    return out


def spanning_tree_poses(n: int, ei, ej, measured: onp.ndarray, root: int) -> onp.ndarray:
    """``(n, 7)`` ``(qw qx qy qz x y z)`` poses composed from ``root`` (identity) along a
    breadth-first spanning tree of the edges; nodes it does not reach get the identity."""
    from collections import deque

    adj: list[list[tuple[int, int, bool]]] = [[] for _ in range(n)]
    for k, (a, b) in enumerate(zip(ei, ej)):
        adj[a].append((b, k, True))
        adj[b].append((a, k, False))
    rot = onp.tile(onp.eye(3), (n, 1, 1))
    pos = onp.zeros((n, 3))
    seen = onp.zeros(n, bool)
    seen[root] = True
    queue = deque([root])
    mats = Rotation.from_quat(measured[:, [1, 2, 3, 0]]).as_matrix() if len(measured) else []
    while queue:
        u = queue.popleft()
        for v, k, forward in adj[u]:
            if seen[v]:
                continue
            r, t = mats[k], measured[k, 4:7]
            if forward:  # T_v = T_u Z
                rot[v], pos[v] = rot[u] @ r, pos[u] + rot[u] @ t
            else:  # T_v = T_u Z^-1
                rot[v], pos[v] = rot[u] @ r.T, pos[u] - rot[u] @ r.T @ t
            seen[v] = True
            queue.append(v)
    return onp.concatenate([_matrix_quat(rot), pos], axis=1)


def _matrix_quat(r: onp.ndarray) -> onp.ndarray:
    """``(n, 3, 3)`` rotations -> ``(n, 4)`` unit ``wxyz``."""
    xyzw = Rotation.from_matrix(r).as_quat()
    return onp.concatenate([xyzw[:, 3:4], xyzw[:, :3]], axis=1)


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
    *,
    information: str = "project",
) -> tuple[RoomPoseGraph, onp.ndarray]:
    """Read a g2o 3D pose graph (see the module docstring).

    ``information`` is the policy for information matrices that are not positive
    definite: ``"project"`` (default), ``"isotropic"`` or ``"strict"`` (module docstring).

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
    if information not in INFORMATION_POLICIES:
        raise LexisgError(
            f"information: expected one of {', '.join(map(repr, INFORMATION_POLICIES))}, "
            f"got {information!r}"
        )
    err = LineError(path)
    p = _Parsed()
    gtsam_order: list[bool] = []  # per edge: information in GTSAM's order (EDGE3)
    for line, tok in iter_records(path):
        tag = tok[0]
        if tag in ("VERTEX_SE3:QUAT", "VERTEX3"):
            want = 9 if tag == "VERTEX_SE3:QUAT" else 8
            if len(tok) != want:
                raise err(line, f"{tag} needs {want - 1} values, got {len(tok) - 1}")
            vid = parse_int(tok[1], err, line, "vertex id")
            if vid in p.id_line:
                raise err(line, f"duplicate vertex id {vid} (first on line {p.id_line[vid]})")
            p.id_line[vid] = line
            p.ids.append(vid)
            values = parse_floats(tok[2:], err, line, "pose")
            p.poses.append(
                pose_from_xyz_xyzw(values, err, line) if want == 9 else pose_from_xyz_rpy(values)
            )
        elif tag in ("EDGE_SE3:QUAT", "EDGE3"):
            quat = tag == "EDGE_SE3:QUAT"
            want = 31 if quat else 30
            if len(tok) != want:
                raise err(line, f"{tag} needs {want - 1} values, got {len(tok) - 1}")
            a = parse_int(tok[1], err, line, "vertex id")
            b = parse_int(tok[2], err, line, "vertex id")
            if a == b:
                raise err(line, f"edge joins vertex {a} to itself")
            p.edge_ids.append((a, b))
            p.edge_lines.append(line)
            nm = want - 21
            values = parse_floats(tok[3:nm], err, line, "measurement")
            p.measured.append(
                pose_from_xyz_xyzw(values, err, line) if quat else pose_from_xyz_rpy(values)
            )
            p.info.append(parse_floats(tok[nm:], err, line, "information"))
            gtsam_order.append(not quat)
        elif tag == "FIX":
            if len(tok) < 2:
                raise err(line, "FIX needs at least one vertex id")
            p.fixed.extend((parse_int(t, err, line, "vertex id"), line) for t in tok[1:])
        elif tag.startswith("PARAMS_"):
            continue
        else:
            raise err(line, f"unsupported record {tag!r}")

    composed = not p.ids and bool(p.edge_ids)
    if composed:  # edges only: vertices in order of first mention, poses composed below
        for a, b in p.edge_ids:
            for v in (a, b):
                if v not in p.id_line:
                    p.id_line[v] = -1
                    p.ids.append(v)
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
        swap = onp.asarray(gtsam_order)
        if swap.any():
            perm = _GTSAM_TO_OURS
            omega[swap] = omega[swap][:, perm][:, :, perm]
        omega = repair_information(omega, information, err, p.edge_lines, path)
        sqrt_info[:, :6, :6] = upper_cholesky(omega, err, p.edge_lines)
    measured = onp.zeros((e, 8))
    if e:
        measured[:, :7] = onp.stack(p.measured)
    poses = onp.zeros((len(p.ids), 8))
    if composed:
        poses[:, :7] = spanning_tree_poses(
            len(p.ids), [slot[a] for a, _ in p.edge_ids], [slot[b] for _, b in p.edge_ids],
            measured, anchor,
        )
    else:
        poses[:, :7] = onp.stack(p.poses)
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
