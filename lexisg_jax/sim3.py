"""The similarity group Sim(3), as a ``jaxlie.MatrixLieGroup``.

Convention
----------
An element is the 4x4 matrix ``[[s R, t], [0, 1]]`` acting on points as
``apply(p) = s R p + t``.

Parameters (8 numbers, ``wxyz_xyz_logs``): a unit quaternion ``(qw, qx, qy, qz)``,
the translation ``(x, y, z)`` and the log-scale ``log(s)``.

Tangent (7 numbers): ``(rho_x, rho_y, rho_z, omega_x, omega_y, omega_z, sigma)``,
translation part first and rotation part second as in ``jaxlie.SE3``, then the
log-scale ``sigma``. The algebra element is ``[[omega^ + sigma I, rho], [0, 0]]``.

With GTSAM's ``Similarity3`` (matrix ``[[R, t], [0, 1/s]]``, Logmap ``[w, u, lambda]``)
the matrices agree after dividing GTSAM's by its ``[3, 3]`` entry, and then the
tangents agree up to the order of the 7 entries: ours is ``(u, w, lambda)``.

Numerics
--------
``exp`` and ``log`` are closed form. The translation part uses

    W(sigma, omega) = integral_0^1 exp(sigma u) R(u omega) du = A I + B omega^ + C omega^2,

whose coefficients are evaluated by a Taylor series in ``theta^2`` for small
rotation angles (with ``integral u^n exp(sigma u) du`` from a power series in
``sigma`` near zero) and by the closed form elsewhere. Branches are selected with
the double-``where`` pattern so forward- and reverse-mode derivatives stay finite
everywhere, the identity included. ``log`` is valid up to a rotation angle of pi.

One public group
----------------
``Sim3`` is the library's one Sim(3) type. The optimiser's inner loop evaluates the
same group on scalar components (:mod:`lexisg_jax.optim.lean_sim3`, private to
:mod:`lexisg_jax.optim`, same parameters, tangent and formulas) because XLA fuses that
form into a few elementwise loops per edge; it reads and returns ``Sim3`` parameters,
and ``tests/test_lean_sim3_parity.py`` holds the two equal (values and derivatives,
float64 and float32).
"""

from __future__ import annotations

import math
from typing import Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp
from jaxlie import SO3
from jaxlie._base import MatrixLieGroup
from jaxlie.utils import broadcast_leading_axes, get_epsilon, register_lie_group
from typing_extensions import override

__all__ = ["Sim3"]

# --- coefficients of W -------------------------------------------------------

_N_MOMENTS = 9  # m_0 .. m_8
_SERIES_TERMS = 41  # sigma^k / k!, k = 0..40: converged to < 1e-23 for |sigma| <= 4
_SERIES_RADIUS = 4.0
_THETA_SQ_TAYLOR = 0.01  # theta < 0.1 uses the series in theta^2

# C[n, k] = 1 / (k! (n + k + 1)), so that m_n(sigma) = sum_k C[n, k] sigma^k.
_SERIES_COEFFS = onp.array(
    [
        [1.0 / (math.factorial(k) * (n + k + 1)) for k in range(_SERIES_TERMS)]
        for n in range(_N_MOMENTS)
    ]
)


def _moments(sigma: jax.Array) -> jax.Array:
    """``m_n(sigma) = integral_0^1 u^n exp(sigma u) du`` for n = 0..8, shape ``(*, 9)``."""
    dtype = sigma.dtype
    small = jnp.abs(sigma) <= _SERIES_RADIUS
    # Power series near zero (evaluated on a safe input elsewhere). The powers
    # sigma^0 .. sigma^(K-1) come from repeated doubling ([1, s] -> [1, s, s^2,
    # s^3] -> ...), a handful of operations that compile and differentiate far
    # faster than a cumprod or a Horner chain of K steps.
    s_ser = jnp.where(small, sigma, 0.0)[..., None]
    powers = jnp.concatenate([jnp.ones_like(s_ser), s_ser], axis=-1)
    step = s_ser * s_ser  # s^2, then s^4, s^8, ...
    while powers.shape[-1] < _SERIES_TERMS:
        powers = jnp.concatenate([powers, powers * step], axis=-1)
        step = step * step
    series = powers[..., :_SERIES_TERMS] @ jnp.asarray(_SERIES_COEFFS.T, dtype)
    # Upward recurrence m_n = (e^s - n m_{n-1}) / s, stable for |s| > 4.
    s_rec = jnp.where(small, 2.0 * _SERIES_RADIUS, sigma)
    e = jnp.exp(s_rec)
    m = jnp.expm1(s_rec) / s_rec
    out = [m]
    for n in range(1, _N_MOMENTS):
        m = (e - n * m) / s_rec
        out.append(m)
    recurrence = jnp.stack(out, axis=-1)
    return jnp.where(small[..., None], series, recurrence)


