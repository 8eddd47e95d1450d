"""Field-level input checks (eager numpy, never inside ``jit``).

Each check takes one array-like value and the name of the field it came from, and
raises :class:`~lexisg_jax.errors.LexisgError` naming the field and the index of the
first bad entry (``"edges.measured[3, 7]: not finite"``). Nothing is repaired.

These are the bottom layer of input validation: they know no graph type, so every
module (the room graph, the scene graph, the file readers) can use them.
The graph-level checks are :func:`lexisg_jax.graph.validate_room_graph` and
:func:`lexisg_jax.scene_graph.validate_scene_graph` (both also in
:mod:`lexisg_jax.validation`).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as onp

from .errors import field_error

__all__ = [
    "QUATERNION_NORM_TOL",
    "check_bool",
    "check_finite",
    "check_index_array",
    "check_int",
    "check_positive",
    "check_shape",
    "check_sim3_params",
    "check_sqrt_info",
    "first_index",
    "is_traced",
]

QUATERNION_NORM_TOL = 1e-6
"""Largest accepted ``| |q| - 1 |`` of a stored quaternion."""



def is_traced(*values: Any) -> bool:
    """True when any leaf of ``values`` is a jax tracer (we are inside a transform)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(values))


def first_index(bad: onp.ndarray) -> str | None:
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
        raise field_error(field, first_index(bad), "not finite")
    return arr


def check_positive(value: Any, field: str) -> onp.ndarray:
    """Refuse non-finite or non-positive entries (e.g. a scale or a sigma)."""
    arr = check_finite(onp.asarray(value, dtype=float), field)
    bad = ~(arr > 0)
    if bad.any():
        raise field_error(field, first_index(bad), f"not positive ({arr[bad].flat[0]!r})")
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
        k = first_index(bad)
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
        raise field_error(field, first_index(bad), "singular square-root information")
    return arr


def check_bool(value: Any, shape: tuple[int, ...], field: str) -> onp.ndarray:
    arr = onp.asarray(value)
    if arr.dtype != bool:
        raise field_error(field, None, f"wrong dtype {arr.dtype}, expected bool")
    return check_shape(arr, shape, field)


def check_int(value: Any, shape: tuple[int, ...], field: str) -> onp.ndarray:
    arr = onp.asarray(value)
    if arr.dtype == bool or not onp.issubdtype(arr.dtype, onp.integer):
        raise field_error(field, None, f"wrong dtype {arr.dtype}, expected integer")
    return check_shape(arr, shape, field)
