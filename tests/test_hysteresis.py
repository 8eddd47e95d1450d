"""Hysteresis: persistence, sustained cues, minimum room length, scan == streaming."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lexisg_jax.errors import LexisgError
from lexisg_jax.rooms.hysteresis import (
    hysteresis_params,
    hysteresis_step,
    hysteresis_step_jit,
    initial_hysteresis_state,
    run_hysteresis,
)

T = 96  # fixed length: one compilation for every example
THR = 0.5

_run = jax.jit(lambda s, p: run_hysteresis(s, p)[1])


@jax.jit
def _run_states(scores, params):
    def body(state, s):
        new, trig = hysteresis_step(state, s, params)
        return new, (trig, state)

    return jax.lax.scan(body, initial_hysteresis_state(params), scores)[1]


def _params(persistence, min_room_length, decay=1.0, release=None):
    return hysteresis_params(
        threshold=THR, persistence=persistence, min_room_length=min_room_length,
        decay=decay, release=release,
    )


@st.composite
def _spike_sequences(draw):
    persistence = draw(st.integers(2, 6))
    decay = draw(st.sampled_from([0.5, 1.0, 2.0]))
    gap = math.ceil(persistence / decay)
    scores = np.zeros(T)
    t = draw(st.integers(0, 10))
    while t < T:
        length = draw(st.integers(1, persistence - 1))
        height = draw(st.sampled_from([0.51, 0.9, 1.0, 1e6, 1e300, np.inf]))
        scores[t : t + length] = height
        t += length + gap + draw(st.integers(0, 4))
    quiet = draw(st.floats(-1.0, THR))
    scores[scores == 0] = quiet
    return scores, persistence, decay


@settings(max_examples=40, deadline=None)
@given(_spike_sequences())
def test_isolated_spikes_shorter_than_persistence_never_trigger(case):
    scores, persistence, decay = case
    trig = _run(jnp.asarray(scores), _params(persistence, 1, decay))
    assert not bool(jnp.any(trig))


@settings(max_examples=40, deadline=None)
@given(
    persistence=st.integers(1, 8),
    min_len=st.integers(1, 30),
    start=st.integers(0, 40),
    extra=st.integers(0, 20),
    seed=st.integers(0, 2**31 - 1),
)
def test_sustained_cue_always_triggers(persistence, min_len, start, extra, seed):
    rng = np.random.default_rng(seed)
    scores = rng.uniform(-1.0, THR, size=T)  # background below threshold (re-arms)
    start = max(start, min_len)  # the room is long enough when the cue ends
    length = persistence + extra
    scores[start : start + length] = rng.uniform(THR + 1e-6, 5.0, size=min(length, T - start))
    trig = np.asarray(_run(jnp.asarray(scores), _params(persistence, min_len)))
    if start + persistence <= T:
        first = np.flatnonzero(trig)
        assert first.size >= 1
        # Exactly at the persistence-th cue frame: confidence starts at 0 before the cue.
        assert first[0] == start + persistence - 1


@settings(max_examples=30, deadline=None)
@given(
    persistence=st.integers(1, 6),
    min_len=st.integers(1, 25),
    decay=st.sampled_from([0.25, 1.0, 3.0]),
    seed=st.integers(0, 2**31 - 1),
    p_cue=st.floats(0.2, 0.95),
)
def test_random_sequences_properties(persistence, min_len, decay, seed, p_cue):
    """Rooms are never shorter than min_len; every armed, long-enough cue run triggers."""
    rng = np.random.default_rng(seed)
    above = rng.uniform(size=T) < p_cue
    scores = np.where(above, rng.uniform(THR + 1e-3, 3, T), rng.uniform(-1, THR, T))
    params = _params(persistence, min_len, decay)
    trig, states = _run_states(jnp.asarray(scores), params)
    trig = np.asarray(trig)
    t_idx = np.flatnonzero(trig)
    # Minimum room length: first room and every later room.
    if t_idx.size:
        assert t_idx[0] + 1 >= min_len
        assert np.all(np.diff(t_idx) >= min_len)
    # Confidence is bounded by the persistence.
    assert np.all(np.asarray(states.confidence) <= persistence)
    # Sustained runs: persistence consecutive cue frames, armed at the start, room long
    # enough by the end -> a trigger inside the run.
    armed = np.asarray(states.armed)
    length = np.asarray(states.room_length)
    for t0 in range(T - persistence + 1):
        if above[t0 : t0 + persistence].all() and armed[t0] and length[t0] + persistence >= min_len:
            assert trig[t0 : t0 + persistence].any(), t0


@settings(max_examples=25, deadline=None)
@given(
    persistence=st.integers(1, 6),
    min_len=st.integers(1, 20),
    decay=st.sampled_from([0.5, 1.0, 2.0]),
    release=st.sampled_from([0.2, 0.5]),
    seed=st.integers(0, 2**31 - 1),
)
def test_scan_and_streaming_give_identical_triggers(persistence, min_len, decay, release, seed):
    rng = np.random.default_rng(seed)
    scores = jnp.asarray(rng.uniform(0, 1, size=T))
    params = _params(persistence, min_len, decay, release)
    scanned = np.asarray(_run(scores, params))
    state = initial_hysteresis_state(params)
    streamed = []
    for s in scores:
        state, trig = hysteresis_step_jit(state, s, params)
        streamed.append(bool(trig))
    np.testing.assert_array_equal(scanned, np.array(streamed))


def test_vmap_over_parameter_sets_and_sequences_matches_single_runs():
    rng = np.random.default_rng(0)
    seqs = jnp.asarray(rng.uniform(size=(3, T)))
    sweep = hysteresis_params(
        threshold=np.array([0.3, 0.5, 0.7, 0.5]), persistence=np.array([2, 3, 4, 1]),
        min_room_length=np.array([5, 10, 3, 8]), decay=np.array([1.0, 0.5, 2.0, 1.0]),
    )
    out = jax.jit(jax.vmap(jax.vmap(lambda s, p: run_hysteresis(s, p)[1], (None, 0)), (0, None)))(
        seqs, sweep
    )
    assert out.shape == (3, 4, T)
    assert out.any()  # the comparison below is not vacuous
    for i in range(3):
        for k in range(4):
            one = jax.tree.map(lambda x: x[k], sweep)
            np.testing.assert_array_equal(out[i, k], _run(seqs[i], one))


def test_trigger_resets_confidence_and_requires_rearming():
    # Cue held for a long time: with release below threshold, no second trigger until
    # the score falls below release.
    scores = np.full(T, 0.9)
    scores[60] = 0.1  # re-arm
    params = _params(3, 5, release=0.3)
    trig, states = _run_states(jnp.asarray(scores), params)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(trig)), [4, 63])
    assert float(states.confidence[5]) == 0.0 and not bool(states.armed[5])


def test_float32_and_float64_agree():
    scores = np.random.default_rng(5).uniform(size=T)
    p64 = _params(3, 7)
    p32 = hysteresis_params(threshold=THR, persistence=3, min_room_length=7, dtype=jnp.float32)
    np.testing.assert_array_equal(
        _run(jnp.asarray(scores), p64), _run(jnp.asarray(scores, jnp.float32), p32)
    )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(persistence=0), r"persistence: 0.0 must be an integer >= 1"),
        (dict(persistence=2.5), r"persistence: 2.5 must be an integer"),
        (dict(decay=0.0), r"decay: 0.0 must be positive"),
        (dict(release=0.9), r"release: 0.9 must not exceed threshold"),
        (dict(min_room_length=0), r"min_room_length: must be >= 1"),
        (dict(threshold=np.nan), r"threshold: not finite"),
        (dict(persistence=np.array([1, 0])), r"persistence\[1\]"),
    ],
)
def test_bad_parameters_raise(kwargs, match):
    with pytest.raises(LexisgError, match=match):
        hysteresis_params(**kwargs)


# --- blocked runs (long sequences): identical to the plain scan -------------------------

_TB = 200  # 12 blocks of 16 plus a tail of 8
_run_plain = jax.jit(lambda s, p: run_hysteresis(s, p, block=0))
_run_blocked = jax.jit(lambda s, p: run_hysteresis(s, p, block=16))
_run_blocked_vmap = jax.jit(jax.vmap(lambda s, p: run_hysteresis(s, p, block=16), (None, 0)))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), p_cue=st.sampled_from([0.05, 0.3, 0.7]))
def test_blocked_run_is_identical_to_the_plain_scan(seed, p_cue):
    rng = np.random.default_rng(seed)
    # persistent cues and long quiet stretches (some parameter sets never trigger in a
    # block, which is where a guessed block start cannot be forgotten)
    scores = jnp.asarray(np.where(rng.uniform(size=_TB) < p_cue, rng.uniform(0.5, 1.0, _TB),
                                  rng.uniform(0.0, 0.6, _TB)))
    sweep = hysteresis_params(
        threshold=rng.uniform(0.4, 0.9, 6), persistence=rng.integers(1, 6, 6),
        min_room_length=rng.integers(1, 40, 6), decay=rng.choice([0.5, 1.0, 2.0], 6),
        release=np.full(6, 0.4),
    )
    ref_state, ref = _run_plain(scores, sweep)
    vstate, vtrig = _run_blocked_vmap(scores, sweep)  # (sets, T): vmap puts sets first
    for state, trig in (_run_blocked(scores, sweep), (vstate, vtrig.T)):
        np.testing.assert_array_equal(np.asarray(trig), np.asarray(ref))
        for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(ref_state)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_blocked_run_needs_the_fixed_point_when_the_guess_is_wrong():
    # The detector never triggers (cue below threshold): block starts are never
    # forgotten, and the confidence leaks from a non-zero initial state; the result
    # must still equal the plain scan, including the exact room length.
    scores = jnp.full((_TB,), 0.45)
    params = _params(persistence=5, min_room_length=500, decay=0.5)
    start = initial_hysteresis_state(params)
    start = type(start)(confidence=jnp.asarray(4.0), armed=jnp.asarray(True), room_length=jnp.asarray(7, jnp.int32))
    ref_state, ref = run_hysteresis(scores, params, start, block=0)
    state, trig = run_hysteresis(scores, params, start, block=16)
    np.testing.assert_array_equal(np.asarray(trig), np.asarray(ref))
    assert int(state.room_length) == 7 + _TB == int(ref_state.room_length)
    assert float(state.confidence) == float(ref_state.confidence)