def _w_coefficients(
    sigma: jax.Array, theta_sq: jax.Array
) -> Tuple[jax.Array, jax.Array, jax.Array]:
    """Coefficients ``(A, B, C)`` of ``W = A I + B omega^ + C omega^2``."""
    m = _moments(sigma)
    a = m[..., 0]

    use_taylor = theta_sq < _THETA_SQ_TAYLOR
    t2 = jnp.where(use_taylor, theta_sq, 0.0)
    b_taylor = (
        m[..., 1]
        - t2 * m[..., 3] / 6.0
        + t2**2 * m[..., 5] / 120.0
        - t2**3 * m[..., 7] / 5040.0
    )
    c_taylor = (
        m[..., 2] / 2.0
        - t2 * m[..., 4] / 24.0
        + t2**2 * m[..., 6] / 720.0
        - t2**3 * m[..., 8] / 40320.0
    )

    theta_sq_safe = jnp.where(use_taylor, 1.0, theta_sq)
    theta = jnp.sqrt(theta_sq_safe)
    es = jnp.exp(sigma)
    sin_t, cos_t = jnp.sin(theta), jnp.cos(theta)
    denom = sigma**2 + theta_sq_safe
    i_sin = (es * (sigma * sin_t - theta * cos_t) + theta) / denom
    i_cos = (es * (sigma * cos_t + theta * sin_t) - sigma) / denom
    b_closed = i_sin / theta
    c_closed = (a - i_cos) / theta_sq_safe

    b = jnp.where(use_taylor, b_taylor, b_closed)
    c = jnp.where(use_taylor, c_taylor, c_closed)
    return a, b, c


def _skew(v: jax.Array) -> jax.Array:
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def _rotate(wxyz: jax.Array, p: jax.Array) -> jax.Array:
    """Rotate points ``p (*, 3)`` by unit quaternions ``wxyz (*, 4)``.

    ``p + 2 w (v x p) + 2 v x (v x p)``. Used instead of ``SO3.apply``, which
    promotes float32 points to float64 when x64 is enabled (its padding zeros
    take the default dtype).
    """
    w, v = wxyz[..., :1], wxyz[..., 1:]
    uv = 2.0 * jnp.cross(v, p)
    return p + w * uv + jnp.cross(v, uv)


def _so3_log(wxyz: jax.Array) -> jax.Array:
    """Rotation vector of unit quaternions ``(*, 4)``, angle in ``[0, pi]``.

    As ``jaxlie.SO3.log`` (Taylor branch near the identity, double ``where``),
    but without its special case for ``|w| < eps``, which freezes the angle at
    pi and so drops the derivative of the angle along the rotation axis for
    angles within ~2 eps of pi. ``atan2(|v|, w)`` is smooth there.
    """
    # q and -q are the same rotation: take the one with w >= 0.
    sign = jnp.where(wxyz[..., :1] < 0.0, -1.0, 1.0)
    w, v = sign[..., 0] * wxyz[..., 0], sign * wxyz[..., 1:]
    norm_sq = jnp.sum(v**2, axis=-1)
    use_taylor = norm_sq < get_epsilon(norm_sq.dtype)
    norm_safe = jnp.sqrt(jnp.where(use_taylor, 1.0, norm_sq))
    w_safe = jnp.where(use_taylor, w, 1.0)
    factor = jnp.where(
        use_taylor,
        2.0 / w_safe - 2.0 / 3.0 * norm_sq / w_safe**3,
        2.0 * jnp.arctan2(norm_safe, w) / norm_safe,
    )
    return factor[..., None] * v


def _w_matrix(sigma: jax.Array, omega: jax.Array) -> jax.Array:
    theta_sq = jnp.sum(omega**2, axis=-1)
    a, b, c = _w_coefficients(sigma, theta_sq)
    k = _skew(omega)
    eye = jnp.eye(3, dtype=omega.dtype)
    return a[..., None, None] * eye + b[..., None, None] * k + c[..., None, None] * (k @ k)


