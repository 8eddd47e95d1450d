"""Global-optimality certificate of an SE(3) pose-graph solution (SE-Sync's verification).

:func:`certify` tells whether a solution is the global optimum of SE-Sync's problem
(Rosen, Carlone, Bandeira & Leonard, IJRR 2019):

    f(R, t) = sum_e kappa_e ||R_j - R_i R~_e||_F^2 + tau_e ||t_j - t_i - R_i t~_e||^2

with SE-Sync's isotropic weights of each edge's information ``Omega`` (translation
block first) ``tau = 3 / tr(Omega_tt^-1)``, ``kappa = 3 / (2 tr(Omega_RR^-1))``
(:func:`~lexisg_jax.optim.initialisation.isotropic_weights`).

Relation to our cost. :func:`~lexisg_jax.optim.cost` is GTSAM's error,
``0.5 sum_e r_e^T Omega_e r_e`` with ``r_e = Log(Z_e^-1 T_i^-1 T_j)``. The two agree
only to second order and only for isotropic information: with ``Omega = diag(tau I,
2 kappa I)`` (what ``read_g2o(..., information="isotropic")`` writes) a rotation error
of angle ``theta`` costs ``kappa theta^2`` in ours and ``kappa 4 (1 - cos theta) =
kappa (2 theta^2 - theta^4 / 6 + ...)`` in ``f``, so ``f ~= 2 cost`` near the optimum;
with anisotropic information SE-Sync's weights average it away and the minimisers
differ (sphere2500: GTSAM's optimum scores ``f = 1730`` against the certified
``f* = 1687``). The certificate is therefore about ``f``: from the solution's poses
:func:`certify` first runs Gauss-Newton on ``f`` (a local method: it moves to the
critical point of ``f`` in the solution's basin; ``rotation_change`` says how far),
then verifies that point.

Verification (IJRR section 4, Theorem 7). Eliminating the translations leaves
``f(R) = tr(Q R^T R)`` over the stacked rotations ``R = [R_1 .. R_n]`` (3 x 3n), with
``Q = L(G^rho) + Sigma - V^T L(W^tau)^+ V``. At a critical point ``R*``,
``Lambda = SymBlockDiag(R*^T R* Q)`` and ``S = Q - Lambda``; ``S R*^T = 0``, and
``S >= 0`` proves ``R*`` globally optimal (the relaxation is tight). Here
``certified`` means ``S + eta I`` is positive definite, ``eta = tolerance * scale``
with ``scale = max_i sum_(e at i) kappa_e``, the largest diagonal entry of
``L(G^rho)`` (SE-Sync's ``eta`` is absolute, 1e-6 by default; relative makes it
independent of the units of the information).

``Q`` is dense (``L^+``), so ``S`` is never formed for large graphs: the matrix
``M = [[L, V], [V^T, L(G^rho) + Sigma - Lambda + eta I]]`` (4 unknowns per node: one
translation coordinate and one row of ``R_i``; one translation fixed for the gauge)
is block-sparse with the graph's sparsity, and its Schur complement is ``S + eta I``.
Its sparse Cholesky (:mod:`sparse_cholesky`) is the positive-definiteness test, and
solves with it apply ``(S + sigma I)^-1``. The minimum eigenvalue comes from LOBPCG
(``jax.experimental.sparse.linalg.lobpcg_standard``) on that shifted inverse with the
known null space ``R*^T`` projected out (or, when the test fails, a shift that makes
it definite). Small graphs form ``S`` densely and use ``eigh`` (``method="dense"``).

Lower bound on the global optimum (``Certificate.lower_bound``; proofs in
:mod:`.relaxation`). Where the answer is not certified, the certificate still bounds
``f*`` from below: ``bound="dual"`` (default, no extra work) gives ``max(0, f + 3n
min(0, min_eigenvalue))``, ``f`` to within ``3n eta`` when certified (with
``method="lobpcg"`` the eigenvalue is LOBPCG's estimate: the bound holds to its
convergence); ``bound="staircase"`` gives the value ``f_SDP <= f*`` of SE-Sync's
semidefinite relaxation by the Riemannian staircase (dense ``Q``: at most 400 live
nodes; larger graphs get the dual bound only). Where the relaxation is not tight
(large rotation noise) ``f_SDP < f*``, and no answer can be certified; the bound then
says how close the answer is. ``gap = (objective_at_solution - lower_bound) /
lower_bound``. Both are about SE-Sync's ``f``, not our cost: ``f`` at our cost's
minimiser lies above ``f*`` even where the refined point is certified.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from types import SimpleNamespace

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp
from jax.experimental.sparse.linalg import lobpcg_standard

from ..errors import field_error
from ..graph import RoomPoseGraph
from ..sim3 import Sim3
from . import relaxation, sparse_cholesky
from .sesync_refinement import _optimal_translations, _refine, sesync_objective
from .config import OptimizerConfig
from .initialisation import isotropic_weights

__all__ = ["Certificate", "certify", "sesync_objective"]

_DENSE_MAX_NODES = 400


@jdc.pytree_dataclass
class Certificate:
    """What :func:`certify` found (module docstring)."""

    certified: jax.Array
    """``()`` bool: ``S + eta I`` is positive definite at the verified point."""
    min_eigenvalue: jax.Array
    """``()`` smallest eigenvalue of ``S`` (about 0 when certified: ``S R*^T = 0``)."""
    eigengap: jax.Array
    """``()`` smallest eigenvalue of ``S`` off its null space ``R*^T`` (> 0 when tight)."""
    eta: jax.Array
    """``()`` the tolerance used, ``tolerance * scale``."""
    objective: jax.Array
    """``()`` SE-Sync's ``f`` at the verified point (the certified optimum if ``certified``)."""
    objective_at_solution: jax.Array
    """``()`` SE-Sync's ``f`` at the solution's rotations, translations eliminated."""
    cost: jax.Array
    """``()`` our (GTSAM-convention) cost of the solution."""
    rotation_change: jax.Array
    """``()`` largest angle (rad) between a solution rotation and the verified one."""
    refinement_steps: jax.Array
    """``()`` Gauss-Newton steps on ``f`` from the solution."""
    critical: jax.Array
    """``()`` bool: the refinement reached a critical point of ``f`` (gradient below its
    tolerance). If not, ``certified = False`` proves nothing either way."""
    lower_bound: jax.Array
    """``()`` a proven lower bound on the global optimum ``f*`` of ``f``: the dual bound
    ``objective + 3n min(0, min_eigenvalue)`` (``objective`` to within ``3n eta`` when
    certified), or the Riemannian staircase's bound on the SDP value when it is larger
    (``bound="staircase"``)."""
    gap: jax.Array
    """``()`` ``(objective_at_solution - lower_bound) / |lower_bound|``: the solution's
    ``f`` is proven to be within this fraction of ``f*``."""
    sdp_value: jax.Array
    """``()`` the staircase's ``F`` at its last critical point (the SDP value when
    ``sdp_certified``; ``objective`` when ``certified``: the staircase stops at rank 3
    before it starts); NaN unless ``bound="staircase"``."""
    sdp_rank: jax.Array
    """``()`` the rank at which the staircase stopped (0 unless ``bound="staircase"``)."""
    sdp_certified: jax.Array
    """``()`` bool: ``S(Y) >= -eta I`` at the staircase's last rank, so ``sdp_value`` is
    the SDP optimum and ``lower_bound`` is within ``3n eta`` of it."""


