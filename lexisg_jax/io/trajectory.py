"""Trajectory files: TUM, KITTI and EuRoC ground-truth csv.

Formats
-------
TUM
    One pose per line, ``timestamp tx ty tz qx qy qz qw`` separated by white space
    (the quaternion is stored x-y-z-w in the file, w-x-y-z inside ``Sim3``). Text
    after ``#`` is a comment; blank lines are skipped.
KITTI
    One pose per line, the first three rows of the 4x4 camera-to-world matrix in
    row-major order (12 numbers). There are no timestamps: a KITTI trajectory has
    ``stamps=None`` and is compared with another one pose by pose, as evo does.
EuRoC csv
    The ground truth of the EuRoC MAV dataset (``state_groundtruth_estimate0``):
    comma separated ``timestamp[ns], px, py, pz, qw, qx, qy, qz, ...`` (at least 8
    columns; velocities and biases are ignored). Stamps are converted to seconds as
    evo converts them (the nanosecond count as a float64, divided by 1e9), so that
    the association of the two trajectories is the same as evo's.

Values are kept exactly as read: quaternions are not renormalised (TUM files often
carry 4 decimals; call ``poses.normalize()`` where exact unit norm matters), and
:func:`write_tum` prints every number with 17 significant digits, so that
``read_tum(write_tum(read_tum(f)))`` equals ``read_tum(f)`` bit for bit.

Malformed files raise :class:`~lexisg_jax.errors.LexisgError` with
``"<file name>:<line>: <problem>"``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Iterator, Sequence

import numpy as onp
from scipy.spatial.transform import Rotation

from ..errors import LexisgError
from ..sim3 import Sim3

__all__ = [
    "Trajectory",
    "read_tum",
    "write_tum",
    "read_kitti",
    "write_kitti",
    "read_euroc_csv",
    "read_trajectory",
]

PathLike = str | os.PathLike

#: Largest accepted deviation of a quaternion's norm from one.
QUAT_NORM_TOL = 1e-2
#: Largest accepted deviation of a KITTI rotation block from orthonormal (Frobenius).
ROTATION_TOL = 1e-2


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A sequence of camera-to-world poses, with timestamps where the format has them.

    Attributes
    ----------
    stamps:
        ``(N,)`` float64 seconds, or ``None`` for formats without time (KITTI): such
        a trajectory is associated with another one by pose index.
    poses:
        ``Sim3`` with batch shape ``(N,)``. Its parameters are a float64 numpy array
        as read from the file (no conversion to the JAX default dtype).
    name:
        Where the trajectory came from (the file name), for messages.
    """

    stamps: onp.ndarray | None
    poses: Sim3
    name: str = ""

    def __post_init__(self) -> None:
        params = onp.shape(self.poses.wxyz_xyz_logs)
        if len(params) != 2 or params[-1] != 8:
            raise LexisgError(f"{self.name or 'trajectory'}.poses: batch shape must be (N,)")
        if self.stamps is not None and onp.shape(self.stamps) != (params[0],):
            raise LexisgError(
                f"{self.name or 'trajectory'}.stamps: shape {onp.shape(self.stamps)} "
                f"does not match {params[0]} poses"
            )

    def __len__(self) -> int:
        return int(onp.shape(self.poses.wxyz_xyz_logs)[0])

    @property
    def positions(self) -> onp.ndarray:
        """``(N, 3)`` translations."""
        return onp.asarray(self.poses.wxyz_xyz_logs)[:, 4:7]

    @staticmethod
    def from_arrays(
        stamps: onp.ndarray | None,
        positions: onp.ndarray,
        quat_wxyz: onp.ndarray,
        log_scale: onp.ndarray | None = None,
        name: str = "",
    ) -> "Trajectory":
        """Build from ``(N,)`` stamps, ``(N, 3)`` positions and ``(N, 4)`` wxyz quaternions."""
        positions = onp.asarray(positions, dtype=onp.float64)
        quat = onp.asarray(quat_wxyz, dtype=onp.float64)
        n = positions.shape[0]
        logs = (
            onp.zeros((n, 1))
            if log_scale is None
            else onp.asarray(log_scale, dtype=onp.float64).reshape(n, 1)
        )
        params = onp.concatenate([quat, positions, logs], axis=1)
        return Trajectory(
            stamps=None if stamps is None else onp.asarray(stamps, dtype=onp.float64),
            poses=Sim3(wxyz_xyz_logs=params),
            name=name,
        )


# --- parsing -----------------------------------------------------------------


