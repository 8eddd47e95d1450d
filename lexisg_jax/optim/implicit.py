"""Implicit differentiation of the solved poses (never unrolls the LM iterations).

At the optimum ``X*`` the gradient of the cost with respect to a right increment
``delta`` of every free node vanishes: ``F(X*, theta) = grad_delta c(X* exp(delta);
theta)|_0 = 0``, with ``theta`` the edge measurements, the square-root information
and the input poses (the anchor's input pose fixes the gauge; the other input poses
are only the starting point, so their gradient is zero). By the implicit function
theorem, for a cotangent ``g`` on the returned parameters

    lambda = H^-1 (d params / d delta)^T g,     theta_bar = -d/d theta [F . lambda],

with ``H`` the exact Hessian of the (robust) cost in ``delta`` at the optimum (not
the Gauss-Newton approximation).

How ``H`` is formed without second-order autodiff through exp/log: each edge's
gradient ``F_e = (w A^T e, w B^T e)`` comes in closed form from the forward solver's
linearisation (:func:`~lexisg_jax.optim.residuals.edge_linearization`); the edge's
block ``d F_e(X exp(d)) / d d`` is one forward-mode Jacobian (``2b`` directions) of
it, vmapped over edges. This "moving-frame" derivative differs from the true
Hessian by a term linear in the *total* gradient of each node, which is zero at the
optimum, so the assembled (and per-edge symmetrised) ``H`` is exact there. ``H`` is
block sparse, and solved like the forward steps: densely for small graphs, by sparse
Cholesky on the forward pass's plan when there is one, else by block-Jacobi PCG. Fixed nodes
(anchor, padding) pass their cotangent straight to the input poses.

The gradients are those of the exact optimum; they are as accurate as the solve
converged (``info.converged``, ``info.max_gradient``).
"""

from __future__ import annotations

from functools import partial

import jax
import numpy as onp
from jax import numpy as jnp

from ..graph import RoomEdges, RoomPoseGraph
from ..sim3 import Sim3
from . import lean_sim3 as L
from .config import OptimizeInfo, OptimizerConfig, block_size
from .levenberg_marquardt import free_nodes, run_lm, sanitize
from .linear_solvers import solve_cg, solve_sparse
from .normal_equations import dense_matrix, system_from_blocks
from .residuals import edge_linearization, retract, safe_edge_inputs

__all__ = ["solve_differentiable"]


def _edge_gradient(di, dj, ti, tj, z, s, config: OptimizerConfig):
    """``(2b,)`` gradient of one edge's cost in right increments at ``T exp(d)``."""
    nb = di.shape[0]
    pad = jnp.zeros((7 - nb,), di.dtype)
    xi = L.to_params(L.compose(L.from_params(ti), L.exp_params(jnp.concatenate([di, pad]))))
    xj = L.to_params(L.compose(L.from_params(tj), L.exp_params(jnp.concatenate([dj, pad]))))
    e, ja, jb, _, w = edge_linearization(xi, xj, z, s, config)
    return w * jnp.concatenate([ja.T @ e, jb.T @ e])


def _base_poses(params_star: jax.Array, graph: RoomPoseGraph) -> jax.Array:
    free = free_nodes(graph)
    return jnp.where(free[:, None], jax.lax.stop_gradient(params_star), sanitize(graph))


def _directional_gradient(graph: RoomPoseGraph, params_star, lam, config):
    """``F(X*, theta) . lambda`` as a function of the graph's float leaves."""
    base = _base_poses(params_star, graph)
    ti, tj, z, s, valid = safe_edge_inputs(base, graph)
    nb = lam.shape[-1]
    zero = jnp.zeros((nb,), base.dtype)
    lij = jnp.concatenate([lam[graph.edges.i], lam[graph.edges.j]], axis=-1)
    grads = jax.vmap(lambda *x: _edge_gradient(zero, zero, *x, config))(ti, tj, z, s)
    return jnp.sum(jnp.where(valid[:, None], grads * lij, 0.0))


def _hessian_system(graph: RoomPoseGraph, params_star, config):
    nb = block_size(config)
    base = _base_poses(params_star, graph)
    ti, tj, z, s, valid = safe_edge_inputs(base, graph)

    def one(ti, tj, z, s):
        f = lambda d: _edge_gradient(d[:nb], d[nb:], ti, tj, z, s, config)  # noqa: E731
        h = jax.jacfwd(f)(jnp.zeros((2 * nb,), base.dtype))
        return 0.5 * (h + h.T)

    h = jax.vmap(one)(ti, tj, z, s)
    h = jnp.where(valid[:, None, None], h, 0.0)
    free = free_nodes(graph)
    zeros = jnp.zeros(h.shape[:1] + (nb,), h.dtype)
    return system_from_blocks(
        graph.edges.i, graph.edges.j,
        h[:, :nb, :nb], h[:, nb:, nb:], h[:, :nb, nb:], zeros, zeros, free,
    )


