"""Square-root information matrices for room edges (isotropic, or from an information matrix)."""

from __future__ import annotations

from typing import Any

import jax
import numpy as onp

from ..errors import field_error
from ..field_checks import check_finite, check_positive

from .pytree import to_device


def isotropic_sqrt_info(sigma_t: float, sigma_r: float, sigma_s: float) -> jax.Array:
    """``diag(1/sigma_t (x3), 1/sigma_r (x3), 1/sigma_s)``: metres, radians, log-scale.

    Raises LexisgError for a non-positive or non-finite sigma.
    """

    for name, value in (("sigma_t", sigma_t), ("sigma_r", sigma_r), ("sigma_s", sigma_s)):
        check_positive(value, name)
    diag = [1.0 / sigma_t] * 3 + [1.0 / sigma_r] * 3 + [1.0 / sigma_s]
    return to_device(onp.diag(diag), float)


def sqrt_info_from_information(omega: Any) -> jax.Array:
    """Upper-triangular ``S`` with ``S^T S = omega`` for ``(*, k, k)`` information.

    Raises LexisgError if ``omega`` is not finite, not symmetric (relative 1e-9) or not
    positive definite.
    """

    om = check_finite(onp.asarray(omega, dtype=onp.float64), "information")
    if om.ndim < 2 or om.shape[-1] != om.shape[-2]:
        raise field_error("information", None, f"wrong shape {om.shape}, expected (*, k, k)")
    scale = onp.maximum(onp.abs(om).max(axis=(-2, -1), keepdims=True), 1e-300)
    asym = onp.abs(om - onp.swapaxes(om, -1, -2)) > 1e-9 * scale
    if asym.any():
        idx = ", ".join(str(int(v)) for v in onp.argwhere(asym)[0])
        raise field_error("information", idx, "not symmetric")
    sym = 0.5 * (om + onp.swapaxes(om, -1, -2))
    flat = sym.reshape(-1, *sym.shape[-2:])
    lower = onp.empty_like(flat)
    for k, m in enumerate(flat):
        try:
            lower[k] = onp.linalg.cholesky(m)
        except onp.linalg.LinAlgError:
            lower[k] = onp.nan
        if not onp.all(onp.diag(lower[k]) > 0):
            idx = None if sym.ndim == 2 else ", ".join(
                str(int(v)) for v in onp.unravel_index(k, sym.shape[:-2])
            )
            raise field_error("information", idx, "not positive definite")
    lower = lower.reshape(sym.shape)
    return to_device(onp.swapaxes(lower, -1, -2), float)
