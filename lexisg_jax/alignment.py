"""Closed-form point-set alignment (Umeyama 1991), batched and weighted."""

from __future__ import annotations

from functools import partial

import jax
from jax import numpy as jnp
from jaxlie import SO3

from .errors import field_error
from .sim3 import Sim3

__all__ = ["umeyama"]


@partial(jax.jit, static_argnames=("with_scale",))
def umeyama(
    src: jax.Array,
    dst: jax.Array,
    weights: jax.Array | None = None,
    with_scale: bool = True,
) -> Sim3:
    """The ``Sim3`` (or ``SE3`` as a ``Sim3`` with unit scale) minimising
    ``sum_n w_n |dst_n - (s R src_n + t)|^2``.

    Args:
        src: points ``(*, N, 3)`` to be moved (the estimate).
        dst: points ``(*, N, 3)`` to be matched (the reference).
        weights: non-negative ``(*, N)``; a zero weight is a mask: such points may
            hold any values (even inf or nan) without changing the result or its
            gradients. Defaults to ones. The total weight must be positive and the
            weighted ``src`` points must not all coincide (else the scale is nan).
        with_scale: estimate the scale (Sim(3)); otherwise fix it to one (SE(3)).

    Raises:
        LexisgError: ``src``/``dst``/``weights`` of the wrong shape (checked at
        trace time). Values are not checked (this runs under jit).

    Returns:
        ``Sim3`` with batch axes ``*``, such that ``T @ src ~= dst``. The scale is
        ``tr(D S) / sigma_src^2`` as in Umeyama's paper and in evo.
    """
    src = jnp.asarray(src)
    dst = jnp.asarray(dst)
    # Shapes are static, so these checks run at trace time (also under jit).
    for name, pts in (("src", src), ("dst", dst)):
        if pts.ndim < 2 or pts.shape[-1] != 3:
            raise field_error(name, None, f"expected shape (*, N, 3), got {pts.shape}")
    if src.shape[-2] != dst.shape[-2]:
        raise field_error(
            "dst", None, f"{dst.shape[-2]} points where src has {src.shape[-2]}"
        )
    if weights is not None and (
        jnp.ndim(weights) < 1 or jnp.shape(weights)[-1] != src.shape[-2]
    ):
        raise field_error(
            "weights", None, f"expected shape (*, {src.shape[-2]}), got {jnp.shape(weights)}"
        )
    if weights is None:
        weights = jnp.ones(src.shape[:-1], dtype=src.dtype)
    w = jnp.asarray(weights, dtype=src.dtype)
    # Masked points (weight zero, or not a positive number) must not touch the
    # result: zero them before any product, since 0 * inf or 0 * nan is nan
    # and 0 * 1e200**2 overflows to nan as well.
    keep = w > 0
    w = jnp.where(keep, w, 0.0)
    src = jnp.where(keep[..., None], src, 0.0)
    dst = jnp.where(keep[..., None], dst, 0.0)
    w_sum = jnp.sum(w, axis=-1)
    wn = w / w_sum[..., None]
    mu_x = jnp.einsum("...n,...ni->...i", wn, src)
    mu_y = jnp.einsum("...n,...ni->...i", wn, dst)
    xc = src - mu_x[..., None, :]
    yc = dst - mu_y[..., None, :]
    var_x = jnp.einsum("...n,...ni,...ni->...", wn, xc, xc)
    cov = jnp.einsum("...n,...ni,...nj->...ij", wn, yc, xc)
    u, d, vt = jnp.linalg.svd(cov)
    sign = jnp.sign(jnp.linalg.det(u) * jnp.linalg.det(vt))
    sign = jnp.where(sign == 0, 1.0, sign)
    s_diag = jnp.concatenate(
        [jnp.ones((*sign.shape, 2), dtype=src.dtype), sign[..., None]], axis=-1
    )
    rot = jnp.einsum("...ij,...j,...jk->...ik", u, s_diag, vt)
    if with_scale:
        scale = jnp.sum(d * s_diag, axis=-1) / var_x
    else:
        scale = jnp.ones_like(var_x)
    trans = mu_y - scale[..., None] * jnp.einsum("...ij,...j->...i", rot, mu_x)
    return Sim3.from_rotation_translation_scale(SO3.from_matrix(rot), trans, scale)