def _solve_hessian(system, rhs, config: OptimizerConfig, plan=None):
    damp = jnp.zeros_like(rhs)
    if plan is not None:  # the Hessian at a minimum is positive definite
        return solve_sparse(plan, system, damp, rhs)
    if config.uses_dense(rhs.shape[0]):
        h = dense_matrix(system, damp)
        return jnp.linalg.solve(h, rhs.reshape(-1)).reshape(rhs.shape)
    x, _ = solve_cg(
        system, damp, rhs, config.cg_tolerance, max(config.cg_max_iterations, 10 * rhs.size),
        config.cg_preconditioner,
    )
    return x


def _zero_cotangent(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return onp.zeros(x.shape, dtype=jax.dtypes.float0)


@partial(jax.custom_vjp, nondiff_argnums=(0, 3))
def solve_differentiable(
    config: OptimizerConfig, graph: RoomPoseGraph, plan=None, vmapped: bool = False,
    init_plan=None,
) -> tuple[jax.Array, OptimizeInfo]:
    """``run_lm`` with an implicit-function-theorem VJP; returns ``(params, info)``.

    ``plan`` (a :class:`~lexisg_jax.optim.sparse_cholesky.SparsePlan`, a
    :class:`~lexisg_jax.optim.sparse_cholesky.BatchPlan` under ``vmap`` over its
    graphs, or ``None``) selects sparse Cholesky for the forward steps and the
    backward solve;
    ``vmapped``: the caller maps it over a batch (see :func:`run_lm`); ``init_plan``:
    the 3x3-block plan of the start's linear solves. The start gets no gradient: the
    VJP is that of the optimum, whichever start reached it.
    """
    return run_lm(graph, config, plan, vmapped, init_plan)


def _fwd(config, graph, plan, vmapped, init_plan):
    params, info = run_lm(graph, config, plan, vmapped, init_plan)
    return (params, info), (params, graph, plan, init_plan)


def _bwd(config, vmapped, res, cts):
    params_star, graph, plan, init_plan = res
    ct_params = cts[0]
    nb = block_size(config)
    free = free_nodes(graph)
    dt = params_star.dtype
    ct_params = jnp.where(jnp.isfinite(ct_params), ct_params, 0.0)

    safe = jnp.where(free[:, None], params_star, sanitize(graph))
    _, pull = jax.vjp(lambda d: retract(safe, d), jnp.zeros(safe.shape[:-1] + (nb,), dt))
    (ct_delta,) = pull(ct_params)
    ct_delta = jnp.where(free[:, None], ct_delta, 0.0)

    system = _hessian_system(graph, params_star, config)
    lam = _solve_hessian(system, ct_delta, config, plan)
    lam = jnp.where(free[:, None], lam, 0.0)

    def directional(poses, measured, sqrt_info):
        g = RoomPoseGraph(
            poses=Sim3(poses),
            node_mask=graph.node_mask,
            anchor=graph.anchor,
            edges=RoomEdges(
                i=graph.edges.i,
                j=graph.edges.j,
                kind=graph.edges.kind,
                measured=Sim3(measured),
                sqrt_info=sqrt_info,
                valid=graph.edges.valid,
            ),
        )
        return _directional_gradient(g, params_star, lam, config)

    gp, gm, gs = jax.grad(directional, argnums=(0, 1, 2))(
        graph.poses.wxyz_xyz_logs, graph.edges.measured.wxyz_xyz_logs, graph.edges.sqrt_info
    )
    poses_ct = -gp + jnp.where(free[:, None], 0.0, ct_params)
    ed = graph.edges
    ct_graph = RoomPoseGraph(
        poses=Sim3(poses_ct),
        node_mask=_zero_cotangent(graph.node_mask),
        anchor=_zero_cotangent(graph.anchor),
        edges=RoomEdges(
            i=_zero_cotangent(ed.i),
            j=_zero_cotangent(ed.j),
            kind=_zero_cotangent(ed.kind),
            measured=Sim3(-gm),
            sqrt_info=-gs,
            valid=_zero_cotangent(ed.valid),
        ),
    )
    return (ct_graph, jax.tree_util.tree_map(_zero_cotangent, plan),
            jax.tree_util.tree_map(_zero_cotangent, init_plan))


solve_differentiable.defvjp(_fwd, _bwd)
