"""Property tests of ``lexisg_jax.sim3.Sim3``: group axioms, exp/log, matrices, adjoint.

Samples (see ``sample_sim3`` / ``sample_tangent``) cover uniform elements, exp of
Gaussian tangents, the neighbourhood of the identity (entries ~1e-7), rotation
angles in ``[pi - 1e-6, pi)``, scales in ``[1e-3, 1e3]`` and the edges of the
series branches of ``W`` (``theta^2 = 0.01``, ``|sigma| = 4``); batch shapes
``()``, ``(1,)`` and ``(3, 1, 2)``; float64 and float32.

Tolerances are 1e-10 (float64) and 1e-5 (float32), *relative to the scale of the
entries*: ``max|a - b| <= tol * max(1, max|b|)`` over the compared array (see
``assert_close``). With scales up to 1e3 (1e6 after a product) the matrix
entries are large, and an absolute tolerance would ask for more digits than the
dtype holds.

The samplers and tolerances are shared with the other ``test_sim3_*`` files and
``test_umeyama.py``, which import them from here.
"""

from __future__ import annotations

from functools import partial
from typing import Tuple

import hypothesis
import hypothesis.strategies as st
import jax
import jaxlie
import numpy as onp
import pytest
import scipy.linalg
from jax import numpy as jnp
from jaxlie import SO3

from lexisg_jax.sim3 import Sim3

BATCH_AXES: Tuple[Tuple[int, ...], ...] = ((), (1,), (3, 1, 2))
ELEMENT_MODES = ("uniform", "exp_randn", "near_identity", "near_pi", "wide_scale")
TANGENT_MODES = ("randn", "near_zero", "near_pi", "wide_scale", "branch_edges")
DTYPES = (onp.float64, onp.float32)

LOG_SCALE_RANGE = (onp.log(1e-3), onp.log(1e3))


def tolerance(dtype) -> float:
    return 1e-10 if onp.dtype(dtype) == onp.float64 else 1e-5


def assert_close(actual, expected, dtype, factor: float = 1.0) -> None:
    """``max|actual - expected| <= factor * tol(dtype) * max(1, max|expected|)``."""
    a = onp.asarray(actual, dtype=onp.float64)
    e = onp.asarray(expected, dtype=onp.float64)
    assert a.shape == e.shape, (a.shape, e.shape)
    assert onp.all(onp.isfinite(a)), a
    scale = max(1.0, float(onp.max(onp.abs(e), initial=0.0)))
    err = float(onp.max(onp.abs(a - e), initial=0.0))
    assert err <= factor * tolerance(dtype) * scale, (err, scale, a, e)


def _unit(rng: onp.random.Generator, shape: Tuple[int, ...], dim: int) -> onp.ndarray:
    v = rng.normal(size=(*shape, dim))
    return v / onp.linalg.norm(v, axis=-1, keepdims=True)


def _near_pi_gap(rng, batch_axes, dtype) -> onp.ndarray:
    """``pi - angle``: in ``[1e-12, 1e-6]`` for float64. float32 rounds ``pi`` up,
    so there the gap is ``[1e-6, 1e-5]`` to keep the angle below pi after the cast."""
    lo, hi = (1e-12, 1e-6) if onp.dtype(dtype) == onp.float64 else (1e-6, 1e-5)
    return rng.uniform(lo, hi, size=batch_axes)


def sample_tangent(
    seed: int, batch_axes: Tuple[int, ...], mode: str, dtype=onp.float64
) -> jax.Array:
    """A tangent ``(rho, omega, sigma)`` of shape ``(*batch_axes, 7)``."""
    rng = onp.random.default_rng(seed)
    x = rng.normal(size=(*batch_axes, 7))
    if mode == "near_zero":
        x = 1e-7 * x
    elif mode == "near_pi":
        angle = onp.pi - _near_pi_gap(rng, batch_axes, dtype)
        x[..., 3:6] = _unit(rng, batch_axes, 3) * angle[..., None]
    elif mode == "wide_scale":
        x[..., 6] = rng.uniform(*LOG_SCALE_RANGE, size=batch_axes)
    elif mode == "branch_edges":
        # theta^2 just either side of 0.01 and sigma just either side of +-4.
        theta = 0.1 * (1.0 + rng.choice([-1e-9, 0.0, 1e-9], size=batch_axes))
        x[..., 3:6] = _unit(rng, batch_axes, 3) * theta[..., None]
        x[..., 6] = rng.choice([-4.0, 4.0, 0.0], size=batch_axes) * (
            1.0 + rng.choice([-1e-9, 0.0, 1e-9], size=batch_axes)
        )
    else:
        assert mode == "randn", mode
    return jnp.asarray(x, dtype=dtype)


