"""Robust losses on the squared whitened residual norm, for iterative reweighting.

Each loss is a function ``rho(s)`` of ``s = |S r|^2`` with ``rho(s) ~= s`` near zero;
an edge costs ``0.5 rho(s)``, and iterative reweighting uses the weight
``w = rho'(s)`` on the whitened residual and Jacobian. The conventions equal
GTSAM's ``noiseModel.mEstimator.Huber`` / ``Cauchy`` with threshold ``k``:
Huber ``0.5 x^2`` for ``|x| <= k`` and ``k |x| - k^2 / 2`` beyond; Cauchy
``0.5 k^2 log(1 + x^2 / k^2)``.
"""

from __future__ import annotations

import jax
from jax import numpy as jnp

__all__ = ["robust_rho", "robust_weight"]


def robust_rho(s: jax.Array, loss: str | None, k: float) -> jax.Array:
    """``rho(s)`` for squared norms ``s >= 0``."""
    if loss is None:
        return s
    if loss == "huber":
        inside = s <= k * k
        root = jnp.sqrt(jnp.where(inside, k * k, s))
        return jnp.where(inside, s, 2.0 * k * root - k * k)
    if loss == "cauchy":
        return k * k * jnp.log1p(s / (k * k))
    raise ValueError(f"unknown robust loss {loss!r}")


def robust_weight(s: jax.Array, loss: str | None, k: float) -> jax.Array:
    """``rho'(s)``, the reweighting factor (1 without a robust loss)."""
    if loss is None:
        return jnp.ones_like(s)
    if loss == "huber":
        inside = s <= k * k
        root = jnp.sqrt(jnp.where(inside, k * k, s))
        return jnp.where(inside, 1.0, k / root)
    if loss == "cauchy":
        return 1.0 / (1.0 + s / (k * k))
    raise ValueError(f"unknown robust loss {loss!r}")

