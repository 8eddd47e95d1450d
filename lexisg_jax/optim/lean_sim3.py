"""Component-wise Sim(3) arithmetic for the solver's inner loop.

The same group as :class:`lexisg_jax.sim3.Sim3` (same parameters, tangent and
formulas), written on separate scalar components so that, vmapped over edges,
XLA fuses a whole residual-and-Jacobian evaluation into a few elementwise loops
instead of hundreds of small kernels (matrix products, concatenations, scans).

It is the optimiser's private fast path, not a second public group: users, the mapper,
the exporters and the metrics use :class:`~lexisg_jax.sim3.Sim3`; only the residuals
and implicit differentiation in :mod:`lexisg_jax.optim` call this module, on the same
``(..., 8)`` parameters that ``Sim3`` stores, and hand ``Sim3`` values back. It is kept
separate rather than merged into ``Sim3`` because ``Sim3`` is a ``jaxlie``
``MatrixLieGroup`` (batched array methods, matrices, ``jaxlie``'s manifold functions),
and writing it on scalar components would give up that interface for a speed that
only the solver's inner loop needs. ``tests/test_lean_sim3_parity.py`` checks exp,
log, compose, inverse and apply and their forward- and reverse-mode derivatives
against ``Sim3`` to rounding, in float64 and float32.

Elements are tuples ``(q, t, s)`` with ``q = (w, x, y, z)`` a unit quaternion,
``t = (x, y, z)`` and ``s`` the log-scale; 3-vectors are tuples of arrays. The
components may be scalars (under ``vmap``) or whole ``(N,)`` columns (batched);
:func:`materialise` makes a batched stage's outputs real buffers (see there why).
"""

from __future__ import annotations

import math

import jax
from jax import numpy as jnp

__all__ = [
    "compose", "inverse", "exp", "log", "log_vector", "exp_params", "from_params", "to_params",
    "rotation_matrix", "normalize", "tangent", "materialise", "stack_rows",
]

# For |s| <= 1 the moments come from m_8's series (last term 1/(17! 26) ~ 1e-16) and
# the downward recurrence m_{n-1} = (e^s - s m_n) / n, which damps m_8's error by
# |s|^8 / 8! on the way to m_0. m_3..m_8 only multiply theta^2 <= 0.01 powers in the
# Taylor branch of W (e.g. m_7, m_8 are scaled by <= 2.5e-11).
_M8_SERIES_TERMS = 18
_SERIES_RADIUS = 1.0
_THETA_SQ_TAYLOR = 0.01


def from_params(p):
    """Components of ``(..., 8)`` parameters (one element, or columns of a batch)."""
    return (p[..., 0], p[..., 1], p[..., 2], p[..., 3]), (p[..., 4], p[..., 5], p[..., 6]), p[..., 7]


def to_params(x):
    q, t, s = x
    return jnp.stack([*q, *t, s], axis=-1)


def tangent(d):
    """``(rho, omega, sigma)`` components of ``(..., 7)`` tangents."""
    return (d[..., 0], d[..., 1], d[..., 2]), (d[..., 3], d[..., 4], d[..., 5]), d[..., 6]


def stack_rows(leaves) -> jax.Array:
    """``(k, N)`` buffer of ``k`` arrays ``(N,)``, written one row at a time.

    Each row is an in-place dynamic-update-slice, a fusion of its own that loops
    over that row only (vectorised). ``jnp.stack`` instead becomes one
    concatenate fusion that evaluates, per output element, the whole expression of
    its component: every shared producer (exp/log series, composed rotations) is
    re-evaluated per component and the branchy loop is not vectorised, ~3x the
    time of a Sim(3) exp (``optimization_barrier`` does not stop that: XLA's CPU
    pipeline removes it before fusion).
    """
    leaves = list(leaves)
    buf = jnp.zeros((len(leaves),) + leaves[0].shape, leaves[0].dtype)
    for k, x in enumerate(leaves):
        buf = buf.at[k].set(x)
    return buf


