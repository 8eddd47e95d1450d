"""Newton and Gauss-Newton refinement on SE-Sync's objective ``f`` (used by
:func:`~lexisg_jax.optim.certificate.certify` to move an answer to the critical point of
``f`` in its basin before verifying it).

``f(R, t) = sum_e kappa_e ||R_j - R_i R~_e||_F^2 + tau_e ||t_j - t_i - R_i t~_e||^2``
(:mod:`.certificate` defines the weights); the edge data ``d`` is its ``_Edges``.
"""

from __future__ import annotations

import jax
import jaxlie
import numpy as onp
from jax import numpy as jnp

from . import sparse_cholesky

__all__ = ["sesync_objective"]


@jax.jit
def sesync_objective(rot, trans, d) -> jax.Array:
    """SE-Sync's ``f`` at rotations ``(n, 3, 3)`` and translations ``(n, 3)``."""
    i, j = d.i, d.j
    er = rot[j] - rot[i] @ d.rz
    et = trans[j] - trans[i] - jnp.einsum("eab,eb->ea", rot[i], d.tz)
    return jnp.sum(d.kappa * jnp.sum(er ** 2, axis=(1, 2))) + jnp.sum(d.tau * jnp.sum(et ** 2, -1))


# --- Gauss-Newton on f -----------------------------------------------------------------


_GENERATORS = onp.stack([onp.cross(onp.eye(3)[k], -onp.eye(3)) for k in range(3)])
"""``[e_k]x`` for ``k = 0, 1, 2`` (``[w]x v = w x v``)."""


def _gn_system(rot, trans, d):
    """Gauss-Newton blocks of ``f`` in ``(dt, omega)`` per node (``R <- R Exp(omega)``,
    ``t <- t + dt``): residuals ``(sqrt(kappa) vec(R_j - R_i R~), sqrt(tau) (t_j - t_i -
    R_i t~))`` and their Jacobians in closed form."""
    dt = rot.dtype
    gk = jnp.asarray(_GENERATORS, dt)
    ri, rj = rot[d.i], rot[d.j]
    sk, st = jnp.sqrt(d.kappa)[:, None, None], jnp.sqrt(d.tau)[:, None, None]
    e = d.i.shape[0]
    res = jnp.concatenate([
        sk[:, :, 0] * (rj - ri @ d.rz).reshape(e, 9),
        st[:, :, 0] * (trans[d.j] - trans[d.i] - jnp.einsum("eab,eb->ea", ri, d.tz))], -1)
    # d vec(R_i Exp(w) R~) / dw_k = vec(R_i G_k R~); d (R_i Exp(w) t~) / dw_k = R_i G_k t~
    dri = jnp.einsum("eab,kbc,ecd->eadk", ri, gk, d.rz).reshape(e, 9, 3)
    drj = jnp.einsum("eab,kbc->eack", rj, gk).reshape(e, 9, 3)
    dti = jnp.einsum("eab,kbc,ec->eak", ri, gk, d.tz)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dt), (e, 3, 3))
    zero = jnp.zeros((e, 9, 3), dt)
    ja = jnp.concatenate([jnp.concatenate([zero, -sk * dri], -1),
                          jnp.concatenate([-st * eye, -st * dti], -1)], 1)
    jb = jnp.concatenate([jnp.concatenate([zero, sk * drj], -1),
                          jnp.concatenate([st * eye, jnp.zeros((e, 3, 3), dt)], -1)], 1)
    hii = jnp.einsum("eki,ekj->eij", ja, ja)
    hjj = jnp.einsum("eki,ekj->eij", jb, jb)
    hij = jnp.einsum("eki,ekj->eij", ja, jb)
    n = rot.shape[0]
    g = jax.ops.segment_sum(jnp.einsum("eki,ek->ei", ja, res), d.i, n) + jax.ops.segment_sum(
        jnp.einsum("eki,ek->ei", jb, res), d.j, n)
    diag = jax.ops.segment_sum(hii, d.i, n) + jax.ops.segment_sum(hjj, d.j, n)
    return diag, hij, g


def _dense_solve(diag, hij, rhs, i, j, fixed):
    """Solve the block system (blocks ``b x b``) densely; ``fixed`` nodes get 0."""
    n, b = rhs.shape
    keep = (~fixed).astype(diag.dtype)
    fe = (keep[i] * keep[j])[:, None, None]
    eye = jnp.eye(b, dtype=diag.dtype)
    diag = jnp.where(fixed[:, None, None], eye, diag)
    h = jnp.zeros((n, b, n, b), diag.dtype)
    h = h.at[jnp.arange(n), :, jnp.arange(n), :].add(diag)
    h = h.at[i, :, j, :].add(hij * fe)
    h = h.at[j, :, i, :].add(jnp.swapaxes(hij * fe, -1, -2))
    h = h.reshape(n * b, n * b)
    x = jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(h), True),
                                   jnp.where(fixed[:, None], 0.0, rhs).reshape(-1))
    return jnp.where(fixed[:, None], 0.0, x.reshape(n, b))


