"""``lexisg_jax.alignment.umeyama``: exact recovery, masks/weights, reflections,
parity with evo's ``umeyama_alignment``, float32 and gradients.

Tolerances as in ``test_sim3``: relative to ``max(1, max|entry|)``; 1e-10 in
float64, 1e-5 in float32.
"""

from __future__ import annotations

import hypothesis
import hypothesis.strategies as st
import jax
import numpy as onp
import pytest
from jax import numpy as jnp
from test_sim3 import assert_close, sample_sim3

from lexisg_jax.alignment import umeyama
from lexisg_jax.errors import LexisgError
from lexisg_jax.sim3 import Sim3

evo_geometry = pytest.importorskip("evo.core.geometry")

F64 = onp.float64
cases = hypothesis.settings(deadline=None, max_examples=6, derandomize=True)


def _per_point(t: Sim3) -> Sim3:
    """Insert a point axis before the parameters so ``t`` broadcasts over N points."""
    return Sim3(wxyz_xyz_logs=t.parameters()[..., None, :])


def _umeyama_numpy(src, dst, w):
    """Weighted Umeyama (1991) on one problem, numpy, as a 4x4 ``[[s R, t], [0, 1]]``."""
    wn = w / w.sum()
    mx, my = wn @ src, wn @ dst
    xc, yc = src - mx, dst - my
    cov = (yc * wn[:, None]).T @ xc
    u, d, vt = onp.linalg.svd(cov)
    flip = onp.diag([1.0, 1.0, onp.sign(onp.linalg.det(u) * onp.linalg.det(vt))])
    rot = u @ flip @ vt
    scale = onp.trace(onp.diag(d) @ flip) / onp.sum(wn * onp.sum(xc**2, axis=1))
    out = onp.eye(4)
    out[:3, :3], out[:3, 3] = scale * rot, my - scale * rot @ mx
    return out


def _points(rng, shape, n):
    # Anisotropic clouds so the singular values of the covariance are distinct.
    return rng.normal(size=(*shape, n, 3)) * onp.array([3.0, 1.5, 0.7])


@cases
@hypothesis.given(
    seed=st.integers(0, 2**31),
    batch_axes=st.sampled_from([(), (1,), (3, 1, 2)]),
    mode=st.sampled_from(["uniform", "wide_scale", "near_pi", "near_identity"]),
)
def test_exact_recovery_sim3_and_se3(seed, batch_axes, mode) -> None:
    rng = onp.random.default_rng(seed)
    truth = sample_sim3(seed, batch_axes, mode, F64)
    src = jnp.asarray(_points(rng, batch_axes, 20))
    dst = _per_point(truth) @ src
    est = umeyama(src, dst)
    assert est.get_batch_axes() == batch_axes
    assert_close(est.as_matrix(), truth.as_matrix(), F64)
    # SE(3): a rigid truth (unit scale) is recovered with with_scale=False ...
    rigid = Sim3.from_rotation_translation_log_scale(
        truth.rotation(), truth.translation(), jnp.zeros(batch_axes)
    )
    est_se3 = umeyama(src, _per_point(rigid) @ src, with_scale=False)
    assert_close(est_se3.as_matrix(), rigid.as_matrix(), F64)
    assert_close(est_se3.scale(), onp.ones(batch_axes), F64)
    # ... and with_scale=False keeps the scale at one even when dst is scaled.
    assert_close(umeyama(src, dst, with_scale=False).scale(), onp.ones(batch_axes), F64)