def materialise(tree):
    """``tree`` (a pytree of equal-shape arrays) read back from a :func:`stack_rows` buffer.

    Ends a batched stage: later stages read the buffer's rows instead of fusing
    (and re-evaluating) this stage's arithmetic.
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    buf = stack_rows(leaves)
    return jax.tree_util.tree_unflatten(treedef, [buf[k] for k in range(len(leaves))])


def _cross(a, b):
    return (
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _axpy(alpha, a, b):
    return tuple(alpha * x + y for x, y in zip(a, b))


def _scale(alpha, a):
    return tuple(alpha * x for x in a)


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qrot(q, v):
    w, u = q[0], q[1:]
    c = _cross(u, v)
    c2 = _cross(u, c)
    return tuple(vk + 2.0 * (w * ck + c2k) for vk, ck, c2k in zip(v, c, c2))


def compose(a, b):
    """``a @ b``."""
    qa, ta, sa = a
    qb, tb, sb = b
    rt = _qrot(qa, tb)
    es = jnp.exp(sa)
    return _qmul(qa, qb), tuple(es * r + t for r, t in zip(rt, ta)), sa + sb


def inverse(a):
    q, t, s = a
    qc = (q[0], -q[1], -q[2], -q[3])
    rt = _qrot(qc, t)
    es = jnp.exp(-s)
    return qc, tuple(-es * r for r in rt), -s


def _moments(s):
    """``m_n(s) = int_0^1 u^n e^{s u} du`` for n = 0..8 (elementwise)."""
    small = jnp.abs(s) <= _SERIES_RADIUS
    ss = jnp.where(small, s, 0.0)
    # Series m_8 = sum_k s^k / (k! (k + 9)), Horner in s (products by constant
    # reciprocals: a chain of divides would not fuse), then recur downwards.
    terms = _M8_SERIES_TERMS
    acc = jnp.zeros_like(ss) + 1.0 / (8 + terms)
    for k in range(terms - 2, -1, -1):
        acc = acc * ss * (1.0 / (k + 1)) + 1.0 / (k + 9)
    es_small = jnp.exp(ss)
    series = [acc]
    for n in range(8, 0, -1):
        series.append((es_small - ss * series[-1]) * (1.0 / n))
    series.reverse()
    sr = jnp.where(small, 2.0 * _SERIES_RADIUS, s)
    e = jnp.exp(sr)
    # One reciprocal, then products only: XLA does not fuse a chain of divides
    # (each one would be a kernel of its own).
    inv = 1.0 / sr
    m = jnp.expm1(sr) * inv
    rec = [m]
    for n in range(1, 9):
        m = (e - n * m) * inv
        rec.append(m)
    return [jnp.where(small, a, b) for a, b in zip(series, rec)]


def _w_coefficients(s, theta_sq):
    m = _moments(s)
    a = m[0]
    taylor = theta_sq < _THETA_SQ_TAYLOR
    t2 = jnp.where(taylor, theta_sq, 0.0)
    b_t = m[1] - t2 * m[3] / 6.0 + t2**2 * m[5] / 120.0 - t2**3 * m[7] / 5040.0
    c_t = m[2] / 2.0 - t2 * m[4] / 24.0 + t2**2 * m[6] / 720.0 - t2**3 * m[8] / 40320.0
    tsq = jnp.where(taylor, 1.0, theta_sq)
    th = jnp.sqrt(tsq)
    es = jnp.exp(s)
    sn, cs = jnp.sin(th), jnp.cos(th)
    den = s * s + tsq
    i_sin = (es * (s * sn - th * cs) + th) / den
    i_cos = (es * (s * cs + th * sn) - s) / den
    b_c = i_sin / th
    c_c = (a - i_cos) / tsq
    return a, jnp.where(taylor, b_t, b_c), jnp.where(taylor, c_t, c_c)


def _so3_exp(w):
    theta_sq = _dot(w, w)
    small = theta_sq < 1e-6
    tsq = jnp.where(small, 1.0, theta_sq)
    th = jnp.sqrt(tsq)
    re_small = 1.0 - theta_sq / 8.0
    im_small = 0.5 - theta_sq / 48.0
    re = jnp.where(small, re_small, jnp.cos(0.5 * th))
    im = jnp.where(small, im_small, jnp.sin(0.5 * th) / th)
    return re, im * w[0], im * w[1], im * w[2]


def _so3_log(q):
    w = q[0]
    sign = jnp.where(w < 0, -1.0, 1.0)
    w = w * sign
    v = _scale(sign, q[1:])
    n_sq = _dot(v, v)
    small = n_sq < 1e-12
    nsq = jnp.where(small, 1.0, n_sq)
    n = jnp.sqrt(nsq)
    ws = jnp.where(small, w, 1.0)
    f_small = 2.0 / ws - (2.0 / 3.0) * n_sq / ws**3
    f = jnp.where(small, f_small, 2.0 * jnp.arctan2(n, w) / n)
    return _scale(f, v)


def exp(xi):
    """``xi = (rho, omega, sigma)`` as tuples ``((3,), (3,), ())``."""
    rho, om, sig = xi
    q = _so3_exp(om)
    a, b, c = _w_coefficients(sig, _dot(om, om))
    k1 = _cross(om, rho)
    k2 = _cross(om, k1)
    t = tuple(a * r + b * x + c * y for r, x, y in zip(rho, k1, k2))
    return q, t, sig


def log(x):
    q, t, sig = x
    om = _so3_log(q)
    th2 = _dot(om, om)
    a, b, c = _w_coefficients(sig, th2)
    # W^-1 = ai I + bi K + ci K^2 with K = omega^, K^3 = -theta^2 K.
    ai = 1.0 / a
    p = a - th2 * c
    det = p * p + th2 * b * b
    bi = (-b * ai * p - th2 * b * c * ai) / det
    ci = (-c * ai * p + b * b * ai) / det
    k1 = _cross(om, t)
    k2 = _cross(om, k1)
    rho = tuple(ai * r + bi * u + ci * v for r, u, v in zip(t, k1, k2))
    return rho, om, sig


def log_vector(x):
    rho, om, sig = log(x)
    return jnp.stack([*rho, *om, sig])


def exp_params(d):
    """``exp`` of ``(..., 7)`` tangents, as component tuples."""
    return exp(tangent(d))


def rotation_matrix(q):
    """``(3, 3)`` rotation matrix of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def normalize(x):
    q, t, s = x
    n = jnp.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    return tuple(c / n for c in q), t, s


del math
