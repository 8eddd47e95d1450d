"""Text-cue scoring of frames for room-transition detection (paper III.C).

Each frame's image feature ``f_t`` (from a :class:`~lexisg_jax.protocols.CueEncoder`)
is compared by cosine similarity with the text embeddings of *transition* prompts
(``"doorway"``, ``"corridor"``, ``"hallway"``, ``"stairs"`` by default) and *interior*
prompts (``"room"``, ``"office"``, ... by default). This gives a per-frame label (the
most similar prompt) and a transition score.

Transition score
----------------
The score is the probability mass of the transition prompts under a softmax over all
prompts at temperature ``tau`` (CLIP-style, default ``tau = 0.01``, i.e. logit scale
100)::

    p_t = sum_{k in transition} exp(c_k / tau) / sum_{k in all} exp(c_k / tau)

with ``c_k`` the cosine similarity to prompt ``k``. It lies in ``[0, 1]``, is above 0.5
exactly when transition prompts dominate, and does not depend on the (narrow,
model-specific) absolute range of cosine similarities. The margin
``max_transition c - max_interior c`` is returned too. Both feed
:mod:`lexisg_jax.rooms.hysteresis`, which decides when a sustained cue is a transition.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..protocols import CueEncoder

__all__ = [
    "DEFAULT_INTERIOR_PROMPTS",
    "DEFAULT_TEMPERATURE",
    "DEFAULT_TRANSITION_PROMPTS",
    "CuePrompts",
    "CueScores",
    "check_features",
    "cue_scores",
    "encode_cue_prompts",
    "make_cue_prompts",
    "normalize_features",
]

DEFAULT_TRANSITION_PROMPTS: Tuple[str, ...] = ("doorway", "corridor", "hallway", "stairs")
"""Transition cues named in the paper (III.C) plus the two the issue adds."""

DEFAULT_INTERIOR_PROMPTS: Tuple[str, ...] = (
    "room",
    "office",
    "kitchen",
    "bedroom",
    "living room",
    "bathroom",
    "meeting room",
)
"""Room-interior prompts (not listed in the paper; a generic indoor set)."""

DEFAULT_TEMPERATURE = 0.01
"""Softmax temperature on cosine similarities (CLIP's logit scale 100)."""

_NORM_EPS = 1e-12


def check_features(features: object, field: str, dim: int | None = None) -> onp.ndarray:
    """Validate a feature matrix ``(N, D)`` outside jit; returns it as numpy.

    Refuses: not 2-D, ``N == 0`` (empty), ``D`` different from ``dim``, non-floating
    dtype, non-finite entries and all-zero rows (no direction for a cosine).
    """
    arr = onp.asarray(features)
    if arr.ndim != 2:
        raise field_error(field, None, f"shape {arr.shape}, expected (N, D)")
    if arr.shape[0] == 0:
        raise field_error(field, None, "empty (N = 0 feature rows)")
    if dim is not None and arr.shape[1] != dim:
        raise field_error(
            field, None, f"feature dimension {arr.shape[1]} does not match {dim}"
        )
    if not onp.issubdtype(arr.dtype, onp.floating):
        raise field_error(field, None, f"dtype {arr.dtype}, expected floating point")
    bad = ~onp.isfinite(arr)
    if bad.any():
        r, c = (int(v) for v in onp.argwhere(bad)[0])
        raise field_error(field, f"{r}, {c}", "not finite")
    zero = ~(onp.abs(arr).max(axis=1) > 0)
    if zero.any():
        raise field_error(field, int(onp.argmax(zero)), "all-zero feature (no direction)")
    return arr


def normalize_features(features: jax.Array) -> jax.Array:
    """Rows scaled to unit norm (a zero row stays zero, never NaN); jittable."""
    norm = jnp.linalg.norm(features, axis=-1, keepdims=True)
    return features / jnp.maximum(norm, _NORM_EPS)


@jdc.pytree_dataclass
class CuePrompts:
    """Unit-norm text embeddings of the transition and interior prompts."""

    embeddings: jax.Array
    """``(P, D)`` unit-norm; rows ``0..T-1`` are transition prompts, the rest interior."""
    is_transition: jax.Array
    """``(P,)`` bool."""
    names: jdc.Static[Tuple[str, ...]] = ()
    """The ``P`` prompt strings (static)."""

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[-1])