@cases
@hypothesis.given(seed=st.integers(0, 2**31), garbage=st.sampled_from([1e200, onp.inf, onp.nan]))
def test_masked_points_do_not_matter(seed, garbage) -> None:
    rng = onp.random.default_rng(seed)
    batch, n = (3,), 16
    truth = sample_sim3(seed, batch, "wide_scale", F64)
    src = _points(rng, batch, n)
    dst = onp.asarray(_per_point(truth) @ jnp.asarray(src)) + 1e-2 * rng.normal(size=(*batch, n, 3))
    weights = rng.uniform(0.5, 2.0, size=(*batch, n))
    mask = rng.uniform(size=(*batch, n)) < 0.3
    mask[:, :4] = False  # keep at least 4 real points per problem
    weights[mask] = 0.0
    src_bad, dst_bad = src.copy(), dst.copy()
    src_bad[mask] = garbage
    dst_bad[mask] = -garbage
    with_garbage = umeyama(jnp.asarray(src_bad), jnp.asarray(dst_bad), jnp.asarray(weights))
    assert onp.all(onp.isfinite(onp.asarray(with_garbage.parameters())))
    # Reference: the weighted problem solved (numpy) on the kept points only.
    est = umeyama(jnp.asarray(src_bad[0]), jnp.asarray(dst_bad[0]), jnp.asarray(weights[0]))
    for b in range(batch[0]):
        keep = ~mask[b]
        ref = _umeyama_numpy(src[b, keep], dst[b, keep], weights[b, keep])
        assert_close(with_garbage.as_matrix()[b], ref, F64)
    assert_close(est.as_matrix(), with_garbage.as_matrix()[0], F64)  # unbatched call
    # Gradients do not see the garbage either.
    _, grads = _value_and_grads(jnp.asarray(src_bad), jnp.asarray(dst_bad), jnp.asarray(weights))
    g = onp.asarray(grads[1])
    assert onp.all(onp.isfinite(g)) and onp.all(g[mask] == 0.0)
    assert onp.abs(g[~mask]).max() > 1e-6  # the kept points do matter


def _loss(src, dst, w):
    return jnp.sum(umeyama(src, dst, w).log() ** 2)


# One compiled function per dtype; both tests below use batch (3,) of 16 points.
_value_and_grads = jax.jit(jax.value_and_grad(_loss, argnums=(0, 1, 2)))


def test_weights_are_weights() -> None:
    """Integer weights equal repeating points that many times."""
    rng = onp.random.default_rng(3)
    src = _points(rng, (), 10)
    dst = src @ onp.diag([1.1, 0.9, 1.0]) + rng.normal(size=(10, 3))  # not a Sim3
    w = rng.integers(1, 4, size=10)
    est = umeyama(jnp.asarray(src), jnp.asarray(dst), jnp.asarray(w, dtype=F64))
    rep = umeyama(jnp.asarray(onp.repeat(src, w, axis=0)), jnp.asarray(onp.repeat(dst, w, axis=0)))
    assert_close(est.as_matrix(), rep.as_matrix(), F64)
    unweighted = umeyama(jnp.asarray(src), jnp.asarray(dst))
    assert onp.abs(onp.asarray(unweighted.as_matrix() - est.as_matrix())).max() > 1e-3


@cases
@hypothesis.given(
    seed=st.integers(0, 2**31),
    with_scale=st.booleans(),
    reflect=st.booleans(),
    noise=st.sampled_from([0.0, 0.1, 2.0]),
)
def test_matches_evo(seed, with_scale, reflect, noise) -> None:
    """Same (R, t, s) as evo.core.geometry.umeyama_alignment, reflections included."""
    rng = onp.random.default_rng(seed)
    n = int(rng.integers(4, 40))
    truth = sample_sim3(seed, (), "wide_scale", F64)
    src = _points(rng, (), n)
    dst = onp.asarray(truth @ jnp.asarray(src)) + noise * rng.normal(size=(n, 3))
    if reflect:  # dst mirrored: the best proper rotation, not a reflection
        dst = dst * onp.array([1.0, 1.0, -1.0])
    est = umeyama(jnp.asarray(src), jnp.asarray(dst), with_scale=with_scale)
    r, t, c = evo_geometry.umeyama_alignment(src.T, dst.T, with_scale=with_scale)
    rot = onp.asarray(est.rotation().as_matrix())
    assert_close(onp.linalg.det(rot), 1.0, F64)
    assert_close(rot, r, F64)
    assert_close(est.translation(), t, F64)
    assert_close(est.scale(), c, F64)