class _Data(SimpleNamespace):
    """Compact problem: live nodes ``0..n-1``, valid edges only (host numpy)."""


@jdc.pytree_dataclass
class _Edges:
    """The edge data of :class:`_Data` as device arrays (a pytree for ``jit``)."""

    i: jax.Array
    j: jax.Array
    anchor: jax.Array
    rz: jax.Array
    tz: jax.Array
    tau: jax.Array
    kappa: jax.Array


def _problem(graph: RoomPoseGraph, poses) -> _Data:
    if graph.poses.wxyz_xyz_logs.ndim != 2:
        raise field_error("graph", None, "certify takes one graph, not a stack")
    mask = onp.asarray(graph.node_mask)
    valid = onp.asarray(graph.edges.valid)
    ei, ej = onp.asarray(graph.edges.i)[valid], onp.asarray(graph.edges.j)[valid]
    meas = onp.asarray(graph.edges.measured.wxyz_xyz_logs, onp.float64)[valid]
    logs = onp.abs(meas[:, 7])
    if logs.size and logs.max() > 1e-9:
        k = int(onp.flatnonzero(valid)[onp.argmax(logs)])
        raise field_error("graph.edges.measured", k, "certify is for SE(3) graphs; the "
                          f"edge measures a log-scale of {logs.max():.3g}")
    if onp.any(ei == ej):
        raise field_error("graph.edges.i", int(onp.flatnonzero(valid)[ei == ej][0]),
                          "self-loop edge")
    live = onp.flatnonzero(mask)
    slot = -onp.ones(mask.shape[0], int)
    slot[live] = onp.arange(live.size)
    n = live.size
    if n < 2 or ei.size == 0:
        raise field_error("graph.edges", None, "certify needs at least two nodes and one edge")
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    ci, cj = slot[ei], slot[ej]
    ncomp, _ = connected_components(coo_matrix((onp.ones(ci.size), (ci, cj)), shape=(n, n)),
                                    directed=False)
    if ncomp != 1:
        raise field_error("graph.edges", None, f"the graph has {ncomp} connected components; "
                          "certify needs one")
    p = onp.asarray(poses, onp.float64)[live]
    tau, kappa = _isotropic(onp.asarray(graph.edges.sqrt_info, onp.float64)[valid])
    return _Data(
        n=n, live=live, i=ci, j=cj, anchor=int(slot[int(graph.anchor)]),
        rz=_quat_matrix(meas[:, :4]), tz=meas[:, 4:7], tau=onp.asarray(tau),
        kappa=onp.asarray(kappa), rot=_quat_matrix(p[:, :4]), trans=p[:, 4:7],
    )


