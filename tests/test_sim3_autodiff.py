"""Autodiff of ``Sim3``: forward (jacfwd), reverse (jacrev) and central finite
differences agree for exp, log, multiply, apply and inverse; no NaN derivative
anywhere, the identity and the series-branch edges included.

To keep compile time low all five operations are stacked into one function of
one flat input ``z = (x, a, b, p)`` (see ``_stacked``): a tangent ``x``, the raw
parameters of two elements ``a``, ``b`` (wxyz, xyz, log-scale) and a point,
vmapped over a batch of ``N`` cases, so each of value / jacfwd / jacrev
compiles once per dtype. Derivatives are taken in the raw parameters (every
operation is smooth in them, the quaternion need not stay unit); derivatives in
the tangent space (``jlog``, ``jaxlie.manifold.grad``) are checked in
``test_sim3.py`` and below.

Tolerances (relative to ``max(1, max|J|)`` of the block compared, see
``test_sim3.assert_close``): forward vs reverse 1e-10 (float64) / 1e-5 (float32);
finite differences (float64 only, step 1e-6) 1e-6, their truncation + rounding
error being ~1e-9 of the scale.
"""

from __future__ import annotations

import hypothesis
import hypothesis.strategies as st
import jax
import numpy as onp
import pytest
from jax import numpy as jnp
from test_sim3 import (
    DTYPES,
    _jlog_and_reference,
    ELEMENT_MODES,
    TANGENT_MODES,
    assert_close,
    sample_sim3,
    sample_tangent,
)

from lexisg_jax.sim3 import Sim3

N = 8  # cases per batch (fixed, so each function compiles once per dtype)
BLOCKS = {"exp": 8, "log": 7, "multiply": 8, "apply": 3, "inverse": 8}
INPUTS = {"x": 7, "a": 8, "b": 8, "p": 3}
DIM = sum(INPUTS.values())


def _split(z):
    out, i = {}, 0
    for name, n in INPUTS.items():
        out[name] = z[..., i : i + n]
        i += n
    return out


def _stacked(z):
    """All five operations of one case, concatenated (8 + 7 + 8 + 3 + 8 = 34)."""
    parts = _split(z)
    a = Sim3(wxyz_xyz_logs=parts["a"])
    b = Sim3(wxyz_xyz_logs=parts["b"])
    return jnp.concatenate(
        [
            Sim3.exp(parts["x"]).parameters(),
            a.log(),
            (a @ b).parameters(),
            a @ parts["p"],
            a.inverse().parameters(),
        ]
    )


_value = jax.jit(jax.vmap(_stacked))
# Forward and reverse mode in one compiled function: they share the primal
# computation, which compiles ~30% faster than two separate functions.
_jacobians = jax.jit(jax.vmap(lambda z: (jax.jacfwd(_stacked)(z), jax.jacrev(_stacked)(z))))


def _blocks(jac):
    """Split ``(N, 34, DIM)`` into named row blocks."""
    out, i = {}, 0
    for name, n in BLOCKS.items():
        out[name] = jac[:, i : i + n]
        i += n
    return out


def _inputs(x, a: Sim3, b: Sim3, p, dtype):
    return jnp.concatenate(
        [x, a.parameters(), b.parameters(), jnp.asarray(p, dtype=dtype)], axis=-1
    )


def _finite_differences(z0, h: float = 1e-6):
    steps = h * onp.eye(DIM)
    zs = jnp.concatenate([z0[:, None] + steps, z0[:, None] - steps], axis=1)
    # One call evaluates every perturbation of every case: (N, 2 DIM, 34).
    vals = onp.asarray(_value(zs.reshape(-1, DIM))).reshape(N, 2 * DIM, -1)
    return onp.transpose((vals[:, :DIM] - vals[:, DIM:]) / (2 * h), (0, 2, 1))


def _check(z0, dtype, fd_skip_log=None) -> None:
    fwd, rev = (onp.asarray(j, dtype=onp.float64) for j in _jacobians(z0))
    assert fwd.shape == (N, 34, DIM)
    assert onp.all(onp.isfinite(fwd)) and onp.all(onp.isfinite(rev))
    for name, f_block in _blocks(fwd).items():
        assert_close(f_block, _blocks(rev)[name], dtype), name
    if onp.dtype(dtype) != onp.float64:
        return
    fd = _finite_differences(z0)
    for name, f_block in _blocks(fwd).items():
        d_block = _blocks(fd)[name]
        if name == "log" and fd_skip_log is not None:
            f_block, d_block = f_block[~fd_skip_log], d_block[~fd_skip_log]
        for case in range(f_block.shape[0]):
            scale = max(1.0, onp.abs(f_block[case]).max())
            err = onp.abs(f_block[case] - d_block[case]).max()
            assert err <= 1e-6 * scale, (name, case, err, scale)


@hypothesis.settings(deadline=None, max_examples=10, derandomize=True)
@hypothesis.given(
    seed=st.integers(0, 2**32 - 1),
    element_mode=st.sampled_from(ELEMENT_MODES),
    tangent_mode=st.sampled_from(TANGENT_MODES),
    dtype=st.sampled_from(DTYPES),
)
def test_jacobians_agree(seed, element_mode, tangent_mode, dtype) -> None:
    a = sample_sim3(seed, (N,), element_mode, dtype)
    b = sample_sim3(seed + 1, (N,), "wide_scale", dtype)
    x = sample_tangent(seed + 2, (N,), tangent_mode, dtype)
    p = 3.0 * onp.random.default_rng(seed).normal(size=(N, 3))
    z0 = _inputs(x, a, b, p, dtype)
    ap = onp.asarray(a.parameters())
    # log is discontinuous at a rotation of pi: a finite difference across it is
    # meaningless, so near pi only forward == reverse is checked for log.
    angle = 2.0 * onp.arctan2(
        onp.linalg.norm(ap[:, 1:4], axis=-1), onp.abs(ap[:, 0])
    )
    _check(z0, dtype, fd_skip_log=angle > onp.pi - 1e-5)


