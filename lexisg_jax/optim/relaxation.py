"""The value of SE-Sync's semidefinite relaxation by the Riemannian staircase.

SE-Sync's rotation problem ``f* = min tr(Q R^T R)`` over ``R = [R_1 .. R_n]``,
``R_i in SO(3)``, relaxes to the SDP ``f_SDP = min tr(Q Z)`` over ``Z >= 0`` with
diagonal blocks ``Z_ii = I_3``; ``f_SDP <= f*``. Burer-Monteiro: ``Z = Y^T Y`` with
``Y = [Y_1 .. Y_n]``, ``Y_i`` an ``r x 3`` matrix with orthonormal columns (a point of the
Stiefel manifold ``St(3, r)``), and ``F(Y) = tr(Q Y^T Y)`` is minimised for ``r = 3, 4,
..`` in turn (Boumal's Riemannian staircase as SE-Sync runs it, IJRR 2019 section 4):

* at each rank a Riemannian trust-region method with truncated conjugate gradients
  (Absil, Baker & Gallivan) runs to a critical point: Euclidean gradient ``2 Y Q``,
  Riemannian gradient its projection onto the tangent space (per block ``V - Y_i
  Sym(Y_i^T V)``), Riemannian Hessian ``Hess F(Y)[V] = 2 Proj(V S(Y))``, retraction by
  the polar factor of each block;
* ``S(Y) = Q - Lambda(Y)`` with ``Lambda(Y) = SymBlockDiag(Y^T Y Q)``. If ``S(Y) >=
  -eta I`` the critical point solves the SDP (``Z = Y^T Y`` with the dual certificate
  ``Lambda``): ``F(Y)`` is ``f_SDP``;
* otherwise ``Y`` is lifted to rank ``r + 1`` with a zero row and moved along ``e_(r+1)
  v^T``, ``v`` the eigenvector of ``S``'s most negative eigenvalue (a direction of
  negative curvature, second-order decrease ``alpha^2 lambda_min``), the step halved
  until ``F`` decreases, and the next rank starts there.

What is proven. For every block-diagonal symmetric ``Lambda`` and every feasible
``Z``: ``tr(Q Z) = tr((Q - Lambda) Z) + tr(Lambda) >= tr(Lambda) + 3n min(0,
lambda_min(Q - Lambda))``, because ``tr(Z) = 3n``. With ``Lambda = Lambda(Y)``,
``tr(Lambda(Y)) = F(Y)`` for any ``Y`` (trace of the diagonal blocks of ``Y^T Y Q``),
so ``F(Y) + 3n min(0, lambda_min(S(Y)))`` is a lower bound on ``f_SDP``, hence on
``f*``, at any ``Y``, critical or not; the staircase reports the largest such bound
over its ranks, which equals ``F(Y)`` to within ``3n eta`` when the last rank ends with
``S(Y) >= -eta I``. The eigenvalue comes from a dense ``eigh`` (exact to rounding), so
``Q`` is formed densely: :func:`~lexisg_jax.optim.certify` runs the staircase on graphs
of up to 400 live nodes.

All iterations run in one jitted program per graph size: ``Y`` is held at the largest
rank with the rows above the current rank zero and their gradient masked (the polar
retraction keeps zero rows zero), so the rank is an argument, not a shape.
"""

from __future__ import annotations

from functools import partial
from types import SimpleNamespace

import jax
import numpy as onp
from jax import lax
from jax import numpy as jnp


def _sym(a):
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _blocks(y):
    """``(p, 3n)`` -> ``(n, p, 3)``."""
    p = y.shape[0]
    return jnp.transpose(y.reshape(p, -1, 3), (1, 0, 2))


def _unblocks(b):
    """``(n, p, 3)`` -> ``(p, 3n)``."""
    return jnp.transpose(b, (1, 0, 2)).reshape(b.shape[1], -1)


def _lambda(y, yq):
    """``SymBlockDiag(Y^T Y Q)`` as ``(n, 3, 3)`` blocks."""
    return _sym(jnp.einsum("npa,npb->nab", _blocks(y), _blocks(yq)))