def _quat_matrix(q: onp.ndarray) -> onp.ndarray:
    """Rotation matrices of ``(K, 4)`` wxyz quaternions (host numpy)."""
    q = q / onp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    return onp.stack([
        onp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        onp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        onp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


_isotropic = jax.jit(isotropic_weights)


def _structure(n: int, i, j, anchor: int):
    """A graph-shaped structure for :func:`sparse_cholesky.plan_sparse`."""
    e = i.size
    return SimpleNamespace(edges=SimpleNamespace(i=i, j=j, valid=onp.ones(e, bool)),
                           node_mask=onp.ones(n, bool), anchor=onp.asarray(anchor))


# --- the certificate matrix --------------------------------------------------------------


@jax.jit
def _lambda_blocks(rot, trans, d):
    """``Lambda_i = Sym(R_i^T G_i)``, ``G = 0.5 df/dR`` at optimal translations."""
    gr = 0.5 * jax.grad(sesync_objective)(rot, trans, d)
    a = jnp.einsum("nca,ncb->nab", rot, gr)
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _m_blocks(d, lam_blocks, shift):
    """Blocks of ``M`` (module docstring) with ``-Lambda + shift I``; node ``n`` is a
    detached dummy (so every real node is free in the plan); ``(n+1,4,4)``, ``(E,4,4)``."""
    n, e = lam_blocks.shape[0], d.i.shape[0]
    dt = lam_blocks.dtype
    ai = jnp.concatenate([-jnp.ones((e, 1), dt), -jnp.asarray(d.tz, dt)], -1)
    ai = ai.at[:, 0].multiply(jnp.where(d.i == d.anchor, 0.0, 1.0))
    aj = jnp.zeros((e, 4), dt).at[:, 0].set(jnp.where(d.j == d.anchor, 0.0, 1.0))
    tau = jnp.asarray(d.tau, dt)[:, None, None]
    kap = jnp.asarray(d.kappa, dt)[:, None, None]
    rot4 = jnp.zeros((e, 4, 4), dt).at[:, 1:, 1:].set(jnp.eye(3, dtype=dt))
    di = tau * ai[:, :, None] * ai[:, None, :] + kap * rot4
    dj = tau * aj[:, :, None] * aj[:, None, :] + kap * rot4
    hij = tau * ai[:, :, None] * aj[:, None, :]
    hij = hij.at[:, 1:, 1:].add(-kap[:, :, :] * jnp.asarray(d.rz, dt))
    diag = jax.ops.segment_sum(di, d.i, n + 1) + jax.ops.segment_sum(dj, d.j, n + 1)
    diag = diag.at[:n, 1:, 1:].add(shift * jnp.eye(3, dtype=dt) - lam_blocks)
    diag = diag.at[d.anchor, 0, 0].set(1.0).at[n].set(jnp.eye(4, dtype=dt))
    return diag, hij


def _dense_indices(n: int, anchor: int):
    """Rows of the free translations and of the rotations in the dense ``M``."""
    return (onp.setdiff1d(onp.arange(n) * 4, [4 * anchor]),
            onp.setdiff1d(onp.arange(4 * n), onp.arange(n) * 4))


@jax.jit
def _dense_q(d, tr, rr):
    """SE-Sync's ``Q`` ``(3n, 3n)`` densely: the Schur complement of ``M`` (with
    ``Lambda = 0``) on the rotation rows."""
    n = rr.shape[0] // 3
    diag, hij = _m_blocks(d, jnp.zeros((n, 3, 3), d.tau.dtype), 0.0)
    m = jnp.zeros((n, 4, n, 4), diag.dtype)
    m = m.at[jnp.arange(n), :, jnp.arange(n), :].add(diag[:n])
    m = m.at[d.i, :, d.j, :].add(hij).at[d.j, :, d.i, :].add(jnp.swapaxes(hij, -1, -2))
    m = m.reshape(4 * n, 4 * n)
    mtt, mtr, mrr = m[tr][:, tr], m[tr][:, rr], m[rr][:, rr]
    q = mrr - mtr.T @ jnp.linalg.solve(mtt, mtr)
    return 0.5 * (q + q.T)


@jax.jit
def _verify_dense(rot, q, lam_blocks):
    """The smallest eigenvalue of ``S = Q - SymBlockDiag(Lambda)``, the smallest off
    the null space ``R^T``, and the smallest one's unit eigenvector."""
    evals, evecs = relaxation.certificate_eigh(q, lam_blocks)
    q0 = jnp.linalg.qr(_null_space(rot))[0]
    off_null = jnp.sum((q0.T @ evecs) ** 2, axis=0) < 0.5
    return evals[0], jnp.min(jnp.where(off_null, evals, jnp.inf)), evecs[:, 0]


def _null_space(rot):
    """``R^T`` ``(3n, 3)``: column ``c`` holds row ``c`` of every ``R_i``."""
    return jnp.transpose(rot, (0, 2, 1)).reshape(-1, 3)


@jax.jit
def _factor_m(d, lam_blocks, shift, plan):
    diag, hij = _m_blocks(d, lam_blocks, shift)
    fac = sparse_cholesky.factor(plan, diag, hij)
    ok = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(l11)) for l11, _ in fac.blocks]))
    return fac, ok


