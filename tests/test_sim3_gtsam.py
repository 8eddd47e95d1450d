"""Parity of ``Sim3`` with GTSAM's ``Similarity3`` (the trusted reference), float64.

Conversion: GTSAM stores ``[[R, t_g], [0, 1/s]]`` and acts as ``s (R p + t_g)``;
dividing its matrix by the ``[3, 3]`` entry gives ours, ``[[s R, s t_g], [0, 1]]``,
so ``t = s t_g``. With that conversion the tangents coincide up to order: GTSAM's
``[w, u, lambda]`` is ours ``(u, w, lambda)`` = ``(rho, omega, sigma)``.
Everything below is checked to 1e-10 relative to ``max(1, max|entry|)``.
"""

from __future__ import annotations

import hypothesis
import hypothesis.strategies as st
import numpy as onp
import pytest
from jax import numpy as jnp
from test_sim3 import ELEMENT_MODES, TANGENT_MODES, assert_close, sample_sim3, sample_tangent

from lexisg_jax.sim3 import Sim3

gtsam = pytest.importorskip("gtsam")

N = 6
F64 = onp.float64
# Our tangent (rho, omega, sigma) from GTSAM's (w, u, lambda), and back.
FROM_GTSAM = onp.r_[3:6, 0:3, 6]
TO_GTSAM = onp.r_[3:6, 0:3, 6]  # the permutation is its own inverse


def to_gtsam(t: Sim3):
    m = onp.asarray(t.as_matrix())
    s = float(onp.exp(onp.asarray(t.log_scale())))
    rot = gtsam.Rot3(onp.asarray(t.rotation().as_matrix()))
    return gtsam.Similarity3(rot, m[:3, 3] / s, s)


def gtsam_matrix(g) -> onp.ndarray:
    """GTSAM's matrix divided by its [3, 3] entry: our convention."""
    m = onp.asarray(g.matrix())
    return m / m[3, 3]


def from_gtsam(g) -> Sim3:
    return Sim3.from_matrix(jnp.asarray(gtsam_matrix(g)))


def _elements(seed, mode):
    a = sample_sim3(seed, (N,), mode, F64)
    b = sample_sim3(seed + 1, (N,), "wide_scale", F64)
    return a, b


def _one(t: Sim3, i: int) -> Sim3:
    return Sim3(wxyz_xyz_logs=t.parameters()[i])


cases = hypothesis.settings(deadline=None, max_examples=8, derandomize=True)


def test_conversion_convention() -> None:
    """GTSAM's Similarity3(R, t_g, s) is ours with translation s t_g; same action."""
    rot = gtsam.Rot3.RzRyRx(0.1, -0.2, 0.3)
    g = gtsam.Similarity3(rot, onp.array([1.0, 2.0, 3.0]), 2.0)
    m = onp.asarray(g.matrix())
    onp.testing.assert_allclose(m[3, 3], 0.5)
    ours = from_gtsam(g)
    onp.testing.assert_allclose(ours.scale(), 2.0, rtol=1e-14)
    onp.testing.assert_allclose(ours.translation(), [2.0, 4.0, 6.0], rtol=1e-14)
    p = onp.array([0.3, -0.4, 0.5])
    onp.testing.assert_allclose(ours @ jnp.asarray(p), g.transformFrom(p), rtol=1e-14)


@cases
@hypothesis.given(seed=st.integers(0, 2**31), mode=st.sampled_from(ELEMENT_MODES))
def test_compose_inverse_between_apply(seed, mode) -> None:
    a, b = _elements(seed, mode)
    ab, a_inv, a_b = a @ b, a.inverse(), a.inverse() @ b
    p = onp.random.default_rng(seed).normal(size=3) * 3.0
    for i in range(N):
        ga, gb = to_gtsam(_one(a, i)), to_gtsam(_one(b, i))
        assert_close(gtsam_matrix(ga), _one(a, i).as_matrix(), F64)
        assert_close(_one(ab, i).as_matrix(), gtsam_matrix(ga.compose(gb)), F64)
        assert_close(_one(a_inv, i).as_matrix(), gtsam_matrix(ga.inverse()), F64)
        assert_close(_one(a_b, i).as_matrix(), gtsam_matrix(ga.between(gb)), F64)
        assert_close(_one(a, i) @ jnp.asarray(p), ga.transformFrom(p), F64)


@cases
@hypothesis.given(seed=st.integers(0, 2**31), mode=st.sampled_from(ELEMENT_MODES))
def test_logmap_and_adjoint(seed, mode) -> None:
    a, _ = _elements(seed, mode)
    logs, ads = onp.asarray(a.log()), onp.asarray(a.adjoint())
    for i in range(N):
        g = to_gtsam(_one(a, i))
        assert_close(logs[i], onp.asarray(gtsam.Similarity3.Logmap(g))[FROM_GTSAM], F64)
        ad_g = onp.asarray(g.AdjointMap())
        assert_close(ads[i], ad_g[onp.ix_(FROM_GTSAM, FROM_GTSAM)], F64)


@cases
@hypothesis.given(seed=st.integers(0, 2**31), mode=st.sampled_from(TANGENT_MODES))
def test_expmap(seed, mode) -> None:
    x = sample_tangent(seed, (N,), mode, F64)
    mats = onp.asarray(Sim3.exp(x).as_matrix())
    for i in range(N):
        g = gtsam.Similarity3.Expmap(onp.asarray(x[i])[TO_GTSAM])
        assert_close(mats[i], gtsam_matrix(g), F64)


@cases
@hypothesis.given(
    seed=st.integers(0, 2**31),
    mode=st.sampled_from(ELEMENT_MODES),
    sigma=st.sampled_from([1.0, 0.3]),
)
def test_between_factor_error(seed, mode, sigma) -> None:
    """Our residual ``Log(Z^-1 T_i^-1 T_j)`` is GTSAM's BetweenFactorSimilarity3
    ``unwhitenedError`` (reordered); ``error`` is ``0.5 |r / sigma|^2``."""
    ti, tj = _elements(seed, mode)
    # Measurements near the truth, and far from it.
    z = (ti.inverse() @ tj) @ Sim3.exp(sample_tangent(seed + 5, (N,), "randn", F64) * 0.3)
    r = onp.asarray((z.inverse() @ ti.inverse() @ tj).log())
    noise = gtsam.noiseModel.Isotropic.Sigma(7, sigma)
    for i in range(N):
        factor = gtsam.BetweenFactorSimilarity3(1, 2, to_gtsam(_one(z, i)), noise)
        values = gtsam.Values()
        values.insert(1, to_gtsam(_one(ti, i)))
        values.insert(2, to_gtsam(_one(tj, i)))
        err = onp.asarray(factor.unwhitenedError(values))[FROM_GTSAM]
        assert_close(r[i], err, F64)
        cost = 0.5 * float(onp.sum((r[i] / sigma) ** 2))
        assert abs(factor.error(values) - cost) <= 1e-10 * max(1.0, cost)
