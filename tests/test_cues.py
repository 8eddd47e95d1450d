"""Cue scoring: cosine similarity of frame features against transition/interior prompts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lexisg_jax.rooms.cues import (
    DEFAULT_INTERIOR_PROMPTS,
    DEFAULT_TRANSITION_PROMPTS,
    cue_scores,
    encode_cue_prompts,
    make_cue_prompts,
)
from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import CueEncoder

D = 16


class _HashEncoder:
    """Fake CueEncoder: each prompt maps to a fixed random direction."""

    def __init__(self):
        self.table = {}
        self.rng = np.random.default_rng(0)

    def encode_text(self, prompts):
        out = []
        for p in prompts:
            if p not in self.table:
                self.table[p] = self.rng.normal(size=D)
            out.append(self.table[p] * 3.0)  # not unit norm on purpose
        return jnp.asarray(np.stack(out))

    def encode_images(self, images):
        raise NotImplementedError


def _prompts():
    basis = np.eye(D)
    return make_cue_prompts(basis[:2], basis[2:5], ["doorway", "corridor"], ["office", "kitchen", "room"])


def test_labels_scores_and_margins_follow_the_nearest_prompt():
    prompts = _prompts()
    rng = np.random.default_rng(1)
    noise = 0.05 * rng.normal(size=(6, D))
    targets = [0, 1, 2, 3, 4, 0]
    feats = np.eye(D)[targets] * rng.uniform(0.5, 4.0, size=(6, 1)) + noise
    out = cue_scores(jnp.asarray(feats), prompts)
    np.testing.assert_array_equal(out.label, targets)
    np.testing.assert_array_equal(out.is_transition, [t < 2 for t in targets])
    assert np.all((np.asarray(out.score) > 0.5) == np.asarray(out.is_transition))
    assert np.all((np.asarray(out.margin) > 0) == np.asarray(out.is_transition))
    # Cosine similarity is scale invariant and bounded.
    f = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    np.testing.assert_allclose(out.similarity, f @ np.asarray(prompts.embeddings).T, atol=1e-12)
    # Softmax mass, computed independently.
    logits = np.asarray(out.similarity) / 0.01
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    np.testing.assert_allclose(out.score, p[:, :2].sum(1), rtol=1e-10)


def test_jit_and_vmap_agree_with_eager():
    prompts = _prompts()
    feats = jnp.asarray(np.random.default_rng(2).normal(size=(3, 5, D)))
    eager = [cue_scores(f, prompts).score for f in feats]
    batched = jax.jit(jax.vmap(lambda f: cue_scores(f, prompts).score))(feats)
    np.testing.assert_allclose(batched, np.stack(eager), rtol=1e-12)


def test_encode_cue_prompts_uses_the_encoder_protocol():
    enc = _HashEncoder()
    assert isinstance(enc, CueEncoder)
    prompts = encode_cue_prompts(enc)
    assert prompts.names == DEFAULT_TRANSITION_PROMPTS + DEFAULT_INTERIOR_PROMPTS
    np.testing.assert_allclose(jnp.linalg.norm(prompts.embeddings, axis=1), 1.0, rtol=1e-12)
    # A frame looking exactly like "stairs" is labelled stairs.
    stairs = enc.table["stairs"][None]
    out = cue_scores(jnp.asarray(stairs), prompts)
    assert prompts.names[int(out.label[0])] == "stairs" and bool(out.is_transition[0])


def test_float32_features_work():
    out = cue_scores(jnp.eye(D, dtype=jnp.float32)[:3], _prompts())
    assert out.score.dtype == jnp.float32
    np.testing.assert_array_equal(out.label, [0, 1, 2])


@pytest.mark.parametrize(
    "feats, match",
    [
        (np.ones((3, D + 1)), r"features: feature dimension 17 does not match 16"),
        (np.ones((0, D)), r"features: empty"),
        (np.ones((3, D)).astype(float) * np.array([[1], [np.nan], [1]]), r"features\[1, 0\]: not finite"),
        (np.zeros((2, D)), r"features\[0\]: all-zero"),
        (np.ones(D), r"features: shape \(16,\)"),
    ],
)
def test_bad_features_raise(feats, match):
    with pytest.raises(LexisgError, match=match):
        cue_scores(feats, _prompts())


def test_bad_prompts_raise():
    with pytest.raises(LexisgError, match=r"interior_embeddings: feature dimension"):
        make_cue_prompts(np.eye(4)[:2], np.eye(5)[:2])
    with pytest.raises(LexisgError, match="no transition prompt"):
        encode_cue_prompts(_HashEncoder(), transition=[])
    with pytest.raises(LexisgError, match="temperature"):
        cue_scores(np.eye(D)[:2], _prompts(), temperature=0.0)