_SYM_PRODUCTS = 0.5 * (onp.einsum("aij,bjk->abik", _GENERATORS, _GENERATORS)
                       + onp.einsum("bij,ajk->abik", _GENERATORS, _GENERATORS))
"""``(G_a G_b + G_b G_a) / 2``: ``d^2 R Exp(w) / dw_a dw_b = R (G_a G_b + G_b G_a) / 2``."""


def _second_order_blocks(rot, trans, d):
    """The residual-curvature term Gauss-Newton drops, ``(n, 3, 3)`` per node's rotation
    block: ``0.5 <df/dR_i, R_i (G_a G_b + G_b G_a) / 2>`` (the residuals are linear in
    ``R`` and ``t``, so this is the whole of it, and it is block diagonal). With it the
    step is Newton's on ``f`` (quadratic convergence; Gauss-Newton converges only
    linearly on ``f``'s large residuals: 73 steps from GTSAM's sphere2500 answer)."""
    gr = jax.grad(sesync_objective)(rot, trans, d)
    return 0.5 * jnp.einsum("ncd,nce,abed->nab", gr, rot, jnp.asarray(_SYM_PRODUCTS, rot.dtype))


@jax.jit
def _gn_step(rot, trans, lam, rotations_free, d, plan, newton=0.0):
    """One damped Gauss-Newton step on ``f``, or Newton's (``newton = 1``: with
    :func:`_second_order_blocks`); ``rotations_free = 0``: the exact minimiser over the
    translations alone (``f`` is quadratic in them)."""
    diag, hij, g = _gn_system(rot, trans, d)
    diag = diag.at[:, 3:, 3:].add(newton * rotations_free * _second_order_blocks(rot, trans, d))
    n = rot.shape[0]
    dt = diag.dtype
    keep = jnp.ones(6, dt).at[3:].set(rotations_free)
    diag = diag * keep[:, None] * keep[None, :] + jnp.diag(1.0 - keep)
    hij = hij * keep[:, None] * keep[None, :]
    g = g * keep
    diag = diag + lam * jnp.eye(6, dtype=dt) * jnp.maximum(
        jnp.diagonal(diag, axis1=-2, axis2=-1)[..., None], 1e-12)
    fixed = jnp.arange(n) == d.anchor
    if plan is None:
        dx = _dense_solve(diag, hij, -g, d.i, d.j, fixed)
    else:
        dx = sparse_cholesky.solve(plan, sparse_cholesky.factor(plan, diag, hij), -g)
        dx = jnp.where(fixed[:, None], 0.0, dx)
    rot2 = rot @ jax.vmap(lambda w: jaxlie.SO3.exp(w).as_matrix())(dx[:, 3:] * keep[3:])
    trans2 = trans + dx[:, :3]
    return rot2, trans2, sesync_objective(rot2, trans2, d), jnp.max(jnp.abs(g))


def _optimal_translations(rot, trans, d, plan):
    """The translations minimising ``f`` at fixed rotations."""
    zero = jnp.zeros((), rot.dtype)
    return _gn_step(rot, trans, zero, zero, d, plan)[1]


def _refine(rot, trans, data, plan, gtol: float, max_steps: int = 100):
    """Damped Newton on ``f`` until its gradient is below ``gtol`` (or no step decreases
    ``f``). Newton's damping ``lam_n`` grows by 10 after each failed Newton step (an
    indefinite Hessian near a saddle: enough damping makes it definite and the step
    then leaves along the negative curvature), and that iteration takes the
    Gauss-Newton step of damping ``lam_g`` instead (always a descent direction).
    Returns the point, the number of accepted steps and whether it is critical."""
    f = float(sesync_objective(rot, trans, data))
    lams, steps, critical = [1e-9, 1e-9], 0, False
    one = jnp.ones((), rot.dtype)
    for _ in range(max_steps):
        accepted = None
        for k, newton in ((0, 1.0), (1, 0.0)):
            rot2, trans2, f2, g = _gn_step(rot, trans, jnp.full((), lams[k], rot.dtype), one,
                                           data, plan, jnp.full((), newton, rot.dtype))
            f2 = float(f2)
            if float(g) <= gtol:
                return rot, trans, steps, True
            if onp.isfinite(f2) and f2 <= f:
                accepted = k
                break
            lams[k] *= 10.0 if k == 0 else 100.0
        if accepted is not None:
            stalled = f - f2 <= 1e-15 * max(f, 1e-300)
            rot, trans, f, steps = rot2, trans2, f2, steps + 1
            lams[accepted] = max(lams[accepted] / 10.0, 1e-12)
            if stalled:  # no decrease left in float64: a critical point to rounding
                critical = float(g) <= 1e3 * gtol
                break
        elif lams[1] > 1e6:
            break
    return rot, trans, steps, critical
