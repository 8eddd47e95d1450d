"""Levenberg-Marquardt on the Sim(3)/SE(3) manifold as an ``optimistix`` solver.

:class:`ManifoldLevenbergMarquardt` is an ``optimistix.AbstractLeastSquaresSolver``
whose iterate ``y`` is the ``(N, 8)`` pose parameters and whose ``args`` is the
:class:`~lexisg_jax.graph.RoomPoseGraph`; :func:`run_lm` drives it with
``optimistix.least_squares(..., throw=False)``. Each step

1. solves the damped block-sparse normal equations of the current linearisation
   ``(J^T W J + lambda D) delta = -J^T W e`` (dense Cholesky or block-Jacobi PCG,
   :mod:`linear_solvers`); the linearisation is always at a zero tangent
   increment of the current poses (re-centred every step, so large initial
   rotation errors are no problem);
2. retracts ``T <- T exp(delta)`` and linearises there (residuals, Jacobian blocks
   and normal equations in one pass, reused by the next step when accepted);
3. accepts when the gain ratio ``actual / predicted`` decrease exceeds
   ``min_model_fidelity``, then ``lambda /= factor``; otherwise rejects and
   ``lambda *= factor`` (GTSAM's schedule with its fixed lambda factor).

It stops after an accepted step whose decrease is below the tolerances, when
the gradient vanishes, or when ``lambda`` exceeds ``lambda_max``; nothing raises
inside jit: the outcome is in :class:`~lexisg_jax.optim.config.OptimizeInfo`.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import equinox as eqx
import jax
import optimistix as optx
from jax import numpy as jnp

from ..graph import RoomPoseGraph
from .config import OptimizeInfo, OptimizerConfig, block_size
from .linear_solvers import solve_cg, solve_dense
from .normal_equations import BlockSystem, build_system, damping_diagonal, matvec
from .residuals import edge_residuals, linearize, retract

__all__ = ["ManifoldLevenbergMarquardt", "LMState", "free_nodes", "run_lm"]

STATUS_CONVERGED = 0
STATUS_MAX_ITERATIONS = 1
STATUS_DAMPING_LIMIT = 2
STATUS_NONFINITE = 3

_IDENTITY = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def free_nodes(graph: RoomPoseGraph) -> jax.Array:
    """``(N,)`` bool: real nodes other than the anchor (the gauge is the anchor)."""
    n = graph.node_mask.shape[0]
    return graph.node_mask & (jnp.arange(n) != graph.anchor)


class LMState(NamedTuple):
    cost: jax.Array
    system: BlockSystem
    lam: jax.Array
    first: jax.Array
    done: jax.Array
    status: jax.Array
    steps: jax.Array
    accepted: jax.Array
    initial_cost: jax.Array
    max_grad: jax.Array
    initial_max_grad: jax.Array


def _system(y, graph: RoomPoseGraph, cfg: OptimizerConfig):
    lin = linearize(y, graph, cfg)
    sys = build_system(
        graph.edges.i, graph.edges.j, lin.a, lin.b, lin.e, lin.w, free_nodes(graph)
    )
    return lin.cost, sys


def _solve(system: BlockSystem, damp, rhs, cfg: OptimizerConfig, tol):
    if cfg.uses_dense(rhs.shape[0]):
        return solve_dense(system, damp, rhs)
    delta, _ = solve_cg(system, damp, rhs, tol, cfg.cg_max_iterations, cfg.cg_preconditioner)
    return delta


class ManifoldLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Block-sparse LM over room poses; see the module docstring.

    The state starts without a linearisation: the first ``step`` only linearises at
    the initial poses (and counts as no iteration), so the compiled program holds a
    single copy of the linearisation code.
    """

    config: OptimizerConfig = eqx.field(static=True)
    rtol: float = eqx.field(static=True, default=1e-7)
    atol: float = eqx.field(static=True, default=1e-12)
    norm: Callable = eqx.field(static=True, default=optx.max_norm)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> LMState:
        graph: RoomPoseGraph = args
        cfg = self.config
        nb = block_size(cfg)
        n, e = y.shape[0], graph.edges.valid.shape[0]
        dt = y.dtype
        zb = jnp.zeros((e, nb, nb), dt)
        system = BlockSystem(
            i=graph.edges.i, j=graph.edges.j, hii=zb, hjj=zb, hij=zb,
            diag=jnp.zeros((n, nb, nb), dt), grad=jnp.zeros((n, nb), dt),
            free=free_nodes(graph),
        )
        return LMState(
            cost=jnp.asarray(jnp.inf, dt),
            system=system,
            lam=jnp.asarray(cfg.lambda_initial, dt),
            first=jnp.asarray(True),
            done=jnp.asarray(False),
            status=jnp.asarray(STATUS_MAX_ITERATIONS, jnp.int32),
            steps=jnp.asarray(0, jnp.int32),
            accepted=jnp.asarray(0, jnp.int32),
            initial_cost=jnp.asarray(jnp.inf, dt),
            max_grad=jnp.asarray(jnp.inf, dt),
            initial_max_grad=jnp.asarray(jnp.inf, dt),
        )

    def step(self, fn, y, args, options, state: LMState, tags):
        graph: RoomPoseGraph = args
        cfg = self.config
        first = state.first
        system = state.system
        free = system.free
        damp = state.lam * damping_diagonal(system, cfg.diagonal_damping)
        rhs = -system.grad
        # Inexact Newton for CG: relative tolerance ~ |g| / |g0| (Eisenstat-Walker
        # style forcing), between cfg.cg_tolerance and cfg.cg_forcing_max.
        tol = jnp.clip(
            state.max_grad / state.initial_max_grad, cfg.cg_tolerance, cfg.cg_forcing_max
        )
        delta = jax.lax.cond(
            first, lambda: jnp.zeros_like(rhs), lambda: _solve(system, damp, rhs, cfg, tol)
        )
        delta = jnp.where(free[:, None], delta, 0.0)
        finite_delta = jnp.all(jnp.isfinite(delta))
        delta = jnp.where(finite_delta, delta, 0.0)
        # Decrease predicted by the undamped model: -g.d - d^T H d / 2 (as GTSAM).
        if cfg.uses_dense(rhs.shape[0]):  # exact solve: (H + D) d = -g
            pred = 0.5 * (jnp.vdot(rhs, delta) + jnp.vdot(delta, damp * delta))
        else:  # inexact solve: evaluate the model
            hd = matvec(system, jnp.zeros_like(damp), delta)
            pred = jnp.vdot(rhs, delta) - 0.5 * jnp.vdot(delta, hd)
        y_new = jnp.where(free[:, None] & ~first, retract(y, delta), y)
        cost_new, system_new = _system(y_new, graph, cfg)
        actual = state.cost - cost_new
        ok = jnp.isfinite(cost_new) & finite_delta & (pred > 0)
        fidelity = actual / jnp.where(pred > 0, pred, 1.0)
        # At the optimum the model predicts no decrease above rounding: take that
        # last (Newton) step when it does not raise the cost, and stop.
        floor = 64.0 * jnp.finfo(y.dtype).eps * jnp.abs(state.cost)
        at_floor = finite_delta & (pred <= jnp.maximum(floor, cfg.absolute_tolerance)) & ~first
        accept = ok & (fidelity > cfg.min_model_fidelity)
        accept = accept | (at_floor & jnp.isfinite(cost_new) & (actual >= -floor)) | first

        pick = lambda n, o: jnp.where(accept, n, o)  # noqa: E731
        y_out = pick(y_new, y)
        system_out = jax.tree_util.tree_map(pick, system_new, system)
        cost_out = pick(cost_new, state.cost)
        lam = jnp.where(accept, state.lam / cfg.lambda_factor, state.lam * cfg.lambda_factor)
        lam = jnp.where(first, state.lam, jnp.maximum(lam, cfg.lambda_min))
        mg = jnp.max(jnp.abs(system_out.grad))
        small = (actual <= cfg.relative_tolerance * state.cost) | (
            actual <= cfg.absolute_tolerance
        )
        conv = (accept & small & ~first) | (mg <= cfg.gradient_tolerance) | at_floor
        nonfinite = first & ~(jnp.isfinite(cost_new) & jnp.isfinite(mg))
        damped_out = lam > cfg.lambda_max
        steps = state.steps + (~first).astype(jnp.int32)
        done = conv | damped_out | (steps >= cfg.max_iterations) | nonfinite
        status = jnp.where(
            nonfinite,
            STATUS_NONFINITE,
            jnp.where(
                conv,
                STATUS_CONVERGED,
                jnp.where(damped_out, STATUS_DAMPING_LIMIT, STATUS_MAX_ITERATIONS),
            ),
        )
        new_state = LMState(
            cost=cost_out,
            system=system_out,
            lam=lam,
            first=jnp.asarray(False),
            done=done,
            status=status.astype(jnp.int32),
            steps=steps,
            accepted=state.accepted + (accept & ~first).astype(jnp.int32),
            initial_cost=jnp.where(first, cost_new, state.initial_cost),
            max_grad=mg,
            initial_max_grad=jnp.where(first, mg, state.initial_max_grad),
        )
        return y_out, new_state, None

    def terminate(self, fn, y, args, options, state: LMState, tags):
        return state.done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def sanitize(graph: RoomPoseGraph) -> jax.Array:
    """Pose parameters with every padded node replaced by the identity (no NaN leaks)."""
    p = graph.poses.wxyz_xyz_logs
    ident = jnp.asarray(_IDENTITY, p.dtype)
    return jnp.where(graph.node_mask[:, None], p, ident)


