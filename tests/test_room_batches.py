"""Room batches: segment membership, overlaps, subsampling, streaming == batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lexisg_jax.errors import LexisgError
from lexisg_jax.rooms.batches import close_segment, room_batches, room_segments

T = 80
CAP = T  # room capacity: enough for a trigger on every frame


def _compute(triggers, overlap, max_size):
    seg = _seg(jnp.asarray(triggers), overlap, CAP)
    return seg, _bat(seg, max_size)


_seg = jax.jit(room_segments, static_argnums=(1, 2))
_bat = jax.jit(room_batches, static_argnums=(1,))


@st.composite
def _cases(draw):
    p = draw(st.floats(0.0, 0.3))
    seed = draw(st.integers(0, 2**31 - 1))
    triggers = np.random.default_rng(seed).uniform(size=T) < p
    overlap = draw(st.integers(0, 4))
    max_size = draw(st.integers(2 * max(overlap, 1), 24))
    return triggers, overlap, max_size


@settings(max_examples=40, deadline=None)
@given(_cases())
def test_every_frame_in_one_room_except_documented_overlaps(case):
    triggers, overlap, _ = case
    seg = jax.tree.map(np.asarray, _seg(jnp.asarray(triggers), overlap, CAP))
    n = int(seg.valid.sum())
    assert not seg.overflow
    assert n == triggers[:-1].sum() + 1  # one room per trigger, plus the last one
    member = np.zeros((n, T), bool)
    for r in range(n):
        member[r, seg.start[r] : seg.end[r] + 1] = True
        assert seg.end[r] - seg.start[r] + 1 > seg.overlap_in[r]  # something new
        assert seg.closed[r] == triggers[seg.end[r]]
    counts = member.sum(0)
    assert np.all((counts == 1) | (counts == 2))
    for t in np.flatnonzero(counts == 2):
        rooms = np.flatnonzero(member[:, t])
        r = rooms[0]
        assert rooms[1] == r + 1
        # t is among the last overlap_out[r] frames of r and the first overlap_in[r+1] of r+1.
        assert seg.end[r] - t < seg.overlap_out[r]
        assert t - seg.start[r + 1] < seg.overlap_in[r + 1]
        assert seg.overlap_out[r] == seg.overlap_in[r + 1]
    for r in range(n - 1):
        new = seg.end[r] - (seg.end[r - 1] if r else -1)
        assert seg.overlap_in[r + 1] == min(overlap, new)
    assert seg.start[0] == 0 and seg.end[n - 1] == T - 1


@settings(max_examples=40, deadline=None)
@given(_cases())
def test_batches_respect_size_keep_overlaps_and_spread_evenly(case):
    triggers, overlap, max_size = case
    seg, bat = _compute(triggers, overlap, max_size)
    seg, bat = jax.tree.map(np.asarray, seg), jax.tree.map(np.asarray, bat)
    for r in np.flatnonzero(seg.valid):
        frames = bat.frames[r][bat.mask[r]]
        start, end = seg.start[r], seg.end[r]
        n = end - start + 1
        assert frames.size == bat.count[r] == min(n, max_size)
        assert np.all(np.diff(frames) > 0)
        assert frames[0] == start and frames[-1] == end
        assert set(range(start, start + seg.overlap_in[r])) <= set(frames.tolist())
        assert set(range(end - seg.overlap_out[r] + 1, end + 1)) <= set(frames.tolist())
        if n > max_size:
            h, tl = max(seg.overlap_in[r], 1), max(seg.overlap_out[r], 1)
            mid = frames[h : max_size - tl]
            if mid.size >= 2:
                gaps = np.diff(mid)
                assert gaps.max() - gaps.min() <= 1  # evenly spread
    assert np.all(bat.count <= max_size)


@settings(max_examples=25, deadline=None)
@given(_cases())
def test_streaming_close_segment_matches_batch_segmentation(case):
    triggers, overlap, max_size = case
    seg, bat = _compute(triggers, overlap, max_size)
    seg, bat = jax.tree.map(np.asarray, seg), jax.tree.map(np.asarray, bat)
    start, ov_in, r = 0, 0, 0
    for t in np.flatnonzero(triggers):
        frames, mask, start_next, ov_next = jax.tree.map(
            np.asarray, _close(start, ov_in, int(t), overlap, max_size)
        )
        assert seg.start[r] == start and seg.end[r] == t
        np.testing.assert_array_equal(frames[mask], bat.frames[r][bat.mask[r]])
        start, ov_in, r = int(start_next), int(ov_next), r + 1


_close = jax.jit(close_segment, static_argnums=(3, 4))


def test_small_example():
    tr = np.zeros(20, bool)
    tr[[7, 15]] = True
    seg = _seg(jnp.asarray(tr), 2, 4)
    np.testing.assert_array_equal(seg.start[:3], [0, 6, 14])
    np.testing.assert_array_equal(seg.end[:3], [7, 15, 19])
    np.testing.assert_array_equal(seg.valid, [True, True, True, False])
    bat = _bat(seg, 5)
    # head 0 (kept: frame 0), tail 6, 7; two middle slots centred in 1..5.
    np.testing.assert_array_equal(np.asarray(bat.frames[0])[np.asarray(bat.mask[0])], [0, 2, 4, 6, 7])


def test_overflow_is_reported():
    seg = _seg(jnp.ones(10, bool), 1, 4)
    assert bool(seg.overflow) and int(seg.valid.sum()) == 4


def test_bad_inputs_raise():
    with pytest.raises(LexisgError, match=r"triggers: empty sequence"):
        room_segments(jnp.zeros(0, bool))
    with pytest.raises(LexisgError, match=r"triggers: dtype"):
        room_segments(jnp.zeros(5))
    with pytest.raises(LexisgError, match=r"overlap: -1 is negative"):
        room_segments(jnp.zeros(5, bool), overlap=-1)
    with pytest.raises(LexisgError, match=r"end: segment 10..11 has no frame after its 2 overlap"):
        close_segment(10, 2, 11, overlap=2)
    with pytest.raises(LexisgError, match=r"max_size: 5 cannot hold"):
        close_segment(0, 0, 30, overlap=3, max_size=5)
    seg = room_segments(jnp.zeros(30, bool).at[10].set(True), overlap=4)
    with pytest.raises(LexisgError, match=r"max_size"):
        room_batches(seg, max_size=6)