def sample_sim3(
    seed: int, batch_axes: Tuple[int, ...], mode: str, dtype=onp.float64
) -> Sim3:
    """A ``Sim3`` of batch shape ``batch_axes``, built from numpy parameters."""
    rng = onp.random.default_rng(seed)
    if mode == "exp_randn":
        return Sim3.exp(sample_tangent(seed, batch_axes, "randn", dtype))
    quat = _unit(rng, batch_axes, 4)
    trans = rng.uniform(-1.0, 1.0, size=(*batch_axes, 3))
    log_s = rng.uniform(-1.0, 1.0, size=batch_axes)
    if mode == "near_identity":
        half = 0.5e-7 * rng.normal(size=(*batch_axes, 3))
        quat = onp.concatenate([onp.ones((*batch_axes, 1)), half], axis=-1)
        quat /= onp.linalg.norm(quat, axis=-1, keepdims=True)
        trans = 1e-7 * trans
        log_s = 1e-7 * log_s
    elif mode == "near_pi":
        half_angle = 0.5 * (onp.pi - _near_pi_gap(rng, batch_axes, dtype))
        axis = _unit(rng, batch_axes, 3)
        quat = onp.concatenate(
            [onp.cos(half_angle)[..., None], onp.sin(half_angle)[..., None] * axis],
            axis=-1,
        )
    elif mode == "wide_scale":
        trans = 10.0 * trans
        log_s = rng.uniform(*LOG_SCALE_RANGE, size=batch_axes)
    else:
        assert mode == "uniform", mode
    params = onp.concatenate([quat, trans, log_s[..., None]], axis=-1)
    return Sim3(wxyz_xyz_logs=jnp.asarray(params, dtype=dtype))


# Every batch shape in float64, and float32 on the largest one: each pair
# compiles every method once, so this list sets most of the suite's run time.
SHAPE_DTYPES = (
    ((), onp.float64),
    ((1,), onp.float64),
    ((3, 1, 2), onp.float64),
    ((3, 1, 2), onp.float32),
)


def sim3_cases(max_examples: int = 12, tangent: bool = False):
    """Hypothesis over seed, (batch shape, dtype) and sampling mode (jaxlie style)."""
    modes = TANGENT_MODES if tangent else ELEMENT_MODES

    def decorate(f):
        def run(seed, shape_dtype, mode):
            return f(seed=seed, batch_axes=shape_dtype[0], mode=mode, dtype=shape_dtype[1])

        run.__name__, run.__doc__ = f.__name__, f.__doc__
        test = hypothesis.given(
            seed=st.integers(0, 2**32 - 1),
            shape_dtype=st.sampled_from(SHAPE_DTYPES),
            mode=st.sampled_from(modes),
        )(run)
        return hypothesis.settings(
            deadline=None, max_examples=max_examples, derandomize=True
        )(test)

    return decorate


def hat(tangent: onp.ndarray) -> onp.ndarray:
    """The 4x4 algebra element ``[[omega^ + sigma I, rho], [0, 0]]`` (numpy, one)."""
    rho, w, sigma = tangent[:3], tangent[3:6], tangent[6]
    out = onp.zeros((4, 4))
    out[:3, :3] = (
        onp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        + sigma * onp.eye(3)
    )
    out[:3, 3] = rho
    return out


def _flat(x) -> onp.ndarray:
    return onp.asarray(x, dtype=onp.float64)


# --- layout ------------------------------------------------------------------