def run_lm(graph: RoomPoseGraph, config: OptimizerConfig) -> tuple[jax.Array, OptimizeInfo]:
    """Run the solver through ``optimistix.least_squares`` (traceable, never raises).

    Returns the solved ``(N, 8)`` parameters (padded rows as given) and the info.
    """
    solver = ManifoldLevenbergMarquardt(
        config=config, rtol=config.relative_tolerance, atol=config.absolute_tolerance
    )
    y0 = sanitize(graph)
    nb = 6 if config.mode == "se3" else 7
    sol = optx.least_squares(
        lambda y, g: edge_residuals(y, g, nb),
        solver,
        y0,
        args=graph,
        max_steps=config.max_iterations + 2,
        throw=False,
        adjoint=optx.RecursiveCheckpointAdjoint(),
    )
    st: LMState = sol.state
    live = graph.node_mask[:, None]
    finite = jnp.isfinite(st.cost) & jnp.all(jnp.isfinite(sol.value) | ~live)
    status = jnp.where(finite, st.status, STATUS_NONFINITE)
    params = jnp.where(live, sol.value, graph.poses.wxyz_xyz_logs)
    info = OptimizeInfo(
        converged=status == STATUS_CONVERGED,
        iterations=st.steps,
        accepted_steps=st.accepted,
        initial_cost=st.initial_cost,
        final_cost=st.cost,
        max_gradient=st.max_grad,
        status=status.astype(jnp.int32),
    )
    return params, info