def _rows(path: PathLike, sep: str | None) -> Iterator[tuple[int, list[str]]]:
    """Yield ``(line number, fields)`` of each non-empty, non-comment line."""
    name = Path(path).name
    try:
        with open(path, "r", encoding="utf-8-sig") as f:
            lines = f.readlines()
    except OSError as e:
        raise LexisgError(f"{name}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise LexisgError(f"{name}: not a text file") from None
    for lineno, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        if sep is None:
            fields = text.split()
        else:
            fields = [x.strip() for x in text.split(sep)]
        yield lineno, fields


def _floats(name: str, lineno: int, fields: Sequence[str], what: str) -> list[float]:
    out = []
    for k, s in enumerate(fields):
        try:
            v = float(s)
        except ValueError:
            raise LexisgError(
                f"{name}:{lineno}: {what} column {k + 1} is not a number: {s!r}"
            ) from None
        if not onp.isfinite(v):
            raise LexisgError(f"{name}:{lineno}: {what} column {k + 1} is not finite: {s!r}")
        out.append(v)
    return out


def _check_quat(name: str, lineno: int, q_wxyz: Sequence[float]) -> None:
    norm = float(onp.sqrt(sum(x * x for x in q_wxyz)))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise LexisgError(
            f"{name}:{lineno}: quaternion norm {norm:.6g} is not 1 (tolerance {QUAT_NORM_TOL})"
        )


def _empty(name: str) -> LexisgError:
    return LexisgError(f"{name}:1: no poses in file")


# --- TUM -------------------------------------------------------------------------


def read_tum(path: PathLike) -> Trajectory:
    """Read a TUM trajectory ``timestamp tx ty tz qx qy qz qw``.

    Raises
    ------
    LexisgError
        ``"<file>:<line>: ..."`` for a line that does not have 8 numbers, a
        non-finite value or a quaternion whose norm is not 1 within ``QUAT_NORM_TOL``;
        ``"<file>:1: no poses in file"`` for an empty file.
    """
    name = Path(path).name
    rows = []
    for lineno, fields in _rows(path, None):
        if len(fields) != 8:
            raise LexisgError(
                f"{name}:{lineno}: expected 8 values "
                f"'timestamp tx ty tz qx qy qz qw', found {len(fields)}"
            )
        v = _floats(name, lineno, fields, "TUM")
        q_wxyz = (v[7], v[4], v[5], v[6])
        _check_quat(name, lineno, q_wxyz)
        rows.append((v[0], *q_wxyz, v[1], v[2], v[3]))
    if not rows:
        raise _empty(name)
    mat = onp.asarray(rows, dtype=onp.float64)
    return Trajectory.from_arrays(mat[:, 0], mat[:, 5:8], mat[:, 1:5], name=name)


def _format_row(values: onp.ndarray) -> str:
    return " ".join("%.17g" % float(x) for x in values)


def _params(traj: Trajectory) -> onp.ndarray:
    return onp.asarray(traj.poses.wxyz_xyz_logs, dtype=onp.float64)


def _check_unit_scale(traj: Trajectory, fmt: str) -> None:
    logs = _params(traj)[:, 7]
    bad = onp.flatnonzero(logs != 0.0)
    if bad.size:
        raise LexisgError(
            f"{traj.name or 'trajectory'}.poses[{int(bad[0])}]: scale "
            f"{float(onp.exp(logs[bad[0]])):.17g} != 1 cannot be written to a {fmt} file"
        )


def write_tum(path: PathLike, traj: Trajectory, header: str | None = None) -> None:
    """Write ``traj`` as TUM, 17 significant digits per number (lossless).

    Raises
    ------
    LexisgError
        If the trajectory has no stamps, or a pose has a scale other than 1 (the
        format has no place for it; nothing is dropped silently).
    """
    if traj.stamps is None:
        raise LexisgError(f"{traj.name or 'trajectory'}.stamps: TUM needs timestamps")
    _check_unit_scale(traj, "TUM")
    p = _params(traj)
    cols = onp.concatenate(
        [onp.asarray(traj.stamps, dtype=onp.float64)[:, None], p[:, 4:7], p[:, 1:4], p[:, 0:1]],
        axis=1,
    )
    lines = []
    if header is not None:
        lines.extend("# " + h for h in header.splitlines())
    else:
        lines.append("# timestamp tx ty tz qx qy qz qw")
    lines.extend(_format_row(r) for r in cols)
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


# --- KITTI -----------------------------------------------------------------------


def _nearest_rotation(m: onp.ndarray) -> onp.ndarray:
    """Nearest rotation to each ``(..., 3, 3)`` matrix (Frobenius), by SVD."""
    u, _, vt = onp.linalg.svd(m)
    d = onp.sign(onp.linalg.det(u @ vt))
    fix = onp.ones(u.shape[:-1])
    fix[..., 2] = d
    return (u * fix[..., None, :]) @ vt


def read_kitti(path: PathLike) -> Trajectory:
    """Read a KITTI pose file (3x4 row-major per line); ``stamps`` is ``None``.

    The 3x3 block is projected onto the nearest rotation (KITTI files store it with
    9 decimals, so it is orthonormal only to ~1e-8); the translation is kept as read.
    The translation is all that ATE uses, so ATE is unaffected by the projection.

    Raises
    ------
    LexisgError
        For a line without 12 numbers, or a 3x3 block that is not a rotation within
        ``ROTATION_TOL``.
    """
    name = Path(path).name
    rows, linenos = [], []
    for lineno, fields in _rows(path, None):
        if len(fields) != 12:
            raise LexisgError(
                f"{name}:{lineno}: expected 12 values (3x4 row-major pose), found {len(fields)}"
            )
        rows.append(_floats(name, lineno, fields, "KITTI"))
        linenos.append(lineno)
    if not rows:
        raise _empty(name)
    m = onp.asarray(rows, dtype=onp.float64).reshape(-1, 3, 4)
    r = m[:, :, :3]
    err = onp.linalg.norm(onp.einsum("nji,njk->nik", r, r) - onp.eye(3), axis=(1, 2))
    bad = onp.flatnonzero((err > ROTATION_TOL) | (onp.linalg.det(r) <= 0))
    if bad.size:
        raise LexisgError(f"{name}:{linenos[bad[0]]}: 3x3 block is not a rotation matrix")
    trans = m[:, :, 3]
    xyzw = Rotation.from_matrix(_nearest_rotation(r)).as_quat()
    quat = onp.roll(onp.asarray(xyzw, dtype=onp.float64), 1, axis=1)
    return Trajectory.from_arrays(None, trans, quat, name=name)


def write_kitti(path: PathLike, traj: Trajectory) -> None:
    """Write the 3x4 pose matrices, 17 significant digits (stamps are not written).

    Raises
    ------
    LexisgError
        If a pose has a scale other than 1.
    """
    _check_unit_scale(traj, "KITTI")
    p = _params(traj)
    rot = Rotation.from_quat(onp.roll(p[:, :4], -1, axis=1)).as_matrix()
    mats = onp.concatenate([rot, p[:, 4:7, None]], axis=2).reshape(-1, 12)
    Path(path).write_text("\n".join(_format_row(r) for r in mats) + "\n", encoding="utf-8")


# --- EuRoC -----------------------------------------------------------------------


def read_euroc_csv(path: PathLike) -> Trajectory:
    """Read EuRoC ground truth ``timestamp[ns], px, py, pz, qw, qx, qy, qz, ...``.

    Stamps are ``float64(ns) / 1e9`` seconds, as evo computes them.

    Raises
    ------
    LexisgError
        For a line with fewer than 8 values, a non-number, or a non-unit quaternion.
    """
    name = Path(path).name
    rows = []
    for lineno, fields in _rows(path, ","):
        if len(fields) < 8:
            raise LexisgError(
                f"{name}:{lineno}: expected at least 8 comma-separated values "
                f"'timestamp, px, py, pz, qw, qx, qy, qz', found {len(fields)}"
            )
        v = _floats(name, lineno, fields[:8], "EuRoC")
        _check_quat(name, lineno, v[4:8])
        rows.append(v)
    if not rows:
        raise _empty(name)
    mat = onp.asarray(rows, dtype=onp.float64)
    stamps = onp.divide(mat[:, 0], 1e9)
    return Trajectory.from_arrays(stamps, mat[:, 1:4], mat[:, 4:8], name=name)


def read_trajectory(path: PathLike, fmt: str) -> Trajectory:
    """Read ``path`` in format ``fmt``: ``"tum"``, ``"kitti"`` or ``"euroc"``."""
    readers = {"tum": read_tum, "kitti": read_kitti, "euroc": read_euroc_csv}
    if fmt not in readers:
        raise LexisgError(f"fmt: unknown trajectory format {fmt!r}; use one of {sorted(readers)}")
    return readers[fmt](path)