def test_dimensions_and_layout() -> None:
    assert (Sim3.matrix_dim, Sim3.parameters_dim, Sim3.tangent_dim, Sim3.space_dim) == (
        4,
        8,
        7,
        3,
    )
    rot = SO3.from_rpy_radians(0.1, -0.2, 0.3)
    t = jnp.array([1.0, -2.0, 3.0])
    T = Sim3.from_rotation_translation_scale(rot, t, 2.5)
    onp.testing.assert_allclose(T.parameters()[:4], rot.wxyz)
    onp.testing.assert_allclose(T.translation(), t)
    onp.testing.assert_allclose(T.scale(), 2.5)
    onp.testing.assert_allclose(T.log_scale(), onp.log(2.5))
    m = onp.asarray(T.as_matrix())
    onp.testing.assert_allclose(m[:3, :3], 2.5 * onp.asarray(rot.as_matrix()), atol=1e-14)
    onp.testing.assert_allclose(m[:3, 3], t)
    onp.testing.assert_allclose(m[3], [0.0, 0.0, 0.0, 1.0])
    p = jnp.array([0.3, 0.4, -0.5])
    onp.testing.assert_allclose(T @ p, 2.5 * (rot @ p) + t, atol=1e-14)
    # Tangent order (rho, omega, sigma): a pure sigma is a pure scaling, a pure
    # omega a pure rotation, a pure rho (no rotation, no scale) a pure translation.
    onp.testing.assert_allclose(Sim3.exp(jnp.array([0, 0, 0, 0, 0, 0, 0.7])).scale(), onp.exp(0.7))
    onp.testing.assert_allclose(
        Sim3.exp(jnp.array([0, 0, 0, 0.1, 0.2, 0.3, 0.0])).rotation().log(), [0.1, 0.2, 0.3]
    )
    onp.testing.assert_allclose(
        Sim3.exp(jnp.array([1.0, 2.0, 3.0, 0, 0, 0, 0])).translation(), [1.0, 2.0, 3.0]
    )
    assert isinstance(T, jaxlie.MatrixLieGroup)


# --- group axioms --------------------------------------------------------------


@sim3_cases()
def test_identity(seed, batch_axes, mode, dtype) -> None:
    T = sample_sim3(seed, batch_axes, mode, dtype)
    ident = Sim3.identity(batch_axes)
    assert (T @ ident).get_batch_axes() == batch_axes
    assert_close((T @ ident).as_matrix(), T.as_matrix(), dtype)
    assert_close((ident @ T).as_matrix(), T.as_matrix(), dtype)
    assert_close(Sim3.identity().as_matrix(), onp.eye(4), dtype)
    assert_close(Sim3.identity().log(), onp.zeros(7), dtype)


@sim3_cases()
def test_inverse(seed, batch_axes, mode, dtype) -> None:
    T = sample_sim3(seed, batch_axes, mode, dtype)
    eye = onp.broadcast_to(onp.eye(4), (*batch_axes, 4, 4))
    assert_close((T @ T.inverse()).as_matrix(), eye, dtype)
    assert_close((T.inverse() @ T).as_matrix(), eye, dtype)
    assert_close(T.inverse().as_matrix(), onp.linalg.inv(_flat(T.as_matrix())), dtype)
    assert_close(T.inverse().inverse().parameters(), T.parameters(), dtype)


@sim3_cases()
def test_associativity_and_closure(seed, batch_axes, mode, dtype) -> None:
    a = sample_sim3(seed, batch_axes, mode, dtype)
    b = sample_sim3(seed + 1, batch_axes, "uniform", dtype)
    c = sample_sim3(seed + 2, batch_axes, mode, dtype)
    left, right = (a @ b) @ c, a @ (b @ c)
    assert_close(left.as_matrix(), right.as_matrix(), dtype)
    # Closure: the product's parameters are a valid element (unit quaternion) of
    # the input dtype, and its matrix is the matrix product.
    ab = a @ b
    assert ab.parameters().dtype == onp.dtype(dtype)
    assert_close(jnp.linalg.norm(ab.rotation().wxyz, axis=-1), onp.ones(batch_axes), dtype)
    assert_close(ab.as_matrix(), _flat(a.as_matrix()) @ _flat(b.as_matrix()), dtype)
    # Batch broadcasting as in numpy.
    if batch_axes == (3, 1, 2):
        d = sample_sim3(seed + 3, (1, 4, 1), "uniform", dtype)
        assert (a @ d).get_batch_axes() == (3, 4, 2)
        assert_close(
            (a @ d).as_matrix(), _flat(a.as_matrix()) @ _flat(d.as_matrix()), dtype
        )


# --- exp / log -------------------------------------------------------------------


@sim3_cases(tangent=True)
def test_log_exp(seed, batch_axes, mode, dtype) -> None:
    """``log(exp(x)) = x`` wherever ``|omega| < pi``."""
    x = sample_tangent(seed, batch_axes, mode, dtype)
    omega_norm = onp.linalg.norm(_flat(x)[..., 3:6], axis=-1)
    inside = omega_norm < onp.pi - 1e-12
    if mode == "near_pi":
        assert onp.all(inside)
    back = _flat(Sim3.exp(x).log())
    assert back.shape == (*batch_axes, 7)
    assert_close(back[inside], _flat(x)[inside], dtype)


