"""Checks shared by the front-end protocols' results: shapes against symbolic specs,
dtypes, integer ranges, finiteness; and the image and frame-id checks front-ends call."""

from __future__ import annotations

from typing import Dict, Mapping, Optional, Sequence, Tuple

import jax
import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError, field_error
from ..sim3 import Sim3

#: Tolerance on ``poses[0] == identity`` (rotation, translation, log-scale entries).
IDENTITY_TOLERANCE = 1e-3

Dim = object  # an int (exact size) or a str (symbol bound across fields)


def _is_concrete(x: object) -> bool:
    """True for a concrete array (numpy or a non-traced JAX array)."""
    if isinstance(x, jax.core.Tracer):
        return False
    return isinstance(x, (onp.ndarray, jax.Array))


def _leaf_arrays(obj: object, names: Sequence[str]) -> Optional[Dict[str, object]]:
    """The named fields as arrays (``Sim3`` -> its parameters), or None to skip checks."""
    out: Dict[str, object] = {}
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, Sim3):
            value = value.wxyz_xyz_logs
        if not _is_concrete(value):
            return None
        out[name] = value
    return out


def _check_shapes(
    cls_name: str,
    arrays: Mapping[str, object],
    specs: Mapping[str, Tuple[Dim, ...]],
) -> Tuple[Tuple[int, ...], Dict[str, int]]:
    """Check every array against its trailing-shape spec; return (batch axes, sizes)."""
    batch: Optional[Tuple[int, ...]] = None
    sizes: Dict[str, int] = {}
    where: Dict[str, str] = {}
    for name, spec in specs.items():
        shape = tuple(arrays[name].shape)  # type: ignore[attr-defined]
        nb = len(shape) - len(spec)
        if nb < 0 or (batch is not None and shape[:nb] != batch):
            want = ("..." if batch is None else str(batch)[1:-1].rstrip(","),)
            want_str = ", ".join([w for w in want if w] + [str(s) for s in spec])
            raise field_error(
                f"{cls_name}.{name}", None, f"shape {shape}, expected ({want_str})"
            )
        if batch is None:
            batch = shape[:nb]
        for axis, (dim, size) in enumerate(zip(spec, shape[nb:])):
            if isinstance(dim, int):
                if size != dim:
                    raise field_error(
                        f"{cls_name}.{name}",
                        None,
                        f"shape {shape}: axis {nb + axis} has size {size}, expected {dim}",
                    )
            else:
                sym = str(dim)
                if sym in sizes and sizes[sym] != size:
                    raise field_error(
                        f"{cls_name}.{name}",
                        None,
                        f"shape {shape}: axis {nb + axis} has size {size}, but {sym} = "
                        f"{sizes[sym]} from {cls_name}.{where[sym]}",
                    )
                sizes.setdefault(sym, size)
                where.setdefault(sym, name)
    return batch or (), sizes


def _check_dtype(cls_name: str, name: str, array: object, kind: str) -> None:
    """``kind``: 'f' floating, 'i' integer, 'b' bool."""
    dtype = onp.dtype(array.dtype)  # type: ignore[attr-defined]
    ok = {
        "f": onp.issubdtype(dtype, onp.floating),
        "i": onp.issubdtype(dtype, onp.integer),
        "b": dtype == onp.bool_,
    }[kind]
    if not ok:
        want = {"f": "floating point", "i": "integer", "b": "bool"}[kind]
        raise field_error(f"{cls_name}.{name}", None, f"dtype {dtype}, expected {want}")


def _first_bad(mask: onp.ndarray) -> Tuple[int, ...]:
    """Index (tuple) of the first True entry of ``mask``."""
    return tuple(int(i) for i in onp.argwhere(mask)[0])


def _fmt_index(index: Tuple[int, ...]) -> str:
    return ", ".join(str(i) for i in index)


def _check_range(
    cls_name: str, name: str, array: object, low: int, high: int, what: str
) -> None:
    """Every entry in ``[low, high)``."""
    values = onp.asarray(array)
    bad = (values < low) | (values >= high)
    if bad.any():
        idx = _first_bad(bad)
        raise field_error(
            f"{cls_name}.{name}",
            _fmt_index(idx),
            f"{values[idx]} outside [{low}, {high}) ({what})",
        )


def _finite_problem(
    cls_name: str, obj: object, names: Sequence[str]
) -> Optional[LexisgError]:
    """The error for the first non-finite entry among ``names``, or None."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, Sim3):
            value = value.wxyz_xyz_logs
        array = onp.asarray(value)
        if not onp.issubdtype(array.dtype, onp.floating):
            continue
        bad = ~onp.isfinite(array)
        if bad.any():
            return field_error(
                f"{cls_name}.{name}", _fmt_index(_first_bad(bad)), "not finite"
            )
    return None


def check_frame_ids(frame_ids: object, count: int, field: str = "frame_ids") -> jax.Array:
    """Validate stream frame indices ``(count,)``: integers, non-negative, unique.

    Returns them as an ``int32`` JAX array.
    """
    ids = onp.asarray(frame_ids)
    if ids.ndim != 1 or ids.shape[0] != count:
        raise field_error(field, None, f"shape {ids.shape}, expected ({count},)")
    if ids.size and not onp.issubdtype(ids.dtype, onp.integer):
        raise field_error(field, None, f"dtype {ids.dtype}, expected integer")
    if (ids < 0).any():
        idx = int(onp.argmax(ids < 0))
        raise field_error(field, idx, f"{ids[idx]} is negative")
    _, first, counts = onp.unique(ids, return_index=True, return_counts=True)
    if (counts > 1).any():
        value = ids[first[counts > 1][0]]
        dup = onp.flatnonzero(ids == value)
        raise field_error(field, int(dup[1]), f"{value} repeats {field}[{dup[0]}]")
    return jnp.asarray(ids, dtype=jnp.int32)


def check_images(images: object, field: str = "images") -> jax.Array:
    """Validate an image batch ``(F, H, W, 3)`` and return it as floats in ``[0, 1]``.

    ``uint8`` input is divided by 255 (``float32``); floating input must be finite
    and in ``[0, 1]`` and keeps its dtype. ``F`` must be at least 1.
    """
    if not hasattr(images, "shape"):
        raise field_error(field, None, f"expected an array, got {type(images).__name__}")
    shape = tuple(images.shape)  # type: ignore[attr-defined]
    if len(shape) != 4 or shape[-1] != 3:
        raise field_error(field, None, f"shape {shape}, expected (F, H, W, 3)")
    if shape[0] == 0:
        raise field_error(field, None, "empty batch (F = 0)")
    if shape[1] == 0 or shape[2] == 0:
        raise field_error(field, None, f"shape {shape}: zero-sized image")
    dtype = onp.dtype(images.dtype)  # type: ignore[attr-defined]
    if dtype == onp.uint8:
        return jnp.asarray(images).astype(jnp.float32) / 255.0
    if not onp.issubdtype(dtype, onp.floating):
        raise field_error(field, None, f"dtype {dtype}, expected uint8 or floating point")
    arr = jnp.asarray(images)
    if _is_concrete(images):
        host = onp.asarray(arr)
        bad = ~onp.isfinite(host) | (host < 0.0) | (host > 1.0)
        if bad.any():
            idx = _first_bad(bad)
            raise field_error(
                field, _fmt_index(idx), f"{host[idx]} is not a finite value in [0, 1]"
            )
    return arr