@partial(jax.jit, static_argnames=("iters",))
def _lobpcg_min(d, lam_blocks, shift, plan4, null, x0, iters: int):
    """Smallest eigenvalue of ``S`` off ``span(null)`` by LOBPCG on ``(S + shift I)^-1``."""
    diag, hij = _m_blocks(d, lam_blocks, shift)
    fac = sparse_cholesky.factor(plan4, diag, hij)
    n = lam_blocks.shape[0]
    q, _ = jnp.linalg.qr(null)

    def proj(y):
        return y - q @ (q.T @ y) if null.shape[1] else y

    def apply(y):  # (3n, k) -> (3n, k)
        y = proj(y)
        rhs = jnp.zeros((y.shape[1], n + 1, 4), y.dtype).at[:, :n, 1:].set(
            y.T.reshape(-1, n, 3))
        x = jax.vmap(lambda r: sparse_cholesky.solve(plan4, fac, r))(rhs)
        return proj(x[:, :n, 1:].reshape(y.shape[1], -1).T)

    theta, _, _ = lobpcg_standard(apply, proj(x0), m=iters)
    return 1.0 / theta[0] - shift


def _our_cost(graph: RoomPoseGraph, poses: jax.Array) -> jax.Array:
    from .api import cost

    return cost(dataclasses.replace(graph, poses=Sim3(poses)), OptimizerConfig(mode="se3"))