@sim3_cases()
def test_exp_log(seed, batch_axes, mode, dtype) -> None:
    """``exp(log(T)) = T``, and ``|omega| <= pi``."""
    T = sample_sim3(seed, batch_axes, mode, dtype)
    x = T.log()
    assert x.shape == (*batch_axes, 7)
    assert onp.all(onp.linalg.norm(_flat(x)[..., 3:6], axis=-1) <= onp.pi + 1e-6)
    assert_close(Sim3.exp(x).as_matrix(), T.as_matrix(), dtype)


def test_exp_log_exactly_pi_and_extremes() -> None:
    """Rotation of exactly pi (quaternion w = 0) with scales 1e-3 .. 1e3."""
    for log_s in [onp.log(1e-3), -4.0, 0.0, 4.0, onp.log(1e3)]:
        for axis in [[1.0, 0.0, 0.0], [0.0, 0.6, 0.8], [0.48, -0.6, 0.64]]:
            params = onp.array([0.0, *axis, 3.0, -7.0, 0.5, log_s])
            T = Sim3(wxyz_xyz_logs=jnp.asarray(params))
            x = onp.asarray(T.log())
            onp.testing.assert_allclose(onp.linalg.norm(x[3:6]), onp.pi, rtol=1e-15)
            assert_close(Sim3.exp(jnp.asarray(x)).as_matrix(), T.as_matrix(), onp.float64)
            # The solve for rho against an independent dense solve.
            expm = scipy.linalg.expm(hat(x))
            assert_close(expm, onp.asarray(T.as_matrix()), onp.float64, factor=10.0)


@sim3_cases(tangent=True, max_examples=20)
def test_exp_matches_scipy_expm(seed, batch_axes, mode, dtype) -> None:
    """exp equals the 4x4 matrix exponential of the algebra element to 1e-12.

    Relative to the largest entry of the matrix (which is up to ~1e3 for
    scales up to 1e3); that relative error is also what scipy's expm itself
    achieves (its own error here reaches ~6e-13 near |sigma| ~ 4, while exp
    agrees with a 50-digit mpmath expm to ~2e-16). float32 is held to 1e-5.
    """
    x = sample_tangent(seed, batch_axes, mode, dtype)
    ours = _flat(Sim3.exp(x).as_matrix()).reshape(-1, 4, 4)
    for tangent, mat in zip(_flat(x).reshape(-1, 7), ours):
        ref = scipy.linalg.expm(hat(tangent))
        tol = 1e-12 if onp.dtype(dtype) == onp.float64 else 1e-5
        assert onp.max(onp.abs(mat - ref)) <= tol * onp.max(onp.abs(ref))


# --- matrices ----------------------------------------------------------------------


@sim3_cases()
def test_matrix_consistency(seed, batch_axes, mode, dtype) -> None:
    a = sample_sim3(seed, batch_axes, mode, dtype)
    b = sample_sim3(seed + 7, batch_axes, "wide_scale", dtype)
    ma, mb = _flat(a.as_matrix()), _flat(b.as_matrix())
    assert_close(ma[..., 3, :], onp.broadcast_to([0.0, 0.0, 0.0, 1.0], (*batch_axes, 4)), dtype)
    assert_close(onp.linalg.det(ma[..., :3, :3]), onp.exp(3 * _flat(a.log_scale())), dtype)
    assert_close((a @ b).as_matrix(), ma @ mb, dtype)
    assert_close(a.inverse().as_matrix(), onp.linalg.inv(ma), dtype)
    p = onp.random.default_rng(seed).normal(size=(*batch_axes, 3)) * 3.0
    p_h = onp.concatenate([p, onp.ones((*batch_axes, 1))], axis=-1)
    applied = a @ jnp.asarray(p, dtype=dtype)
    assert applied.dtype == onp.dtype(dtype)
    assert_close(applied, onp.einsum("...ij,...j->...i", ma, p_h)[..., :3], dtype)
    assert_close(a.apply(jnp.asarray(p, dtype=dtype)), applied, dtype)


@sim3_cases()
def test_from_matrix_round_trip(seed, batch_axes, mode, dtype) -> None:
    T = sample_sim3(seed, batch_axes, mode, dtype)
    back = Sim3.from_matrix(T.as_matrix())
    assert back.get_batch_axes() == batch_axes
    assert_close(back.as_matrix(), T.as_matrix(), dtype)
    assert_close(back.log_scale(), T.log_scale(), dtype)
    # Same element up to the quaternion sign.
    dot = jnp.sum(back.rotation().wxyz * T.rotation().wxyz, axis=-1)
    assert_close(jnp.abs(dot), onp.ones(batch_axes), dtype)


