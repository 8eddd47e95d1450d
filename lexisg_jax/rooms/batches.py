"""Room batches: cutting the frame stream into rooms at transition triggers (paper III.C).

On a trigger at frame ``t`` the frames since the last transition become a batch
(*segment*). The last ``k`` frames of each segment are carried into the next one as
overlap, so the boundary between two rooms is seen by both (paper III.D uses these
frames for transition pairs). Each segment is then subsampled to at most
``max_size`` frames (paper default 60) for the feed-forward model, keeping the
overlap frames at both ends (and so the first and last frame) and spreading the
rest evenly.

Definitions
-----------
Segment ``r`` spans stream frames ``start[r] .. end[r]`` (inclusive). ``end[r]`` is
the ``r``-th trigger (the trigger frame ends its room); a last, *open* segment runs
to the end of the sequence if frames follow the last trigger (``closed = False``).
Segment ``r + 1`` starts with the last ``overlap_in[r + 1] = min(k, new[r])`` frames
of segment ``r``, where ``new[r] = end[r] - end[r - 1]`` counts the frames segment
``r`` did not inherit. Hence every frame belongs to exactly one segment, except the
overlap frames, which belong to exactly two consecutive segments (the last frames of
one and the first of the next).

Everything here is jittable with static capacities; :func:`room_segments` and
:func:`subsample_segment` are vmappable (over sequences / segments).
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error

__all__ = [
    "DEFAULT_MAX_BATCH",
    "DEFAULT_OVERLAP",
    "RoomBatches",
    "RoomSegments",
    "close_segment",
    "room_batches",
    "room_segments",
    "subsample_segment",
]

DEFAULT_MAX_BATCH = 60
"""Paper's batch size (III.G / Table: 60 performs best)."""

DEFAULT_OVERLAP = 3
"""Frames carried from one room into the next (the paper says "a small number")."""


@jdc.pytree_dataclass
class RoomSegments:
    """Up to ``R`` segments (rooms) of a frame sequence."""

    start: jax.Array
    """``(R,)`` int32 first stream frame (inclusive, includes the incoming overlap)."""
    end: jax.Array
    """``(R,)`` int32 last stream frame (inclusive)."""
    overlap_in: jax.Array
    """``(R,)`` int32 frames at the start shared with the previous segment."""
    overlap_out: jax.Array
    """``(R,)`` int32 frames at the end carried into the next segment."""
    closed: jax.Array
    """``(R,)`` bool, ended by a trigger (False for the open last segment)."""
    valid: jax.Array
    """``(R,)`` bool, a real segment (False for padding)."""
    overflow: jax.Array
    """``()`` bool, more segments than the capacity ``R`` (the extra are dropped)."""


@jdc.pytree_dataclass
class RoomBatches:
    """Subsampled batches of the segments: stream frame indices, padded to ``max_size``."""

    frames: jax.Array
    """``(R, max_size)`` int32 stream frame indices, ascending within a row."""
    mask: jax.Array
    """``(R, max_size)`` bool; False entries are padding (``frames`` then repeats ``end``)."""
    count: jax.Array
    """``(R,)`` int32 number of frames in each batch."""
    head: jax.Array
    """``(R,)`` int32 number of leading entries that are incoming-overlap frames."""
    tail: jax.Array
    """``(R,)`` int32 number of trailing entries (of the ``count``) carried forward."""


def _check_overlap_and_size(overlap: int, max_size: int) -> None:
    if int(overlap) < 0:
        raise field_error("overlap", None, f"{overlap} is negative")
    if int(max_size) < 2 * max(int(overlap), 1):
        raise field_error(
            "max_size",
            None,
            f"{max_size} cannot hold the overlap frames at both ends (2 * max(overlap, 1) "
            f"= {2 * max(int(overlap), 1)})",
        )


def room_segments(
    triggers: jax.Array, overlap: int = DEFAULT_OVERLAP, capacity: int | None = None
) -> RoomSegments:
    """Segments of a ``(T,)`` bool trigger sequence; jittable (static ``capacity``).

    ``capacity`` (static) bounds the number of segments; default ``T``. Eagerly,
    refuses an empty or non-1-D sequence and a negative overlap.
    """
    if not isinstance(triggers, jax.core.Tracer):
        arr = onp.asarray(triggers)
        if arr.ndim != 1:
            raise field_error("triggers", None, f"shape {arr.shape}, expected (T,)")
        if arr.shape[0] == 0:
            raise field_error("triggers", None, "empty sequence (T = 0)")
        if arr.dtype != onp.bool_:
            raise field_error("triggers", None, f"dtype {arr.dtype}, expected bool")
        if int(overlap) < 0:
            raise field_error("overlap", None, f"{overlap} is negative")
    triggers = jnp.asarray(triggers)
    t = triggers.shape[-1]
    cap = t if capacity is None else int(capacity)
    ends_mask = triggers.at[t - 1].set(True)
    n_seg = jnp.sum(ends_mask, dtype=jnp.int32)
    (ends,) = jnp.nonzero(ends_mask, size=cap, fill_value=t - 1)
    ends = ends.astype(jnp.int32)
    valid = jnp.arange(cap) < n_seg
    prev_end = jnp.concatenate([jnp.array([-1], jnp.int32), ends[:-1]])
    new = ends - prev_end  # frames not inherited (>= 1 for valid segments)
    out = jnp.minimum(jnp.int32(overlap), new)
    ov_in = jnp.concatenate([jnp.array([0], jnp.int32), out[:-1]])
    start = prev_end + 1 - ov_in
    is_last = jnp.arange(cap) == n_seg - 1
    closed = triggers[ends] & valid
    out = jnp.where(is_last & ~closed, 0, out)  # an open segment carries nothing yet
    zero = jnp.zeros_like(ends)
    return RoomSegments(
        start=jnp.where(valid, start, zero).astype(jnp.int32),
        end=jnp.where(valid, ends, zero).astype(jnp.int32),
        overlap_in=jnp.where(valid, ov_in, zero).astype(jnp.int32),
        overlap_out=jnp.where(valid, out, zero).astype(jnp.int32),
        closed=closed,
        valid=valid,
        overflow=n_seg > cap,
    )