def test_reflection_case_is_a_rotation() -> None:
    """A mirror image has det(U) det(V) = -1: the result is still in SO(3) and
    beats the unflipped SVD solution's rotation part."""
    rng = onp.random.default_rng(0)
    src = _points(rng, (), 30)
    dst = src * onp.array([-1.0, 1.0, 1.0])
    est = umeyama(jnp.asarray(src), jnp.asarray(dst))
    rot = onp.asarray(est.rotation().as_matrix())
    onp.testing.assert_allclose(rot @ rot.T, onp.eye(3), atol=1e-12)
    onp.testing.assert_allclose(onp.linalg.det(rot), 1.0, atol=1e-12)
    cov = (dst - dst.mean(0)).T @ (src - src.mean(0))
    u, _, vt = onp.linalg.svd(cov)
    assert onp.linalg.det(u @ vt) < 0  # the unguarded solution would reflect
    assert onp.all(onp.isfinite(onp.asarray(est.parameters())))


def test_float32_and_gradients() -> None:
    rng = onp.random.default_rng(1)
    batch, n = (3,), 16
    truth = sample_sim3(1, batch, "uniform", F64)
    src = _points(rng, batch, n)
    dst = onp.asarray(_per_point(truth) @ jnp.asarray(src))
    est32 = umeyama(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32))
    assert est32.parameters().dtype == jnp.float32
    assert_close(est32.as_matrix(), truth.as_matrix(), onp.float32)
    noisy = dst + 0.05 * rng.normal(size=dst.shape)
    w = rng.uniform(0.5, 2.0, size=(*batch, n))
    grads = {}
    for dtype in (F64, onp.float32):
        args = tuple(jnp.asarray(v, dtype) for v in (src, noisy, w))
        value, grads[dtype] = _value_and_grads(*args)
        assert value.dtype == dtype
        for g in grads[dtype]:
            assert g.dtype == dtype and onp.all(onp.isfinite(onp.asarray(g)))
    # float32 gradients agree with float64 ones.
    for g32, g64 in zip(grads[onp.float32], grads[F64]):
        assert_close(g32, g64, onp.float32, factor=10.0)
    # Reverse mode agrees with central differences (float64) on src, dst and w.
    h = 1e-6
    for k, base in enumerate((src, noisy, w)):
        direction = rng.normal(size=base.shape)
        vals = []
        for sign in (1.0, -1.0):
            args = [jnp.asarray(v) for v in (src, noisy, w)]
            args[k] = jnp.asarray(base + sign * h * direction)
            vals.append(float(_value_and_grads(*args)[0]))
        fd = (vals[0] - vals[1]) / (2 * h)
        ad = float(onp.sum(onp.asarray(grads[F64][k]) * direction))
        assert abs(fd - ad) <= 1e-6 * max(1.0, abs(fd)), (k, fd, ad)
        assert abs(ad) > 1e-6  # a real derivative, not zero
    # Noise-free (exact) data: gradients finite too.
    _, exact = _value_and_grads(*(jnp.asarray(v) for v in (src, dst, w)))
    assert all(onp.all(onp.isfinite(onp.asarray(g))) for g in exact)


@pytest.mark.parametrize(
    "src_shape, dst_shape, w_shape, field",
    [
        ((5, 2), (5, 3), None, "src"),
        ((3,), (3,), None, "src"),
        ((5, 3), (5, 4), None, "dst"),
        ((5, 3), (6, 3), None, "dst"),
        ((2, 5, 3), (2, 5, 3), (2, 4), "weights"),
        ((5, 3), (5, 3), (), "weights"),
    ],
)
def test_bad_shapes_raise(src_shape, dst_shape, w_shape, field) -> None:
    """Wrong shapes raise LexisgError naming the field (before any compile)."""
    w = None if w_shape is None else jnp.ones(w_shape)
    with pytest.raises(LexisgError, match=rf"^{field}: ") as info:
        umeyama(jnp.ones(src_shape), jnp.ones(dst_shape), w)
    assert "shape" in str(info.value) or "points" in str(info.value)