@sim3_cases()
def test_normalize(seed, batch_axes, mode, dtype) -> None:
    T = sample_sim3(seed, batch_axes, mode, dtype)
    rng = onp.random.default_rng(seed)
    factor = rng.uniform(0.5, 2.0, size=(*batch_axes, 1))
    wxyz = _flat(T.parameters())[..., :4] * factor
    raw = Sim3(
        wxyz_xyz_logs=jnp.asarray(
            onp.concatenate([wxyz, _flat(T.parameters())[..., 4:]], axis=-1), dtype=dtype
        )
    )
    fixed = raw.normalize()
    assert_close(jnp.linalg.norm(fixed.rotation().wxyz, axis=-1), onp.ones(batch_axes), dtype)
    assert_close(fixed.parameters(), T.parameters(), dtype)
    # normalize is a projection: a second time changes nothing.
    assert_close(fixed.normalize().parameters(), fixed.parameters(), dtype)


# --- adjoint and jlog --------------------------------------------------------------


@sim3_cases()
def test_adjoint(seed, batch_axes, mode, dtype) -> None:
    """``T exp(x) T^-1 = exp(Ad(T) x)``, and Ad is a homomorphism."""
    T = sample_sim3(seed, batch_axes, mode, dtype)
    S = sample_sim3(seed + 3, batch_axes, "uniform", dtype)
    x = sample_tangent(seed, batch_axes, "randn", dtype) * 0.5
    ad = T.adjoint()
    assert ad.shape == (*batch_axes, 7, 7)
    lhs = T @ Sim3.exp(x) @ T.inverse()
    rhs = Sim3.exp(jnp.einsum("...ij,...j->...i", ad, x))
    assert_close(lhs.as_matrix(), rhs.as_matrix(), dtype)
    # Matrix form: hat(Ad x) = T hat(x) T^-1.
    m = _flat(T.as_matrix()).reshape(-1, 4, 4)
    adx = _flat(jnp.einsum("...ij,...j->...i", ad, x)).reshape(-1, 7)
    for mi, xi, yi in zip(m, _flat(x).reshape(-1, 7), adx):
        assert_close(hat(yi), mi @ hat(xi) @ onp.linalg.inv(mi), dtype)
    assert_close((T @ S).adjoint(), _flat(ad) @ _flat(S.adjoint()), dtype)
    assert_close(T.inverse().adjoint(), onp.linalg.inv(_flat(ad)), dtype)


@jax.jit
def _jlog_and_reference(params: jax.Array):
    """``T.jlog()`` and jaxlie's definition of it, in one compiled function."""

    def reference(p):
        t = Sim3(wxyz_xyz_logs=p)
        return jax.jacrev(lambda x: (t @ Sim3.exp(x)).log())(jnp.zeros(7, dtype=p.dtype))

    flat = params.reshape(-1, 8)
    return Sim3(wxyz_xyz_logs=params).jlog(), jax.vmap(reference)(flat).reshape(
        (*params.shape[:-1], 7, 7)
    )


@hypothesis.settings(deadline=None, max_examples=5, derandomize=True)
@hypothesis.given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(ELEMENT_MODES))
def test_jlog_matches_jaxlie_definition(seed, mode) -> None:
    """jlog equals ``jax.jacrev(lambda x: (T @ exp(x)).log())(zeros)`` (jaxlie's docstring).

    float64 and batch shape (3, 1, 2) only: each pair compiles two Jacobians of
    exp-log (the float32 Jacobians are checked in test_sim3_autodiff.py). The
    last element of the batch is replaced by the identity, where the log
    Jacobian must be the identity matrix.
    """
    batch_axes, dtype = (3, 1, 2), onp.float64
    params = onp.array(sample_sim3(seed, batch_axes, mode, dtype).parameters())
    params[-1, -1, -1] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    jl, ref = _jlog_and_reference(jnp.asarray(params))
    assert jl.shape == (*batch_axes, 7, 7)
    assert_close(jl, ref, dtype)
    assert_close(jl[-1, -1, -1], onp.eye(7), dtype)
    # Not trivially the identity elsewhere (the element is not the identity).
    assert onp.abs(onp.asarray(jl[0, 0, 0]) - onp.eye(7)).max() > 1e-9