def make_cue_prompts(
    transition_embeddings: object,
    interior_embeddings: object,
    transition_names: Sequence[str] | None = None,
    interior_names: Sequence[str] | None = None,
) -> CuePrompts:
    """Build :class:`CuePrompts` from precomputed text embeddings (validated)."""
    t = check_features(transition_embeddings, "transition_embeddings")
    i = check_features(interior_embeddings, "interior_embeddings", dim=t.shape[1])
    t_names = tuple(transition_names) if transition_names is not None else tuple(
        f"transition_{k}" for k in range(t.shape[0])
    )
    i_names = tuple(interior_names) if interior_names is not None else tuple(
        f"interior_{k}" for k in range(i.shape[0])
    )
    if len(t_names) != t.shape[0]:
        raise field_error(
            "transition_names", None, f"{len(t_names)} names for {t.shape[0]} embeddings"
        )
    if len(i_names) != i.shape[0]:
        raise field_error(
            "interior_names", None, f"{len(i_names)} names for {i.shape[0]} embeddings"
        )
    emb = normalize_features(jnp.asarray(onp.concatenate([t, i], axis=0)))
    mask = jnp.asarray(onp.arange(emb.shape[0]) < t.shape[0])
    return CuePrompts(embeddings=emb, is_transition=mask, names=t_names + i_names)


def encode_cue_prompts(
    encoder: CueEncoder,
    transition: Sequence[str] = DEFAULT_TRANSITION_PROMPTS,
    interior: Sequence[str] = DEFAULT_INTERIOR_PROMPTS,
) -> CuePrompts:
    """Embed the prompts with ``encoder.encode_text`` (one call) and build the prompts."""
    transition, interior = list(transition), list(interior)
    if not transition:
        raise field_error("transition", None, "no transition prompt")
    if not interior:
        raise field_error("interior", None, "no interior prompt")
    emb = check_features(encoder.encode_text(transition + interior), "encode_text()")
    if emb.shape[0] != len(transition) + len(interior):
        raise field_error(
            "encode_text()",
            None,
            f"{emb.shape[0]} embeddings for {len(transition) + len(interior)} prompts",
        )
    return make_cue_prompts(
        emb[: len(transition)], emb[len(transition) :], transition, interior
    )


@jdc.pytree_dataclass
class CueScores:
    """Per-frame cue results for ``F`` frames and ``P`` prompts."""

    similarity: jax.Array
    """``(F, P)`` cosine similarity to each prompt."""
    label: jax.Array
    """``(F,)`` int32 index of the most similar prompt (into ``CuePrompts.names``)."""
    is_transition: jax.Array
    """``(F,)`` bool, the label is a transition prompt."""
    score: jax.Array
    """``(F,)`` transition probability in ``[0, 1]`` (see module docstring)."""
    margin: jax.Array
    """``(F,)`` max transition similarity minus max interior similarity."""


def cue_scores(
    features: jax.Array,
    prompts: CuePrompts,
    temperature: float | jax.Array = DEFAULT_TEMPERATURE,
) -> CueScores:
    """Score frames against the cue prompts; jittable and vmappable.

    Parameters
    ----------
    features
        ``(F, D)`` image features (any norm; rows are normalised here).
    prompts
        From :func:`make_cue_prompts` / :func:`encode_cue_prompts`.
    temperature
        Softmax temperature on cosine similarities (> 0).

    Eagerly (outside jit) the features are validated with :func:`check_features`
    against the prompt dimension, and the temperature must be positive.
    """
    if not isinstance(features, jax.core.Tracer):
        check_features(features, "features", dim=prompts.dim)
        if not isinstance(temperature, jax.core.Tracer) and not float(temperature) > 0:
            raise field_error("temperature", None, f"{temperature} is not positive")
    f = normalize_features(jnp.asarray(features))
    emb = prompts.embeddings.astype(f.dtype)
    sim = f @ emb.T
    mask = prompts.is_transition
    logits = sim / temperature
    log_all = jax.nn.logsumexp(logits, axis=-1)
    log_tr = jax.nn.logsumexp(jnp.where(mask, logits, -jnp.inf), axis=-1)
    score = jnp.exp(log_tr - log_all)
    neg = jnp.asarray(-jnp.inf, sim.dtype)
    margin = jnp.max(jnp.where(mask, sim, neg), -1) - jnp.max(jnp.where(mask, neg, sim), -1)
    label = jnp.argmax(sim, axis=-1).astype(jnp.int32)
    return CueScores(
        similarity=sim,
        label=label,
        is_transition=mask[label],
        score=score,
        margin=margin,
    )
