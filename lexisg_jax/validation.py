"""Input checks at the edges of the library (eager numpy, never inside ``jit``).

Every check raises :class:`~lexisg_jax.errors.LexisgError` whose message names the
field and the index of the first bad entry (``"edges.i[3]: points at padded node 7"``).
Nothing is repaired: an input either passes unchanged or is refused.

The builders in :mod:`lexisg_jax.graph`, :mod:`lexisg_jax.scene_graph` and the file
readers call these functions; call :func:`validate_room_graph` yourself on a graph you
assembled by hand before handing it to an optimiser.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import numpy as onp

from .errors import LexisgError, field_error
from .graph import EdgeKind, RoomEdges, RoomPoseGraph
from .sim3 import Sim3

if TYPE_CHECKING:
    from .scene_graph import SceneGraph

__all__ = [
    "QUATERNION_NORM_TOL",
    "check_finite",
    "check_index_array",
    "check_positive",
    "check_shape",
    "check_sim3_params",
    "check_sqrt_info",
    "is_traced",
    "validate_room_graph",
    "validate_scene_graph",
]

QUATERNION_NORM_TOL = 1e-6
"""Largest accepted ``| |q| - 1 |`` of a stored quaternion."""

_EDGE_KINDS = (EdgeKind.TRANSITION, EdgeKind.LOOP_CLOSURE, EdgeKind.ODOMETRY)


def is_traced(*values: Any) -> bool:
    """True when any leaf of ``values`` is a jax tracer (we are inside a transform)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(values))


def _first(bad: onp.ndarray) -> str | None:
    """Index of the first ``True`` entry of ``bad`` as text (``3`` or ``3, 1``)."""
    if bad.ndim == 0:
        return None
    idx = onp.argwhere(bad)[0]
    return ", ".join(str(int(k)) for k in idx)


def check_shape(value: Any, shape: tuple[int | None, ...], field: str) -> onp.ndarray:
    """Return ``value`` as a numpy array after checking its shape (``None`` = any)."""
    arr = onp.asarray(value)
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape)
    ):
        want_txt = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise field_error(field, None, f"wrong shape {arr.shape}, expected {want_txt}")
    return arr


def check_finite(value: Any, field: str) -> onp.ndarray:
    """Refuse NaN or infinite entries; float dtype required. Returns the numpy array."""
    arr = onp.asarray(value)
    if not onp.issubdtype(arr.dtype, onp.floating):
        raise field_error(field, None, f"wrong dtype {arr.dtype}, expected floating")
    bad = ~onp.isfinite(arr)
    if bad.any():
        raise field_error(field, _first(bad), "not finite")
    return arr


def check_positive(value: Any, field: str) -> onp.ndarray:
    """Refuse non-finite or non-positive entries (e.g. a scale or a sigma)."""
    arr = check_finite(onp.asarray(value, dtype=float), field)
    bad = ~(arr > 0)
    if bad.any():
        raise field_error(field, _first(bad), f"not positive ({arr[bad].flat[0]!r})")
    return arr


def check_index_array(value: Any, field: str) -> onp.ndarray:
    """A 1-D integer array (bool refused); returns it as int64."""
    arr = onp.asarray(value)
    if arr.ndim == 0:
        arr = arr[None]
    if arr.size and (arr.dtype == bool or not onp.issubdtype(arr.dtype, onp.integer)):
        raise field_error(field, None, f"wrong dtype {arr.dtype}, expected integer")
    if arr.ndim != 1:
        raise field_error(field, None, f"wrong shape {arr.shape}, expected (*,)")
    return arr.astype(onp.int64)


def check_sim3_params(params: Any, field: str, rows: onp.ndarray | None = None) -> onp.ndarray:
    """Check ``(*, 8)`` Sim(3) parameters: finite, unit quaternion.

    ``rows`` (bool, leading shape) restricts the unit-quaternion check; finiteness is
    always checked everywhere, padding included.
    """
    arr = onp.asarray(params)
    if arr.ndim < 1 or arr.shape[-1] != 8:
        raise field_error(field, None, f"wrong shape {arr.shape}, expected (*, 8)")
    check_finite(arr, field)
    norm_err = onp.abs(onp.linalg.norm(arr[..., :4], axis=-1) - 1.0)
    bad = norm_err > QUATERNION_NORM_TOL
    if rows is not None:
        bad &= rows
    if bad.any():
        k = _first(bad)
        err = float(norm_err[bad].flat[0])
        raise field_error(field, k, f"quaternion not unit (| |q| - 1 | = {err:.3g})")
    return arr