# --- sampling and jaxlie.manifold --------------------------------------------------


def test_sample_uniform() -> None:
    T = Sim3.sample_uniform(jax.random.PRNGKey(0), batch_axes=(500,))
    assert T.get_batch_axes() == (500,)
    onp.testing.assert_allclose(jnp.linalg.norm(T.rotation().wxyz, axis=-1), 1.0, atol=1e-12)
    assert onp.all(onp.abs(_flat(T.translation())) <= 1.0)
    assert onp.all(onp.abs(_flat(T.log_scale())) <= 1.0)
    # Not degenerate: spread over the range.
    assert onp.std(_flat(T.log_scale())) > 0.4
    assert onp.std(_flat(T.translation())) > 0.4


def _manifold_cost(tree, target):
    r = (target.inverse() @ tree["pose"]).log()
    return 0.5 * jnp.sum(r**2) + jnp.sum(tree["x"] ** 2)


@partial(jax.jit, static_argnames=("with_grad",))
def _manifold_everything(a, b, tree, target, with_grad=True):
    """rminus, rplus, grad and zero_tangents in one compiled function per dtype.

    The reference for the manifold gradient is a central difference of
    ``cost(pose @ exp(d))`` along each tangent axis (values only, so no second
    reverse pass through log to compile).
    """
    dtype = a.parameters().dtype

    def along(d):
        pose = jaxlie.manifold.rplus(tree["pose"], d)
        return _manifold_cost({"pose": pose, "x": tree["x"]}, target)

    delta = jaxlie.manifold.rminus(a, b)
    out = {
        "delta": delta,
        "delta_ref": (a.inverse() @ b).log(),
        "back": jaxlie.manifold.rplus(a, delta).as_matrix(),
        "zeros": jaxlie.manifold.zero_tangents(tree),
    }
    if not with_grad:
        return out
    g = jaxlie.manifold.grad(_manifold_cost)(tree, target)
    h = 1e-6
    steps = h * jnp.eye(7, dtype=dtype)
    # Every evaluation of ``along`` in one vmap (one copy of the cost to compile):
    # +-h e_i, then d = 0, then a small step along minus the gradient.
    ds = jnp.concatenate([steps, -steps, jnp.zeros((1, 7), dtype), -1e-3 * g["pose"][None]])
    costs = jax.vmap(along)(ds)
    fd = (costs[:7] - costs[7:14]) / (2 * h)
    return {**out, "g": g, "fd": fd, "c0": costs[14], "c1": costs[15]}


@pytest.mark.parametrize("dtype", DTYPES)
def test_jaxlie_manifold_helpers(dtype) -> None:
    """jaxlie.manifold.rplus / rminus / grad / zero_tangents work on Sim3 unchanged.

    The gradient part runs in float64 only: jaxlie's zero_tangents uses the
    default dtype, so with x64 enabled jaxlie.manifold.grad of a float32 pose
    is computed (and returned) in float64 anyway.
    """
    f64 = onp.dtype(dtype) == onp.float64
    a = sample_sim3(3, (4,), "wide_scale", dtype)
    b = sample_sim3(4, (4,), "uniform", dtype)
    target = sample_sim3(5, (), "uniform", dtype)
    tree = {"pose": sample_sim3(6, (), "uniform", dtype), "x": jnp.ones(2, dtype=dtype)}
    out = _manifold_everything(a, b, tree, target, with_grad=f64)
    assert out["delta"].shape == (4, 7)
    assert out["delta"].dtype == onp.dtype(dtype)
    assert out["back"].dtype == onp.dtype(dtype)
    assert_close(out["delta"], out["delta_ref"], dtype)
    assert_close(out["back"], b.as_matrix(), dtype)
    assert out["zeros"]["pose"].shape == (7,)
    assert not onp.any(_flat(out["zeros"]["pose"]))
    if not f64:
        return
    g = out["g"]
    assert g["pose"].shape == (7,) and g["x"].shape == (2,)
    # The reference: the derivative of cost(pose @ exp(d)) at d = 0, by central
    # differences.
    err = onp.abs(_flat(g["pose"]) - _flat(out["fd"])).max()
    assert err <= 1e-7 * max(1.0, onp.abs(_flat(g["pose"])).max()), err
    assert_close(g["x"], 2.0 * onp.ones(2), dtype)
    assert onp.abs(_flat(g["pose"])).max() > 1e-3  # not trivially zero
    # A small step along minus the manifold gradient lowers the cost.
    assert float(out["c1"]) < float(out["c0"])
