"""Room-transition hysteresis: the paper's running confidence (III.C).

One step function, :func:`hysteresis_step`, is used two ways:

* :func:`run_hysteresis` -- ``lax.scan`` over a whole score sequence; vmappable over
  sequences and over parameter sets (sweeps);
* frame by frame in the streaming mapper, calling :func:`hysteresis_step` (or its
  jitted form :data:`hysteresis_step_jit`) on each new score.

Both run the same arithmetic, so they give identical triggers.

The rule
--------
State: a *confidence* counter ``c``, an *armed* flag and the number of frames
``n`` in the current room. For each frame with transition score ``s``:

1. ``armed <- armed or s < release`` (``release <= threshold``; a second, lower
   threshold as in classic two-threshold hysteresis).
2. ``c <- clip(c + 1, 0, P)`` if ``s > threshold`` else ``clip(c - decay, 0, P)``,
   and ``c <- 0`` while not armed: the confidence gains at most one unit per frame
   however high the score (so an isolated spike of any height cannot trigger), and
   leaks ``decay`` per quiet frame; ``P`` is ``persistence``.
3. ``n <- n + 1`` (the frame joins the current room).
4. trigger when ``armed and c >= P and n >= min_room_length``; on a trigger ``c <- 0``,
   ``armed <- False`` and ``n <- 0`` (the next frame starts the new room).

Guarantees (tested with hypothesis):

* a run of fewer than ``P`` above-threshold frames that starts from ``c = 0`` never
  triggers; ``c`` is back to 0 after ``ceil(P / decay)`` quiet frames, so spikes
  shorter than ``P`` separated by that many quiet frames never trigger;
* ``P`` consecutive above-threshold frames that start armed, in a room already at least
  ``min_room_length - P`` frames long, always trigger (at the latest on the ``P``-th
  frame).

``persistence`` is stored as a float so it can be swept with the other parameters;
use integer values.
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error

__all__ = [
    "HysteresisParams",
    "HysteresisState",
    "hysteresis_params",
    "hysteresis_step",
    "hysteresis_step_jit",
    "initial_hysteresis_state",
    "run_hysteresis",
]


@jdc.pytree_dataclass
class HysteresisParams:
    """Parameters; every field may carry leading batch axes (a sweep)."""

    threshold: jax.Array
    """A frame counts as a transition cue when its score is above this."""
    release: jax.Array
    """The detector re-arms after a trigger once a score falls below this."""
    persistence: jax.Array
    """Confidence needed to trigger (frames of sustained cue; integer-valued float)."""
    decay: jax.Array
    """Confidence lost per frame at or below ``threshold`` (> 0)."""
    min_room_length: jax.Array
    """int32: a room must have at least this many frames before it can end."""


@jdc.pytree_dataclass
class HysteresisState:
    """Detector state (leading batch axes allowed)."""

    confidence: jax.Array
    """Running confidence in ``[0, persistence]``."""
    armed: jax.Array
    """bool: may trigger."""
    room_length: jax.Array
    """int32: frames in the current room so far."""


def hysteresis_params(
    threshold: float = 0.5,
    persistence: int = 5,
    min_room_length: int = 20,
    decay: float = 1.0,
    release: float | None = None,
    dtype: object = None,
) -> HysteresisParams:
    """Validated parameters (defaults suit the softmax score of :mod:`lexisg_jax.rooms.cues`).

    ``release`` defaults to ``threshold``. Arguments may be arrays of one common shape
    (a parameter sweep).
    """
    release = threshold if release is None else release
    dtype = jnp.zeros(0).dtype if dtype is None else dtype
    thr = onp.asarray(threshold, dtype=float)
    rel = onp.asarray(release, dtype=float)
    per = onp.asarray(persistence, dtype=float)
    dec = onp.asarray(decay, dtype=float)
    mrl = onp.asarray(min_room_length)
    for name, arr in (("threshold", thr), ("release", rel), ("persistence", per), ("decay", dec)):
        bad = ~onp.isfinite(arr)
        if bad.any():
            raise field_error(name, _index(bad), "not finite")
    checks = (
        ("persistence", per, (per >= 1) & (per == onp.round(per)), "must be an integer >= 1"),
        ("decay", dec, dec > 0, "must be positive"),
        ("release", rel, rel <= thr, "must not exceed threshold"),
    )
    for name, arr, ok, problem in checks:
        ok = onp.broadcast_to(ok, arr.shape)
        if not ok.all():
            raise field_error(name, _index(~ok), f"{arr[~ok].flat[0]} {problem}")
    if mrl.size and not onp.issubdtype(mrl.dtype, onp.integer):
        raise field_error("min_room_length", None, f"dtype {mrl.dtype}, expected integer")
    if (mrl < 1).any():
        raise field_error("min_room_length", _index(mrl < 1), "must be >= 1")
    try:
        shape = onp.broadcast_shapes(thr.shape, rel.shape, per.shape, dec.shape, mrl.shape)
    except ValueError as err:
        raise field_error("hysteresis_params", None, f"shapes do not broadcast: {err}")
    b = lambda x, dt: jnp.asarray(onp.broadcast_to(x, shape), dt)  # noqa: E731
    return HysteresisParams(
        threshold=b(thr, dtype),
        release=b(rel, dtype),
        persistence=b(per, dtype),
        decay=b(dec, dtype),
        min_room_length=b(mrl, jnp.int32),
    )


def _index(bad: onp.ndarray) -> str | None:
    if bad.ndim == 0:
        return None
    return ", ".join(str(int(v)) for v in onp.argwhere(bad)[0])


def initial_hysteresis_state(params: HysteresisParams) -> HysteresisState:
    """Zero confidence, armed, empty room; batch axes follow ``params``."""
    shape = params.threshold.shape
    return HysteresisState(
        confidence=jnp.zeros(shape, params.threshold.dtype),
        armed=jnp.ones(shape, bool),
        room_length=jnp.zeros(shape, jnp.int32),
    )


def hysteresis_step(
    state: HysteresisState, score: jax.Array, params: HysteresisParams
) -> Tuple[HysteresisState, jax.Array]:
    """Advance by one frame; returns ``(state, trigger)``. Pure, jittable, broadcasting.

    A NaN score counts as "no cue" (it neither raises confidence nor re-arms).
    """
    score = jnp.asarray(score, params.threshold.dtype)
    above = score > params.threshold
    armed = state.armed | (score < params.release)
    conf = jnp.where(above, state.confidence + 1.0, state.confidence - params.decay)
    conf = jnp.where(armed, jnp.clip(conf, 0.0, params.persistence), 0.0)
    length = state.room_length + 1
    trigger = armed & (conf >= params.persistence) & (length >= params.min_room_length)
    new = HysteresisState(
        confidence=jnp.where(trigger, jnp.zeros_like(conf), conf),
        armed=armed & ~trigger,
        room_length=jnp.where(trigger, 0, length).astype(jnp.int32),
    )
    return new, trigger


hysteresis_step_jit = jax.jit(hysteresis_step)
""":func:`hysteresis_step` under ``jax.jit`` (for the streaming mapper)."""


def run_hysteresis(
    scores: jax.Array,
    params: HysteresisParams,
    state: HysteresisState | None = None,
    unroll: int = 1,
    block: int | None = None,
) -> Tuple[HysteresisState, jax.Array]:
    """Run :func:`hysteresis_step` over ``scores`` ``(T,)``; returns ``(final state, triggers)``.

    The triggers are ``(T,)`` bool. Jittable; ``jax.vmap`` over ``scores`` and/or ``params``
    for many sequences or parameter sets.

    Long sequences are run in *blocks* (``block`` frames each; ``None`` picks 1024 when
    ``T >= 16384``, else one plain ``lax.scan``; ``0`` forces the plain scan). All blocks
    are stepped at once from guessed start states, then each block is re-run from its
    predecessor's end state until no start state changes. At that fixed point every
    block started from the exact state the sequential recursion reaches there, so the
    result is *identical* to the plain scan (same arithmetic, frame by frame), not an
    approximation. It terminates: after pass ``k`` the first ``k`` blocks are exact. It is
    fast because the detector forgets: a trigger resets it to one fixed state, so a
    wrong guess stops mattering at the next trigger, and two or three passes usually
    suffice. ``unroll`` is the scan unrolling factor (speed only; on XLA:CPU 1 is
    fastest).
    """
    scores = jnp.asarray(scores)
    if state is None:
        state = initial_hysteresis_state(params)

    def body(carry: HysteresisState, s: jax.Array) -> Tuple[HysteresisState, jax.Array]:
        return hysteresis_step(carry, s, params)

    n = scores.shape[0]
    if block is None:
        block = 1024 if n >= 16 * 1024 else 0
    if block <= 0 or n < 2 * block:
        return jax.lax.scan(body, state, scores, unroll=unroll)

    n_blocks = n // block
    warm = block // 4
    head = scores[: n_blocks * block].reshape(n_blocks, block)
    # broadcast the start state to a common shape (params may carry sweep axes)
    proto, _ = hysteresis_step(state, scores[0], params)
    state = jax.tree_util.tree_map(lambda s, p: jnp.broadcast_to(s, p.shape).astype(p.dtype), state, proto)
    tmap = jax.tree_util.tree_map

    def scan_from(st, seg):
        return jax.lax.scan(body, st, seg, unroll=unroll)

    def run_blocks(starts: HysteresisState, segs: jax.Array):
        # blocks side by side, time-major (contiguous slices per step)
        extra = starts.confidence.ndim - 1
        def blk_body(carry, col):
            return hysteresis_step(carry, col.reshape(col.shape + (1,) * extra), params)
        ends, trig = jax.lax.scan(blk_body, starts, segs.T, unroll=unroll)
        return ends, jnp.moveaxis(trig, 0, 1)

    def shift(first: HysteresisState, ends: HysteresisState) -> HysteresisState:
        return tmap(lambda f, e: jnp.concatenate([f[None], e[:-1]], 0), first, ends)

    def differ(a: HysteresisState, b: HysteresisState) -> jax.Array:
        # The dynamics see the room length only through `length >= min_room_length`,
        # so states that agree in confidence, armed and min(length, min_room_length)
        # produce identical triggers from then on; the exact final length is
        # recovered from the triggers below.
        cap = params.min_room_length
        return (
            jnp.any(a.confidence != b.confidence)
            | jnp.any(a.armed != b.armed)
            | jnp.any(jnp.minimum(a.room_length, cap) != jnp.minimum(b.room_length, cap))
        )

    # Pass 1. Block 0 from the exact state; block b >= 1 from a guess (the initial
    # state) that first runs over the `warm` frames before the block, so that it has
    # usually forgotten the guess by the time the block starts.
    end0, trig0 = scan_from(state, head[0])
    warm_idx = (jnp.arange(1, n_blocks) * block)[:, None] + jnp.arange(-warm, 0)[None, :]
    guess = tmap(lambda s: jnp.broadcast_to(s, (n_blocks - 1,) + s.shape), state)
    starts_rest, _ = run_blocks(guess, scores[warm_idx])
    ends_rest, trig_rest = run_blocks(starts_rest, head[1:])
    starts = tmap(lambda f, r: jnp.concatenate([f[None], r], 0), state, starts_rest)
    ends = tmap(lambda f, r: jnp.concatenate([f[None], r], 0), end0, ends_rest)
    trig = jnp.concatenate([trig0[None], trig_rest], 0)

    # Exact check: block b's start must equal block b-1's end. By induction from
    # block 0 (exact), agreement everywhere means every block is exact. Otherwise
    # iterate to the fixed point (rarely needed).
    def cond(carry):
        return carry[3]

    def step(carry):
        starts, ends, _, _ = carry
        new_starts = shift(state, ends)
        new_ends, new_trig = run_blocks(new_starts, head)
        return new_starts, new_ends, new_trig, differ(new_starts, starts)

    carry = (starts, ends, trig, differ(shift(state, ends), starts))
    _, ends, trig, _ = jax.lax.while_loop(cond, step, carry)
    last = tmap(lambda e: e[-1], ends)
    triggers = trig.reshape((n_blocks * block,) + trig.shape[2:])
    if n_blocks * block < n:
        last, tail = jax.lax.scan(body, last, scores[n_blocks * block:], unroll=unroll)
        triggers = jnp.concatenate([triggers, tail], 0)
    # exact room length: frames since the last trigger (or since the start)
    t = jnp.arange(n).reshape((n,) + (1,) * (triggers.ndim - 1))
    last_trigger = jnp.max(jnp.where(triggers, t, -1), axis=0)
    length = jnp.where(last_trigger >= 0, n - 1 - last_trigger, state.room_length + n)
    return jdc.replace(last, room_length=length.astype(jnp.int32)), triggers