def check_sqrt_info(sqrt_info: Any, field: str, rows: onp.ndarray | None = None) -> onp.ndarray:
    """Check ``(*, 7, 7)`` square-root information: finite and non-singular.

    Singular means the smallest singular value is below numpy's rank tolerance
    ``sigma_max * 7 * eps``. ``rows`` restricts the singularity check.
    """
    arr = onp.asarray(sqrt_info)
    if arr.ndim < 2 or arr.shape[-2:] != (7, 7):
        raise field_error(field, None, f"wrong shape {arr.shape}, expected (*, 7, 7)")
    check_finite(arr, field)
    if arr.size == 0:
        return arr
    sv = onp.linalg.svd(arr.astype(onp.float64), compute_uv=False)
    tol = sv[..., :1] * 7 * onp.finfo(arr.dtype).eps
    bad = (sv[..., -1:] <= tol)[..., 0]
    if rows is not None:
        bad &= rows
    if bad.any():
        raise field_error(field, _first(bad), "singular square-root information")
    return arr


def _check_bool(value: Any, shape: tuple[int, ...], field: str) -> onp.ndarray:
    arr = onp.asarray(value)
    if arr.dtype != bool:
        raise field_error(field, None, f"wrong dtype {arr.dtype}, expected bool")
    return check_shape(arr, shape, field)


def _check_int(value: Any, shape: tuple[int, ...], field: str) -> onp.ndarray:
    arr = onp.asarray(value)
    if arr.dtype == bool or not onp.issubdtype(arr.dtype, onp.integer):
        raise field_error(field, None, f"wrong dtype {arr.dtype}, expected integer")
    return check_shape(arr, shape, field)


def validate_room_graph(graph: RoomPoseGraph) -> RoomPoseGraph:
    """Check a (single, un-stacked) room pose graph; return it unchanged.

    Checks types, shapes and dtypes of every field; finite poses, measurements and
    square-root information everywhere (padding included); unit quaternions; for
    valid edges, endpoints in range, live (not padded or removed) and distinct, a known
    kind and non-singular square-root information; a live anchor (unless the graph
    has no live node at all).

    Raises
    ------
    LexisgError
        Naming the field and index of the first problem.
    """
    if not isinstance(graph, RoomPoseGraph):
        raise field_error("graph", None, f"expected RoomPoseGraph, got {type(graph).__name__}")
    if is_traced(graph):
        raise LexisgError("graph: validate_room_graph cannot run inside jit/vmap")
    if not isinstance(graph.poses, Sim3):
        raise field_error("poses", None, f"expected Sim3, got {type(graph.poses).__name__}")
    edges = graph.edges
    if not isinstance(edges, RoomEdges):
        raise field_error("edges", None, f"expected RoomEdges, got {type(edges).__name__}")
    if not isinstance(edges.measured, Sim3):
        raise field_error(
            "edges.measured", None, f"expected Sim3, got {type(edges.measured).__name__}"
        )

    poses = check_shape(graph.poses.wxyz_xyz_logs, (None, 8), "poses")
    n = poses.shape[0]
    mask = _check_bool(graph.node_mask, (n,), "node_mask")
    anchor = _check_int(graph.anchor, (), "anchor")
    check_sim3_params(poses, "poses")

    e_i = _check_int(edges.i, (None,), "edges.i")
    e = e_i.shape[0]
    e_j = _check_int(edges.j, (e,), "edges.j")
    kind = _check_int(edges.kind, (e,), "edges.kind")
    valid = _check_bool(edges.valid, (e,), "edges.valid")
    meas = check_shape(edges.measured.wxyz_xyz_logs, (e, 8), "edges.measured")
    sqrt_info = check_shape(edges.sqrt_info, (e, 7, 7), "edges.sqrt_info")
    if meas.dtype != poses.dtype:
        raise field_error("edges.measured", None, f"dtype {meas.dtype} != poses dtype {poses.dtype}")
    if sqrt_info.dtype != poses.dtype:
        raise field_error(
            "edges.sqrt_info", None, f"dtype {sqrt_info.dtype} != poses dtype {poses.dtype}"
        )
    check_sim3_params(meas, "edges.measured")
    check_sqrt_info(sqrt_info, "edges.sqrt_info", rows=valid)

    for name, idx in (("edges.i", e_i), ("edges.j", e_j)):
        out = valid & ((idx < 0) | (idx >= n))
        if out.any():
            k = int(onp.argmax(out))
            raise field_error(name, k, f"node {int(idx[k])} out of range [0, {n})")
        dead = valid & ~mask[onp.clip(idx, 0, max(n - 1, 0))] if n else valid
        if dead.any():
            k = int(onp.argmax(dead))
            raise field_error(name, k, f"points at padded or removed node {int(idx[k])}")
    same = valid & (e_i == e_j)
    if same.any():
        k = int(onp.argmax(same))
        raise field_error("edges.j", k, f"edge joins node {int(e_i[k])} to itself")
    bad_kind = valid & ~onp.isin(kind, _EDGE_KINDS)
    if bad_kind.any():
        k = int(onp.argmax(bad_kind))
        raise field_error("edges.kind", k, f"unknown edge kind {int(kind[k])}")

    a = int(anchor)
    if mask.any() and not (0 <= a < n and mask[a]):
        raise field_error("anchor", None, f"node {a} is not a live node")
    return graph