def certify(graph: RoomPoseGraph, solution: RoomPoseGraph | Sim3 | None = None, *,
            tolerance: float = 1e-6, method: str = "auto", bound: str = "dual",
            max_rank: int = 10, lobpcg_iterations: int = 300) -> Certificate:
    """SE-Sync's global-optimality certificate of ``solution`` for ``graph`` (SE(3)).

    ``solution``: the graph :func:`~lexisg_jax.optim.optimize` returned, or its poses
    (a :class:`~lexisg_jax.Sim3` or ``(N, 8)`` parameters; ``None``: ``graph``'s own
    poses). ``tolerance``: ``eta`` relative to the largest eigenvalue of the blocks of
    ``Lambda`` (module docstring). ``method``: ``"dense"`` (form ``S``, ``eigh``),
    ``"lobpcg"`` (sparse Cholesky of ``M`` and LOBPCG) or ``"auto"`` (dense up to 400
    live nodes). ``bound``: how ``lower_bound`` is proven, ``"dual"`` (the certificate
    matrix's eigenvalue; no extra work) or ``"staircase"`` (SE-Sync's SDP value by the
    Riemannian staircase up to rank ``max_rank``; dense ``Q``, at most 400 live nodes;
    seconds on graphs of a hundred poses once compiled; no extra work where the answer
    is certified, whose dual bound is the SDP value already). Host-side (not jittable): it
    validates the graph, plans the sparse
    structure and iterates Gauss-Newton on ``f`` until its gradient is below ``1e-10``
    times the largest weighted degree (``sum kappa + sum tau``) or ``f`` stops decreasing. Raises
    :class:`~lexisg_jax.LexisgError` for stacked or disconnected graphs, for edges
    that measure a scale and for an unknown ``bound`` or ``method``.

    >>> from lexisg_jax.optim import certify, optimize, OptimizerConfig  # doctest: +SKIP
    >>> solved, _ = optimize(graph, OptimizerConfig(mode="se3", init="chordal"))
    >>> bool(certify(graph, solved).certified)
    True
    """
    if method not in ("auto", "dense", "lobpcg"):
        raise field_error("method", None, f"expected 'auto', 'dense' or 'lobpcg', got {method!r}")
    if bound not in ("dual", "staircase"):
        raise field_error("bound", None, f"expected 'dual' or 'staircase', got {bound!r}")
    if not (isinstance(max_rank, int) and max_rank >= 4):
        raise field_error("max_rank", None, f"expected an integer of at least 4, got {max_rank!r}")
    if solution is None:
        solution = graph
    poses = solution.poses if isinstance(solution, RoomPoseGraph) else solution
    poses = poses.wxyz_xyz_logs if isinstance(poses, Sim3) else jnp.asarray(poses)
    if poses.shape != graph.poses.wxyz_xyz_logs.shape:
        raise field_error("solution", None, f"poses of shape {tuple(poses.shape)} for a graph "
                          f"of {tuple(graph.poses.wxyz_xyz_logs.shape)}")
    d = _problem(graph, poses)
    n = d.n
    dense = method == "dense" or (method == "auto" and n <= _DENSE_MAX_NODES)
    if bound == "staircase" and not dense:
        raise field_error("bound", None, f"'staircase' forms Q densely: at most "
                          f"{_DENSE_MAX_NODES} live nodes with method='auto' or 'dense' "
                          f"(this graph: {n} with method={method!r}); use bound='dual'")
    data = _Edges(i=jnp.asarray(d.i), j=jnp.asarray(d.j), anchor=jnp.asarray(d.anchor),
                  rz=jnp.asarray(d.rz), tz=jnp.asarray(d.tz), tau=jnp.asarray(d.tau),
                  kappa=jnp.asarray(d.kappa))
    plan6 = None if dense else sparse_cholesky.plan_sparse(_structure(n, d.i, d.j, d.anchor), 6)
    rot0 = jnp.asarray(d.rot)
    trans0 = _optimal_translations(rot0, jnp.asarray(d.trans), data, plan6)
    f_sol = sesync_objective(rot0, trans0, data)
    scale = float(onp.max(onp.bincount(d.i, d.kappa, n) + onp.bincount(d.j, d.kappa, n)))
    tscale = float(onp.max(onp.bincount(d.i, d.tau, n) + onp.bincount(d.j, d.tau, n)))
    rot, trans, steps, critical = _refine(rot0, trans0, data, plan6, 1e-10 * (scale + tscale))
    trans = _optimal_translations(rot, trans, data, plan6)
    lam_blocks = _lambda_blocks(rot, trans, data)
    eta = tolerance * scale
    if dense:
        q = _dense_q(data, *_dense_indices(n, d.anchor))
        min_eig, gap, min_vec = _verify_dense(rot, q, lam_blocks)
        certified = bool(min_eig >= -eta)
    else:
        plan4 = sparse_cholesky.plan_sparse(_structure(n + 1, d.i, d.j, n), 4)
        certified = bool(_factor_m(data, lam_blocks, jnp.asarray(eta), plan4)[1])
        x0 = jax.random.normal(jax.random.PRNGKey(0), (3 * n, 4), lam_blocks.dtype)
        if certified:  # shift-invert just above the tolerance, null space projected out
            shift, basis = max(1e-3 * scale, eta), _null_space(rot)
        else:  # S >= -Lambda (Q >= 0): this shift is definite; the negative end leads
            lam_max = float(jnp.max(jnp.linalg.eigvalsh(lam_blocks)))
            shift, basis = max(lam_max, 0.0) + eta, jnp.zeros((3 * n, 0), lam_blocks.dtype)
        gap = _lobpcg_min(data, lam_blocks, jnp.asarray(shift), plan4, basis, x0,
                          iters=lobpcg_iterations)
        min_eig = jnp.minimum(gap, 0.0)  # R S R^T = 0: the null space's quotients are 0
    # Largest rotation angle between the two sets: cos = (tr(R0^T R) - 1) / 2.
    cos = (onp.einsum("nab,nab->n", onp.asarray(rot0), onp.asarray(rot)) - 1.0) / 2.0
    ang = jnp.asarray(onp.max(onp.arccos(onp.clip(cos, -1.0, 1.0))))
    f = float(sesync_objective(rot, trans, data))
    # the dual bound of Lambda(R*): tr(Lambda) = f, tr(Z) = 3n; and f >= 0 (Q >= 0)
    lower = max(f + 3 * n * min(0.0, float(min_eig)), 0.0)
    sdp = SimpleNamespace(value=onp.nan, rank=0, certified=False)
    if bound == "staircase" and certified:
        # S(R*) >= -eta I is the SDP's certificate at rank 3 already: f is its value
        # to within 3n eta and the dual bound is the staircase's; nothing to climb.
        sdp = SimpleNamespace(value=f, rank=3, certified=True)
    elif bound == "staircase":
        sdp = relaxation.staircase(q, rot, eta, 1e-10 * (scale + tscale) * onp.sqrt(n),
                                   max_rank=max_rank, start=(min_eig, min_vec))
        lower = max(lower, sdp.bound)
    f_sol = float(f_sol)
    return Certificate(
        certified=jnp.asarray(certified), min_eigenvalue=jnp.asarray(min_eig),
        eigengap=jnp.asarray(gap), eta=jnp.asarray(eta),
        objective=jnp.asarray(f), objective_at_solution=jnp.asarray(f_sol),
        cost=_our_cost(graph, poses), rotation_change=ang, refinement_steps=jnp.asarray(steps),
        critical=jnp.asarray(critical), lower_bound=jnp.asarray(lower),
        gap=jnp.asarray(_relative_gap(f_sol, lower)), sdp_value=jnp.asarray(sdp.value),
        sdp_rank=jnp.asarray(sdp.rank), sdp_certified=jnp.asarray(sdp.certified),
    )


def _relative_gap(f: float, lower: float) -> float:
    """``(f - lower) / |lower|`` (0 where both are 0)."""
    if lower == 0.0:
        return 0.0 if f == 0.0 else onp.inf
    return (f - lower) / abs(lower)