def _special_cases(dtype):
    """Exact identities, zeros and branch edges, one per row."""
    pi = onp.pi
    axis = onp.array([0.48, -0.6, 0.64])  # unit
    x = onp.zeros((N, 7))
    x[1, :3] = [1.0, -2.0, 0.5]  # omega = 0, sigma = 0 exactly
    x[2, :6] = [0.3, 0.1, -0.2, *(0.7 * axis)]  # sigma = 0 exactly
    x[3, [0, 1, 2, 6]] = [0.3, 0.1, -0.2, 1.5]  # omega = 0 exactly
    x[4, 3:6] = pi * axis  # |omega| = pi exactly
    x[5, 3:6], x[5, 6] = 0.1 * axis, 4.0  # theta^2 = 0.01, sigma = 4 exactly
    x[6, 3:6], x[6, 6] = 0.1 * axis, -4.0
    x[7, 3:6], x[7, 6] = -0.1 * axis, onp.log(1e3)
    a = onp.zeros((N, 8))
    a[:, 0] = 1.0  # rows 0, 1: exactly the identity
    a[2, 4:7] = [1.0, 2.0, 3.0]  # rotation 0, log-scale 0 exactly
    a[3, :4] = [onp.cos(0.35), *(onp.sin(0.35) * axis)]  # log-scale 0 exactly
    a[4, :4] = [0.0, *axis]  # rotation exactly pi
    a[4, 7] = 2.0
    a[5, :4] = [onp.cos(0.05), *(onp.sin(0.05) * axis)]  # theta^2 = 0.01
    a[5, 7] = 4.0  # sigma = 4 exactly
    a[6, 7] = -4.0  # rotation 0 exactly, sigma = -4
    a[7, :4] = [onp.cos(0.05), *(onp.sin(0.05) * axis)]
    a[7, 7] = onp.log(1e-3)
    b = onp.array(a[::-1])
    p = onp.zeros((N, 3))
    p[1:] = [[1.0, 2.0, 3.0]]
    cast = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return cast(x), Sim3(wxyz_xyz_logs=cast(a)), Sim3(wxyz_xyz_logs=cast(b)), p


@pytest.mark.parametrize("dtype", DTYPES)
def test_no_nan_derivatives_at_special_points(dtype) -> None:
    """Exactly zero tangent, exactly the identity, log-scale exactly 0, rotation
    exactly 0 and exactly pi, |sigma| = 4 and theta^2 = 0.01 exactly."""
    x, a, b, p = _special_cases(dtype)
    skip = onp.zeros(N, dtype=bool)
    skip[4] = True  # log at a rotation of exactly pi: no finite difference
    _check(_inputs(x, a, b, p, dtype), dtype, fd_skip_log=skip)

    # The remaining methods: reverse-mode gradients of a scalar through each.
    def cost(params):
        t = Sim3(wxyz_xyz_logs=params)
        total = jnp.sum(t.adjoint()) + jnp.sum(t.as_matrix())
        total += jnp.sum(Sim3.from_matrix(t.as_matrix()).parameters())
        return total + jnp.sum(t.normalize().parameters())

    grads = onp.asarray(jax.jit(jax.vmap(jax.grad(cost)))(a.parameters()))
    assert onp.all(onp.isfinite(grads)), grads


def test_log_derivative_just_below_pi() -> None:
    """The derivative of log along the rotation axis is the axis itself even when
    T rotates by pi - 1e-11 (jaxlie's SO3.log freezes the angle there).

    ``jlog @ (0, axis, 0)`` is checked against a one-sided difference that moves
    away from pi (so never crosses it), for gaps 1e-11 .. 1e-6.
    """
    axis = onp.array([0.48, -0.6, 0.64])
    gaps = onp.array([1e-11, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6]).reshape(3, 1, 2)
    half = 0.5 * (onp.pi - gaps)
    params = onp.concatenate(
        [
            onp.cos(half)[..., None],
            onp.sin(half)[..., None] * axis,
            onp.broadcast_to([0.2, -0.1, 0.4, 0.3], (3, 1, 2, 4)),
        ],
        axis=-1,
    )
    t = Sim3(wxyz_xyz_logs=jnp.asarray(params))
    direction = onp.array([0.0, 0.0, 0.0, *axis, 0.0])
    jlog, _ = _jlog_and_reference(t.parameters())  # compiled once, in test_sim3
    ad = onp.einsum("...ij,j->...i", onp.asarray(jlog), direction)
    h = -1e-5  # rotate back, away from pi
    moved = t @ Sim3.exp(jnp.asarray(h * direction))
    fd = (onp.asarray(moved.log()) - onp.asarray(t.log())) / h
    onp.testing.assert_allclose(ad[..., 3:6], onp.broadcast_to(axis, (3, 1, 2, 3)), atol=1e-6)
    onp.testing.assert_allclose(ad, fd, atol=1e-4)