def _proj(y, v):
    """Projection of ``v`` onto the tangent space of the product of Stiefel manifolds."""
    yb, vb = _blocks(y), _blocks(v)
    return _unblocks(vb - yb @ _sym(jnp.einsum("npa,npb->nab", yb, vb)))


def _retract(y, v):
    """Polar retraction, block by block (zero rows of ``y + v`` stay zero)."""
    u, _, vt = jnp.linalg.svd(_blocks(y + v), full_matrices=False)
    return _unblocks(u @ vt)


def _inner(a, b):
    return jnp.sum(a * b)


@partial(jax.jit, static_argnames=("max_outer", "max_inner"))
def _rtr(q, y, row_mask, gtol, max_outer: int = 500, max_inner: int = 200):
    """Riemannian trust region with truncated CG (Steihaug-Toint) on ``F(Y) = tr(Q Y^T
    Y)``, rows outside ``row_mask`` held at zero. Returns ``Y``, its ``F``, the gradient
    norm and the number of outer iterations."""
    mask = row_mask.astype(q.dtype)[:, None]
    delta_max = jnp.sqrt(3.0 * (y.shape[1] // 3)).astype(q.dtype)  # ||Y||_F

    def fval(y):
        return _inner(y, y @ q)

    def grad(y):
        return _proj(y, 2.0 * (y @ q) * mask)

    def hess(y, lam, v):
        return _proj(y, 2.0 * (v @ q - _unblocks(_blocks(v) @ lam)) * mask)

    def tcg(y, g, delta):
        lam = _lambda(y, y @ q)
        r0 = jnp.sqrt(_inner(g, g))
        stop_r = r0 * jnp.minimum(r0, 0.1)

        def cond(s):
            return ~s["done"] & (s["k"] < max_inner)

        def body(s):
            eta, r, d, he = s["eta"], s["r"], s["d"], s["he"]
            hd = hess(y, lam, d)
            kappa = _inner(d, hd)
            rr = _inner(r, r)
            alpha = rr / jnp.where(kappa > 0, kappa, 1.0)
            eta_new = eta + alpha * d
            outside = (kappa <= 0) | (_inner(eta_new, eta_new) >= delta ** 2)
            # the step to the boundary along d: ||eta + tau d|| = delta
            ed, dd, ee = _inner(eta, d), _inner(d, d), _inner(eta, eta)
            tau = (-ed + jnp.sqrt(jnp.maximum(ed ** 2 + dd * (delta ** 2 - ee), 0.0))) / dd
            r_new = r + alpha * hd
            rr_new = _inner(r_new, r_new)
            return dict(eta=jnp.where(outside, eta + tau * d, eta_new),
                        he=he + jnp.where(outside, tau, alpha) * hd,
                        r=jnp.where(outside, r, r_new),
                        d=jnp.where(outside, d, -r_new + (rr_new / rr) * d),
                        k=s["k"] + 1, done=outside | (jnp.sqrt(rr_new) <= stop_r))

        s = lax.while_loop(cond, body, dict(eta=jnp.zeros_like(g), he=jnp.zeros_like(g), r=g,
                                            d=-g, k=jnp.zeros((), jnp.int32),
                                            done=jnp.zeros((), bool)))
        eta = s["eta"]  # the model's value, H eta carried along the CG steps
        return eta, _inner(g, eta) + 0.5 * _inner(eta, s["he"])

    def cond(s):
        return (s["gnorm"] > gtol) & (s["k"] < max_outer)

    def body(s):
        eta, model = tcg(s["y"], s["g"], s["delta"])
        y2 = _retract(s["y"], eta)
        f2 = fval(y2)
        rho = (f2 - s["f"]) / jnp.where(model < 0, model, -1.0)
        norm_eta = jnp.sqrt(_inner(eta, eta))
        delta = jnp.where(rho < 0.25, 0.25 * s["delta"],
                          jnp.where((rho > 0.75) & (norm_eta >= 0.99 * s["delta"]),
                                    jnp.minimum(2.0 * s["delta"], delta_max), s["delta"]))
        accept = (rho > 0.1) & jnp.isfinite(f2) & (model < 0)
        y = jnp.where(accept, y2, s["y"])
        g = jnp.where(accept, grad(y2), s["g"])
        # a radius at rounding level: no model decrease left to find
        stuck = delta < 1e-13 * delta_max
        return dict(y=y, f=jnp.where(accept, f2, s["f"]), g=g,
                    gnorm=jnp.where(stuck, 0.0, jnp.sqrt(_inner(g, g))), delta=delta,
                    k=s["k"] + 1)

    g0 = grad(y)
    s = lax.while_loop(cond, body, dict(y=y, f=fval(y), g=g0, gnorm=jnp.sqrt(_inner(g0, g0)),
                                        delta=delta_max / 8.0, k=jnp.zeros((), jnp.int32)))
    g = grad(s["y"])
    return s["y"], s["f"], jnp.sqrt(_inner(g, g)), s["k"]


@jax.jit
def _fval(q, y):
    return _inner(y, y @ q)


@jax.jit
def certificate_eigh(q, lam):
    """Eigenvalues (ascending) and unit eigenvectors (columns) of the certificate matrix
    ``S = Q - Lambda`` with ``Lambda`` block-diagonal, blocks ``lam`` ``(n, 3, 3)``:
    the dense test of :func:`~lexisg_jax.optim.certify` and of each rank here."""
    n = lam.shape[0]
    blk = jnp.zeros((n, 3, n, 3), q.dtype).at[jnp.arange(n), :, jnp.arange(n), :].set(lam)
    return jnp.linalg.eigh(q - blk.reshape(3 * n, 3 * n))


@jax.jit
def _min_eig(q, y):
    """Smallest eigenvalue of ``S(Y) = Q - Lambda(Y)`` and its unit eigenvector."""
    evals, evecs = certificate_eigh(q, _lambda(y, y @ q))
    return evals[0], evecs[:, 0]


_retract_jit = jax.jit(_retract)


def staircase(q, rot, eta: float, gtol: float, max_rank: int = 10, start=None):
    """The Riemannian staircase (module docstring) on the dense ``Q`` ``(3n, 3n)`` from
    the rank-3 point ``rot`` ``(n, 3, 3)`` (``Y_i = R_i``), ranks ``3 .. max_rank``.

    ``start``: ``(min_eigenvalue, eigenvector)`` of ``S`` at ``rot`` where already known
    (:func:`~lexisg_jax.optim.certify` has them): used at rank 3 when the trust region
    leaves ``rot`` where it is (a critical point), instead of a second ``eigh``.

    Returns a namespace: ``y`` (the last rank's point, ``(max_rank, 3n)``, rows from
    ``rank`` on zero), ``value`` (``F`` at the last rank's critical point),
    ``bound`` (the proven lower bound on ``f_SDP``, the largest over the ranks),
    ``rank`` (the last rank), ``certified`` (``S(Y) >= -eta I`` there: ``value`` is the
    SDP optimum), ``min_eigenvalue`` (of ``S`` at the last rank), ``gradient_norm`` and
    ``iterations`` (trust-region iterations, all ranks)."""
    n = rot.shape[0]
    dt = q.dtype
    p = max_rank
    y = jnp.zeros((p, 3 * n), dt).at[:3].set(jnp.transpose(rot, (1, 0, 2)).reshape(3, 3 * n))
    rows = onp.arange(p)
    gtol = jnp.asarray(gtol, dt)
    best, iters = -onp.inf, 0
    for r in range(3, p + 1):
        y, f, gnorm, k = _rtr(q, y, jnp.asarray(rows < r), gtol)
        iters += int(k)
        lmin, v = start if (r == 3 and start is not None and int(k) == 0) else _min_eig(q, y)
        f, lmin = float(f), float(lmin)
        best = max(best, f + 3 * n * min(0.0, lmin))
        certified = lmin >= -eta
        if certified or r == p:
            break
        # saddle escape: one more row, along e_r v^T (tangent at the lifted point)
        ydot = jnp.zeros_like(y).at[r].set(v)
        alpha = float(onp.sqrt(n))
        for _ in range(60):
            y2 = _retract_jit(y, alpha * ydot)
            if float(_fval(q, y2)) < f:
                break
            alpha *= 0.5
        y = y2
    return SimpleNamespace(y=y, value=f, bound=best, rank=r, certified=bool(certified),
                           min_eigenvalue=lmin, gradient_norm=float(gnorm), iterations=iters)