def subsample_segment(
    start: jax.Array,
    end: jax.Array,
    head: jax.Array,
    tail: jax.Array,
    max_size: int = DEFAULT_MAX_BATCH,
) -> Tuple[jax.Array, jax.Array]:
    """At most ``max_size`` (static) stream frames of ``start..end``; jittable, vmappable.

    Keeps the first ``max(head, 1)`` and last ``max(tail, 1)`` frames (the overlap
    frames and the two boundary frames) and spreads the remaining slots evenly over
    the middle (slot ``i`` of ``m`` takes middle frame ``floor((i + 1/2) n_mid / m)``).
    Returns ``(frames (max_size,), mask (max_size,))``; padding repeats ``end``.
    ``head + tail`` is clipped to ``max_size`` (validate with :func:`room_batches`).
    """
    start = jnp.asarray(start, jnp.int32)
    end = jnp.asarray(end, jnp.int32)
    n = end - start + 1
    slots = jnp.arange(max_size, dtype=jnp.int32)
    h = jnp.clip(jnp.maximum(jnp.asarray(head, jnp.int32), 1), 0, max_size // 2)
    tl = jnp.clip(jnp.maximum(jnp.asarray(tail, jnp.int32), 1), 0, max_size - h)
    # Case n <= max_size: every frame.
    all_frames = start + slots
    # Case n > max_size: head | evenly spread middle | tail.
    m = max_size - h - tl  # middle slots
    n_mid = n - h - tl  # middle frames (> m here)
    i = slots - h
    mid = start + h + ((2 * i + 1) * n_mid) // (2 * jnp.maximum(m, 1))
    tail_frames = end - (max_size - 1 - slots)
    sub = jnp.where(slots < h, start + slots, jnp.where(slots < h + m, mid, tail_frames))
    fits = n <= max_size
    frames = jnp.where(fits, all_frames, sub)
    mask = jnp.where(fits, slots < n, True)
    frames = jnp.where(mask, frames, end)
    return frames.astype(jnp.int32), mask


def room_batches(
    segments: RoomSegments, max_size: int = DEFAULT_MAX_BATCH
) -> RoomBatches:
    """Subsample every segment with :func:`subsample_segment` (vmap); jittable.

    Eagerly, refuses a ``max_size`` that cannot hold a segment's overlaps.
    """
    if not isinstance(segments.start, jax.core.Tracer):
        need = onp.maximum(
            onp.asarray(segments.overlap_in), onp.asarray(segments.overlap_out)
        )
        _check_overlap_and_size(int(need.max(initial=0)), max_size)
    frames, mask = jax.vmap(subsample_segment, in_axes=(0, 0, 0, 0, None))(
        segments.start, segments.end, segments.overlap_in, segments.overlap_out, max_size
    )
    mask = mask & segments.valid[:, None]
    return RoomBatches(
        frames=frames,
        mask=mask,
        count=jnp.sum(mask, axis=-1, dtype=jnp.int32),
        head=jnp.where(segments.valid, segments.overlap_in, 0),
        tail=jnp.where(segments.valid, segments.overlap_out, 0),
    )


def close_segment(
    start: jax.Array,
    overlap_in: jax.Array,
    end: jax.Array,
    overlap: int = DEFAULT_OVERLAP,
    max_size: int = DEFAULT_MAX_BATCH,
) -> Tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Streaming form: close the segment ``start..end`` on a trigger at ``end``.

    Returns ``(frames (max_size,), mask, next_start, next_overlap_in)``: the batch (as
    :func:`subsample_segment`) and where the next segment starts. Gives the same
    batches as :func:`room_segments` + :func:`room_batches` on the whole sequence.
    Jittable. Eagerly, refuses ``end < start + overlap_in`` (nothing new in the
    segment), a negative overlap and a ``max_size`` too small for the overlaps.
    """
    if not any(isinstance(x, jax.core.Tracer) for x in (start, overlap_in, end)):
        _check_overlap_and_size(overlap, max_size)
        if int(end) < int(start) + int(overlap_in):
            raise field_error(
                "end",
                None,
                f"segment {int(start)}..{int(end)} has no frame after its "
                f"{int(overlap_in)} overlap frames (empty batch)",
            )
    start = jnp.asarray(start, jnp.int32)
    end = jnp.asarray(end, jnp.int32)
    ov_in = jnp.asarray(overlap_in, jnp.int32)
    new = end - (start + ov_in) + 1
    out = jnp.minimum(jnp.int32(overlap), new)
    frames, mask = subsample_segment(start, end, ov_in, out, max_size)
    return frames, mask, end + 1 - out, out