def validate_scene_graph(sg: "SceneGraph") -> "SceneGraph":
    """Check a (single) scene graph eagerly; return it unchanged.

    Checks the room graph (:func:`validate_room_graph`), shapes
    and dtypes of every array, finite values, frame ranges, failure codes, point ranges
    inside the written rows with matching owners, live parent rooms, unit object
    quaternions, labels >= -1 and boxes with ``min <= max``.

    Raises
    ------
    LexisgError
        Naming the field and index of the first problem.
    """
    from . import graph as rg
    from .scene_graph import FailureReason, SceneGraph

    if not isinstance(sg, SceneGraph):
        raise field_error("scene", None, f"expected SceneGraph, got {type(sg).__name__}")
    validate_room_graph(sg.rooms)
    n = rg.node_capacity(sg.rooms)
    live_rooms = onp.asarray(sg.rooms.node_mask)
    ra = sg.room_attrs
    for name in ("frame_start", "frame_end", "failure_reason", "point_offset", "point_count"):
        arr = check_shape(getattr(ra, name), (n,), f"room_attrs.{name}")
        if not onp.issubdtype(arr.dtype, onp.integer):
            raise field_error(f"room_attrs.{name}", None, f"wrong dtype {arr.dtype}")
    check_shape(ra.failed, (n,), "room_attrs.failed")
    fs, fe = onp.asarray(ra.frame_start), onp.asarray(ra.frame_end)
    unknown = (fs == -1) & (fe == -1)
    bad = live_rooms & ~unknown & ~((fs >= 0) & (fs <= fe))
    if bad.any():
        k = int(onp.argmax(bad))
        raise field_error("room_attrs.frame_end", k, f"frame range [{fs[k]}, {fe[k]}) is invalid")
    reason = onp.asarray(ra.failure_reason)
    bad = ~onp.isin(reason, FailureReason.ALL) | (onp.asarray(ra.failed) != (reason != 0))
    if bad.any():
        k = int(onp.argmax(bad))
        raise field_error("room_attrs.failure_reason", k, "unknown code or inconsistent with failed")

    def check_buffer(prefix, slots, buf, owner, used, offsets, counts, live):
        """``prefix``: the buffer field; ``slots``: the field holding offsets/counts."""
        cap = check_shape(buf, (None, 3), prefix).shape[0]
        check_finite(buf, prefix)
        own_field = prefix.replace("_points", "_point_owner")
        own = onp.asarray(check_shape(owner, (cap,), own_field))
        u = int(used)
        if not 0 <= u <= cap:
            raise field_error(f"{prefix}_used", None, f"{u} not in [0, {cap}]")
        off, cnt = onp.asarray(offsets), onp.asarray(counts)
        bad_cnt = cnt < 0
        if bad_cnt.any():
            raise field_error(f"{slots}.point_count", int(onp.argmax(bad_cnt)), "negative")
        for k in onp.flatnonzero(live & (cnt > 0)):
            lo, hi = int(off[k]), int(off[k] + cnt[k])
            if lo < 0 or hi > u:
                raise field_error(
                    f"{slots}.point_offset", int(k), f"rows [{lo}, {hi}) outside written [0, {u})"
                )
            if not (own[lo:hi] == k).all():
                raise field_error(own_field, lo + int(onp.argmax(own[lo:hi] != k)),
                                  f"row not owned by slot {int(k)}")

    check_buffer(
        "room_points", "room_attrs", sg.room_points, sg.room_point_owner, sg.room_points_used,
        ra.point_offset, ra.point_count, live_rooms,
    )
    ob = sg.objects
    m = check_shape(ob.mask, (None,), "objects.mask").shape[0]
    alive = onp.asarray(ob.mask)
    check_shape(ob.room, (m,), "objects.room")
    params = check_shape(ob.pose.wxyz_xyz_logs, (m, 8), "objects.pose")
    check_sim3_params(params, "objects.pose")
    feat = check_shape(ob.feature, (m, None), "objects.feature")
    check_finite(feat, "objects.feature")
    label = onp.asarray(check_shape(ob.label, (m,), "objects.label"))
    aabb = check_finite(check_shape(ob.aabb, (m, 2, 3), "objects.aabb"), "objects.aabb")
    parent = onp.asarray(ob.room)
    orphan = alive & ~((parent >= 0) & (parent < n) & live_rooms[onp.clip(parent, 0, n - 1)])
    if orphan.any():
        k = int(onp.argmax(orphan))
        raise field_error("objects.room", k, f"parent room {parent[k]} is not a live room")
    bad = alive & (label < -1)
    if bad.any():
        raise field_error("objects.label", int(onp.argmax(bad)), "label id below -1")
    bad = alive & (aabb[:, 0] > aabb[:, 1]).any(axis=1)
    if bad.any():
        raise field_error("objects.aabb", int(onp.argmax(bad)), "min > max")
    check_buffer(
        "object_points", "objects", sg.object_points, sg.object_point_owner, sg.object_points_used,
        ob.point_offset, ob.point_count, alive,
    )
    return sg
