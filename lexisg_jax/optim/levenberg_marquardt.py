"""Levenberg-Marquardt on the Sim(3)/SE(3) manifold as an ``optimistix`` solver.

:class:`ManifoldLevenbergMarquardt` is an ``optimistix.AbstractLeastSquaresSolver``
whose iterate ``y`` is the ``(N, 8)`` pose parameters and whose ``args`` is the
:class:`~lexisg_jax.graph.RoomPoseGraph`; :func:`run_lm` drives it with
``optimistix.least_squares(..., throw=False)``. Each step

1. solves the damped block-sparse normal equations of the current linearisation
   ``(J^T W J + lambda D) delta = -J^T W e`` (dense Cholesky, sparse supernodal Cholesky or block-Jacobi PCG,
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
from .linear_solvers import solve_cg, solve_dense, solve_sparse
from .sparse_cholesky import BatchPlan, SparsePlan
from .normal_equations import BlockSystem, build_system, damping_diagonal, matvec
from .initialisation import initial_params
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
    done: jax.Array
    status: jax.Array
    steps: jax.Array
    accepted: jax.Array
    initial_cost: jax.Array
    max_grad: jax.Array
    initial_max_grad: jax.Array
    ready: jax.Array
    """``()`` bool: ``cost``/``system`` hold the linearisation at the current poses."""


def _fresh_state(cost, system: BlockSystem, cfg: OptimizerConfig, dt, ready: bool) -> LMState:
    """State right after linearising at the initial poses; with ``ready=False``, the
    state ``init`` starts from when the first step does that linearisation (``cost`` and
    ``system.grad`` NaN, see ``init``)."""
    mg = jnp.max(jnp.abs(system.grad))
    nonfinite = ~(jnp.isfinite(cost) & jnp.isfinite(mg))
    conv = mg <= cfg.gradient_tolerance
    status = jnp.where(
        nonfinite, STATUS_NONFINITE, jnp.where(conv, STATUS_CONVERGED, STATUS_MAX_ITERATIONS)
    )
    return LMState(
        cost=cost,
        system=system,
        lam=jnp.asarray(cfg.initial_lambda(), dt),
        done=(nonfinite | conv) & ready,
        status=status.astype(jnp.int32),
        steps=jnp.asarray(0, jnp.int32),
        accepted=jnp.asarray(0, jnp.int32),
        initial_cost=cost,
        max_grad=mg,
        initial_max_grad=mg,
        ready=jnp.asarray(ready),
    )


def _system(y, graph: RoomPoseGraph, cfg: OptimizerConfig):
    lin = linearize(y, graph, cfg)
    sys = build_system(
        graph.edges.i, graph.edges.j, lin.a, lin.b, lin.e, lin.w, free_nodes(graph)
    )
    return lin.cost, sys


def _solve(system: BlockSystem, damp, rhs, cfg: OptimizerConfig, tol, plan=None):
    if plan is not None:
        return solve_sparse(plan, system, damp, rhs)
    if cfg.uses_dense(rhs.shape[0]):
        return solve_dense(system, damp, rhs)
    delta, _ = solve_cg(system, damp, rhs, tol, cfg.cg_max_iterations, cfg.cg_preconditioner)
    return delta


class ManifoldLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Block-sparse LM over room poses; see the module docstring.

    ``init`` linearises at the initial poses (cost, gradient, normal-equation
    blocks); every ``step`` is one linear solve and one linearisation at the
    candidate poses. With ``linearise_in_first_step`` (what :func:`run_lm` uses for
    single graphs) the first step does the initial linearisation instead and skips
    its solve: the linearisation, ~70 of the ~215 kernels of an 8-room program,
    is then compiled once (compile 25-30 % shorter at 8, 32 and 128 rooms).
    """

    config: OptimizerConfig = eqx.field(static=True)
    rtol: float = eqx.field(static=True, default=1e-7)
    atol: float = eqx.field(static=True, default=1e-12)
    norm: Callable = eqx.field(static=True, default=optx.max_norm)
    linearise_in_first_step: bool = eqx.field(static=True, default=False)
    """If true, ``init`` only allocates the state and the first ``step`` linearises at
    the initial poses (skipping its solve by ``lax.cond``): the program then holds
    one copy of the linearisation instead of two (init and step), a third less to
    compile. Under ``vmap`` the ``cond`` becomes a ``select`` that runs one extra
    (trivial) solve, so batched solves keep the default."""

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> LMState:
        graph, _ = args
        cfg = self.config
        dt = y.dtype
        if self.linearise_in_first_step:
            # Placeholders of the right shapes; the first step linearises at ``y``. Cost
            # and gradient are NaN: if no step runs (optimistix stops before the first
            # on a non-finite ``y``) the report says non-finite, not a zero cost.
            cost, system = jax.tree_util.tree_map(
                lambda s: jnp.zeros(s.shape, s.dtype),
                jax.eval_shape(lambda p, g: _system(p, g, cfg), y, graph),
            )
            system = system._replace(
                i=graph.edges.i, j=graph.edges.j, free=free_nodes(graph),
                grad=jnp.full_like(system.grad, jnp.nan),
            )
            cost = jnp.full_like(cost, jnp.nan)
            return _fresh_state(cost, system, cfg, dt, ready=False)
        return _fresh_state(*_system(y, graph, cfg), cfg, dt, ready=True)

    def step(self, fn, y, args, options, state: LMState, tags):
        graph, plan = args
        cfg = self.config
        system = state.system
        free = system.free
        damp = state.lam * damping_diagonal(system, cfg.diagonal_damping)
        rhs = -system.grad
        ready = state.ready
        # Inexact Newton for CG: relative tolerance ~ |g| / |g0| (Eisenstat-Walker
        # style forcing), between cfg.cg_tolerance and cfg.cg_forcing_max.
        tol = jnp.clip(
            state.max_grad / state.initial_max_grad, cfg.cg_tolerance, cfg.cg_forcing_max
        )
        solve = lambda: _solve(system, damp, rhs, cfg, tol, plan)  # noqa: E731
        if self.linearise_in_first_step:  # no solve before the first linearisation
            delta = jax.lax.cond(ready, solve, lambda: jnp.zeros_like(rhs))
        else:
            delta = solve()
        delta = jnp.where(free[:, None], delta, 0.0)
        finite_delta = jnp.all(jnp.isfinite(delta))
        delta = jnp.where(finite_delta, delta, 0.0)
        # Decrease predicted by the undamped model: -g.d - d^T H d / 2 (as GTSAM).
        if plan is not None or cfg.uses_dense(rhs.shape[0]):  # exact: (H + D) d = -g
            pred = 0.5 * jnp.sum(delta * (rhs + damp * delta))
        else:  # inexact solve: evaluate the model
            hd = matvec(system, jnp.zeros_like(damp), delta)
            pred = jnp.vdot(rhs, delta) - 0.5 * jnp.vdot(delta, hd)
        y_new = jnp.where(free[:, None] & ready, retract(y, delta), y)
        cost_new, system_new = _system(y_new, graph, cfg)
        actual = state.cost - cost_new
        ok = jnp.isfinite(cost_new) & finite_delta & (pred > 0)
        fidelity = actual / jnp.where(pred > 0, pred, 1.0)
        mg_new = jnp.max(jnp.abs(system_new.grad))
        # At the optimum the model predicts no decrease above rounding: take that
        # last (Newton) step and stop. The cost cannot judge it there (its change is
        # rounding noise, either sign), so the step is taken when the cost does not
        # rise beyond rounding or when it lowers the largest gradient entry.
        floor = 64.0 * jnp.finfo(y.dtype).eps * jnp.abs(state.cost)
        at_floor = finite_delta & (pred <= jnp.maximum(floor, cfg.absolute_tolerance))
        accept = ok & (fidelity > cfg.min_model_fidelity)
        floor_ok = jnp.isfinite(cost_new) & ((actual >= -floor) | (mg_new < state.max_grad))
        accept = accept | (at_floor & floor_ok)
        take = accept | ~ready  # the first linearisation is always kept

        pick = lambda n, o: jnp.where(take, n, o)  # noqa: E731
        y_out = pick(y_new, y)
        system_out = system._replace(
            hii=pick(system_new.hii, system.hii),
            hjj=pick(system_new.hjj, system.hjj),
            hij=pick(system_new.hij, system.hij),
            diag=pick(system_new.diag, system.diag),
            grad=pick(system_new.grad, system.grad),
        )
        cost_out = pick(cost_new, state.cost)
        lam = jnp.where(accept, state.lam / cfg.lambda_factor, state.lam * cfg.lambda_factor)
        lam = jnp.where(ready, jnp.maximum(lam, cfg.lambda_min), state.lam)
        mg = pick(mg_new, state.max_grad)
        small = (actual <= cfg.relative_tolerance * state.cost) | (
            actual <= cfg.absolute_tolerance
        )
        conv = (accept & small) | (mg <= cfg.gradient_tolerance) | at_floor
        damped_out = lam > cfg.lambda_max
        steps = state.steps + ready.astype(jnp.int32)
        done = conv | damped_out | (steps >= cfg.max_iterations)
        status = jnp.where(
            conv,
            STATUS_CONVERGED,
            jnp.where(damped_out, STATUS_DAMPING_LIMIT, STATUS_MAX_ITERATIONS),
        )
        new_state = LMState(
            cost=cost_out,
            system=system_out,
            lam=lam,
            done=done,
            status=status.astype(jnp.int32),
            steps=steps,
            accepted=state.accepted + (accept & ready).astype(jnp.int32),
            initial_cost=state.initial_cost,
            max_grad=mg,
            initial_max_grad=state.initial_max_grad,
            ready=jnp.asarray(True),
        )
        if self.linearise_in_first_step:
            first = _fresh_state(cost_new, system_out, cfg, y.dtype, ready=True)
            new_state = jax.tree_util.tree_map(
                lambda n, f: jnp.where(ready, n, f), new_state, first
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


def run_lm(
    graph: RoomPoseGraph,
    config: OptimizerConfig,
    plan: SparsePlan | BatchPlan | None = None,
    vmapped: bool = False,
    init_plan: SparsePlan | None = None,
) -> tuple[jax.Array, OptimizeInfo]:
    """Run the solver through ``optimistix.least_squares`` (traceable, never raises).

    With a :class:`~lexisg_jax.optim.sparse_cholesky.SparsePlan` of the graph's
    structure, every step is solved by sparse supernodal Cholesky; without one, by
    dense Cholesky or CG as ``config`` says; with a
    :class:`~lexisg_jax.optim.sparse_cholesky.BatchPlan` (only under ``vmap`` over its
    graphs) the whole stack is one block-diagonal sparse solve. ``vmapped`` (or a batch
    plan): the caller maps this over a batch, so ``init`` linearises (see
    :attr:`ManifoldLevenbergMarquardt.linearise_in_first_step`).

    LM starts from ``config.init`` (:mod:`initialisation`; ``init_plan``: a sparse plan
    of the structure with 3x3 blocks for its linear solves, else dense).

    Returns the solved ``(N, 8)`` parameters (padded rows as given) and the info.
    """
    solver = ManifoldLevenbergMarquardt(
        config=config,
        rtol=config.relative_tolerance,
        atol=config.absolute_tolerance,
        # A batch plan means a vmap too (and under vmap the cond would broadcast it).
        linearise_in_first_step=not (vmapped or isinstance(plan, BatchPlan)),
    )
    y0 = initial_params(graph, config.init, config.mode, init_plan, config.chordal_rotation_steps)
    nb = 6 if config.mode == "se3" else 7
    sol = optx.least_squares(
        lambda y, a: edge_residuals(y, a[0], nb),
        solver,
        y0,
        args=(graph, plan),
        max_steps=config.max_iterations + 1,  # + the first step (single graphs: linearise only)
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