def _solve3(m: jax.Array, v: jax.Array) -> jax.Array:
    """Solve ``m x = v`` for 3x3 ``m`` by the adjugate (elementwise, vmap-friendly)."""
    c0 = jnp.cross(m[..., :, 1], m[..., :, 2])
    c1 = jnp.cross(m[..., :, 2], m[..., :, 0])
    c2 = jnp.cross(m[..., :, 0], m[..., :, 1])
    det = jnp.sum(m[..., :, 0] * c0, axis=-1)
    x = jnp.stack(
        [jnp.sum(c0 * v, -1), jnp.sum(c1 * v, -1), jnp.sum(c2 * v, -1)], axis=-1
    )
    return x / det[..., None]


# --- the group ---------------------------------------------------------------


@register_lie_group(matrix_dim=4, parameters_dim=8, tangent_dim=7, space_dim=3)
@jdc.pytree_dataclass
class Sim3(MatrixLieGroup):
    """Similarity transform in 3D; batch axes broadcast as in numpy.

    Parameters are ``(qw, qx, qy, qz, x, y, z, log_s)``; tangent is
    ``(rho, omega, sigma)``. See the module docstring for the convention.
    """

    wxyz_xyz_logs: jax.Array
    """Internal parameters, shape ``(*, 8)``."""

    @override
    def __repr__(self) -> str:
        p = jnp.round(self.wxyz_xyz_logs, 5)
        return (
            f"{self.__class__.__name__}(wxyz={p[..., :4]}, xyz={p[..., 4:7]}, "
            f"scale={jnp.exp(p[..., 7])})"
        )

    # Construction and access.

    @classmethod
    def from_rotation_translation_scale(
        cls, rotation: SO3, translation: jax.Array, scale: jax.Array | float = 1.0
    ) -> "Sim3":
        """From an ``SO3``, a translation ``(*, 3)`` and a positive scale ``(*,)``."""
        translation = jnp.asarray(translation)
        log_s = jnp.log(jnp.asarray(scale, dtype=translation.dtype))[..., None]
        rotation, translation, log_s = broadcast_leading_axes(
            (rotation, translation, log_s)
        )
        return Sim3(
            wxyz_xyz_logs=jnp.concatenate([rotation.wxyz, translation, log_s], axis=-1)
        )

    @classmethod
    def from_rotation_translation_log_scale(
        cls, rotation: SO3, translation: jax.Array, log_scale: jax.Array | float = 0.0
    ) -> "Sim3":
        """From an ``SO3``, a translation ``(*, 3)`` and the log of the scale ``(*,)``."""
        translation = jnp.asarray(translation)
        log_s = jnp.asarray(log_scale, dtype=translation.dtype)[..., None]
        rotation, translation, log_s = broadcast_leading_axes(
            (rotation, translation, log_s)
        )
        return Sim3(
            wxyz_xyz_logs=jnp.concatenate([rotation.wxyz, translation, log_s], axis=-1)
        )

    def rotation(self) -> SO3:
        return SO3(wxyz=self.wxyz_xyz_logs[..., :4])

    def translation(self) -> jax.Array:
        return self.wxyz_xyz_logs[..., 4:7]

    def log_scale(self) -> jax.Array:
        return self.wxyz_xyz_logs[..., 7]

    def scale(self) -> jax.Array:
        return jnp.exp(self.wxyz_xyz_logs[..., 7])

    # MatrixLieGroup interface.

    @classmethod
    @override
    def identity(cls, batch_axes: jdc.Static[Tuple[int, ...]] = ()) -> "Sim3":
        return Sim3(
            wxyz_xyz_logs=jnp.broadcast_to(
                jnp.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), (*batch_axes, 8)
            )
        )

    @classmethod
    @override
    def from_matrix(cls, matrix: jax.Array) -> "Sim3":
        """From ``[[s R, t], [0, 1]]``, shape ``(*, 4, 4)``."""
        matrix = jnp.asarray(matrix)
        assert matrix.shape[-2:] == (4, 4)
        sr = matrix[..., :3, :3]
        det = jnp.linalg.det(sr)
        log_s = jnp.log(det) / 3.0
        rot = sr / jnp.exp(log_s)[..., None, None]
        return Sim3.from_rotation_translation_log_scale(
            SO3.from_matrix(rot), matrix[..., :3, 3], log_s
        )

    @override
    def as_matrix(self) -> jax.Array:
        sr = self.rotation().as_matrix() * self.scale()[..., None, None]
        top = jnp.concatenate([sr, self.translation()[..., None]], axis=-1)
        bottom = jnp.broadcast_to(
            jnp.array([0.0, 0.0, 0.0, 1.0], dtype=sr.dtype), (*top.shape[:-2], 1, 4)
        )
        return jnp.concatenate([top, bottom], axis=-2)

    @override
    def parameters(self) -> jax.Array:
        return self.wxyz_xyz_logs

    @override
    def apply(self, target: jax.Array) -> jax.Array:
        """``s R p + t`` for points ``(*, 3)``."""
        assert target.shape[-1:] == (3,)
        self, target = broadcast_leading_axes((self, target))
        return (
            self.scale()[..., None] * _rotate(self.rotation().wxyz, target)
            + self.translation()
        )

    @override
    def multiply(self, other: "Sim3") -> "Sim3":
        self, other = broadcast_leading_axes((self, other))
        rot = self.rotation() @ other.rotation()
        trans = (
            self.scale()[..., None] * _rotate(self.rotation().wxyz, other.translation())
            + self.translation()
        )
        return Sim3.from_rotation_translation_log_scale(
            rot, trans, self.log_scale() + other.log_scale()
        )

    @classmethod
    @override
    def exp(cls, tangent: jax.Array) -> "Sim3":
        tangent = jnp.asarray(tangent)
        assert tangent.shape[-1:] == (7,)
        rho, omega, sigma = tangent[..., :3], tangent[..., 3:6], tangent[..., 6]
        rot = SO3.exp(omega)
        w = _w_matrix(sigma, omega)
        trans = jnp.einsum("...ij,...j->...i", w, rho)
        return Sim3.from_rotation_translation_log_scale(rot, trans, sigma)

    @override
    def log(self) -> jax.Array:
        omega = _so3_log(self.rotation().wxyz)
        sigma = self.log_scale()
        w = _w_matrix(sigma, omega)
        rho = _solve3(w, self.translation())
        return jnp.concatenate([rho, omega, sigma[..., None]], axis=-1)

    @override
    def adjoint(self) -> jax.Array:
        """7x7 adjoint, so that ``T @ exp(x) == exp(adjoint(T) @ x) @ T``."""
        rot = self.rotation().as_matrix()
        t = self.translation()
        s = self.scale()
        batch = rot.shape[:-2]
        zeros31 = jnp.zeros((*batch, 3, 1), dtype=rot.dtype)
        zeros33 = jnp.zeros((*batch, 3, 3), dtype=rot.dtype)
        row0 = jnp.concatenate(
            [s[..., None, None] * rot, _skew(t) @ rot, -t[..., None]], axis=-1
        )
        row1 = jnp.concatenate([zeros33, rot, zeros31], axis=-1)
        row2 = jnp.broadcast_to(
            jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], dtype=rot.dtype),
            (*batch, 1, 7),
        )
        return jnp.concatenate([row0, row1, row2], axis=-2)

    @override
    def inverse(self) -> "Sim3":
        rot_inv = self.rotation().inverse()
        inv_s = jnp.exp(-self.log_scale())
        trans = -inv_s[..., None] * _rotate(rot_inv.wxyz, self.translation())
        return Sim3.from_rotation_translation_log_scale(
            rot_inv, trans, -self.log_scale()
        )

    @override
    def normalize(self) -> "Sim3":
        return Sim3.from_rotation_translation_log_scale(
            self.rotation().normalize(), self.translation(), self.log_scale()
        )

    @override
    def jlog(self) -> jax.Array:
        """``d log(T exp(d)) / d d`` at ``d = 0`` (the inverse right Jacobian), ``(*, 7, 7)``."""
        params = self.wxyz_xyz_logs
        batch = params.shape[:-1]
        flat = params.reshape((-1, 8))

        def one(p: jax.Array) -> jax.Array:
            t = Sim3(wxyz_xyz_logs=p)
            return jax.jacfwd(lambda d: (t @ Sim3.exp(d)).log())(
                jnp.zeros(7, dtype=p.dtype)
            )

        return jax.vmap(one)(flat).reshape((*batch, 7, 7))

    @classmethod
    @override
    def sample_uniform(
        cls, key: jax.Array, batch_axes: jdc.Static[Tuple[int, ...]] = ()
    ) -> "Sim3":
        """Uniform rotation, translation in ``[-1, 1]^3``, log-scale in ``[-1, 1]``."""
        k0, k1, k2 = jax.random.split(key, 3)
        return Sim3.from_rotation_translation_log_scale(
            SO3.sample_uniform(k0, batch_axes=batch_axes),
            jax.random.uniform(k1, (*batch_axes, 3), minval=-1.0, maxval=1.0),
            jax.random.uniform(k2, batch_axes, minval=-1.0, maxval=1.0),
        )

