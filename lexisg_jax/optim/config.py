"""Settings and per-graph report of the room pose-graph optimiser."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax_dataclasses as jdc

__all__ = ["OptimizerConfig", "OptimizeInfo", "block_size"]


@dataclass(frozen=True)
class OptimizerConfig:
    """Levenberg-Marquardt settings (hashable: one compile per config and shape).

    Attributes
    ----------
    max_iterations
        Most LM steps (each one linear solve and one cost evaluation).
    relative_tolerance, absolute_tolerance
        Stop after an accepted step whose cost decrease is below
        ``relative_tolerance * cost`` or below ``absolute_tolerance``
        (GTSAM's criterion; GTSAM's defaults are 1e-5 and 1e-5).
    gradient_tolerance
        Also stop when the largest entry of the gradient is below this.
    robust_loss
        ``None``, ``"huber"`` or ``"cauchy"``, on the whitened residual norm.
    robust_scale
        Threshold ``k`` of the robust loss, in whitened units.
    mode
        ``"sim3"`` (7 dof per room, scale optimised) or ``"se3"`` (6 dof, scale
        held at its initial value; residual's scale row ignored).
    linear_solver
        ``"auto"`` (dense Cholesky up to ``dense_max_dof`` unknowns; beyond, sparse
        supernodal Cholesky when the graph's structure (edge indices, masks, anchor)
        is known on the host, i.e. not traced, or a ``plan`` is given; else CG), ``"cholesky"`` (dense), ``"sparse"`` (supernodal
        Cholesky, :mod:`~lexisg_jax.optim.sparse_cholesky`; CG when no structure is
        available) or ``"cg"`` (preconditioned conjugate gradients, matrix-free over
        the per-edge blocks; see ``cg_preconditioner``).
    dense_max_dof
        Largest ``N * dof`` (``N`` the node capacity) solved densely under ``"auto"``.
        The default 160 (22 Sim(3) rooms) is where sparse Cholesky overtook dense in
        whole solves on the 2-core development CPU (16 rooms: dense 0.90 ms, sparse
        1.07 ms; 24 rooms: dense 1.97, sparse 1.50; 32 rooms: 1.68 vs 1.51). The
        streaming mapper sets 512 for its 64-slot graphs, whose structure changes
        with every room (a sparse plan per structure would cost host planning and
        new compiled shapes on the stream).
    batch_dense_max_dof
        The same limit for stacked graphs (solved under ``jax.vmap``), default 160.
        Above it the whole stack is factorised as one block-diagonal system
        (:func:`~lexisg_jax.optim.batch_plan`; every graph a separate tree of one
        elimination forest). 256 graphs on the development CPU, per graph: 8 rooms
        (56 unknowns) dense 0.16 ms, block-diagonal sparse 0.18; 16 rooms (112)
        0.70 vs 0.80; 32 rooms (224) 2.73 vs 1.70. (A stacked per-graph plan under
        ``vmap`` was far slower: 13.7 ms per graph at 32 rooms.) A stack whose
        structure is traced cannot be planned and stays dense up to at least 512
        unknowns (:meth:`for_batch`).
    cg_max_iterations, cg_tolerance, cg_forcing_max
        Conjugate-gradient limits. Each LM step solves to the relative residual
        ``clip(|g| / |g_0|, cg_tolerance, cg_forcing_max)`` (inexact Newton: loose
        while far from the optimum, tight near it); the predicted decrease is then
        evaluated on the model, so inexact steps are judged correctly.
    cg_preconditioner
        ``"chain"`` (exact block-tridiagonal solve of the consecutive-slot chain,
        by scans; the walk of room graphs and the odometry of g2o files) or
        ``"block_jacobi"`` (inverse diagonal blocks).
    lambda_initial, lambda_factor, lambda_max, lambda_min
        LM damping: ``(J^T W J + lambda D) delta = -J^T W r``; on an accepted
        step ``lambda /= lambda_factor``, on a rejected one ``lambda *= lambda_factor``
        (GTSAM: 1e-5, 10, 1e5); ``lambda_min`` is a lower bound (GTSAM: 0).
    chordal_lambda_initial
        The initial ``lambda`` when ``init="chordal"`` (instead of ``lambda_initial``;
        ``None``: ``lambda_initial``). From the chordal start the undamped steps of
        large-noise graphs move far along directions of little curvature and are
        rejected, one wasted solve each while ``lambda`` climbs by ``lambda_factor``.
        On the 36 hard graphs of ``benchmarks/pose_graph_global.py --quick``, 1e-3
        never took more LM steps than 1e-5 and saved 1-2 on 12 of them (21 on one),
        at the same cost or lower (plain chordal rotations); 1e-2 swung both ways (18 and 22
        more steps than 1e-3 on two graphs, 28 fewer on one).
    diagonal_damping
        ``D = diag(J^T W J)`` if true, else ``D = I`` (GTSAM's default).
    min_model_fidelity
        Accept a step when actual / predicted decrease exceeds this (GTSAM 1e-3).
    init
        Start of LM: ``"odometry"`` (the graph's poses), ``"chordal"`` (chordal
        relaxation of the rotations, then linear translations and log-scales) or
        ``"spanning_tree"`` (measurements composed from the anchor); see
        :mod:`~lexisg_jax.optim.initialisation`. Gradients are implicit at the
        optimum and do not depend on the start.
    chordal_rotation_steps
        Gauss-Newton steps on the rotation-only cost after the chordal relaxation's
        rotations (``init="chordal"``; 0: the relaxation's rotations as they are).
    tiny_max_nodes
        Single graphs of at most this many node slots that are solved densely
        compile with XLA's fusion emitters instead of the classic ones (0, the
        default: none; 16 covers the 8- and 16-slot capacity buckets). The fusion
        emitters run a scatter-add as one kernel where the classic ones run a while
        loop of about five kernels per block: at 8 rooms one LM iteration is 142
        kernels instead of 144 plus five nested loops (~600 instead of ~1,900 kernel
        runs per solve). On the 2-core development CPU (pinned, in a rotating A/B with
        GTSAM between calls) warm solves were 3-8 % faster at 8 rooms and ~7 % at 16,
        for 1.7-2.5 s more compile CPU per program (3.4-4.1 -> 5.5-5.9 s): for a
        process that solves many tiny graphs of one shape. Same arithmetic: results
        equal to rounding.
    """

    max_iterations: int = 100
    relative_tolerance: float = 1e-5
    absolute_tolerance: float = 1e-12
    gradient_tolerance: float = 1e-10
    robust_loss: str | None = None
    robust_scale: float = 1.0
    mode: str = "sim3"
    linear_solver: str = "auto"
    dense_max_dof: int = 160
    batch_dense_max_dof: int = 160
    cg_max_iterations: int = 2000
    cg_tolerance: float = 1e-10
    cg_forcing_max: float = 1e-3
    cg_preconditioner: str = "block_jacobi"
    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_max: float = 1e10
    lambda_min: float = 0.0
    diagonal_damping: bool = False
    chordal_lambda_initial: float | None = 1e-3
    min_model_fidelity: float = 1e-3
    init: str = "odometry"
    chordal_rotation_steps: int = 1
    tiny_max_nodes: int = 0

    def __post_init__(self) -> None:
        from ..errors import LexisgError

        if self.mode not in ("sim3", "se3"):
            raise LexisgError(f"config.mode: expected 'sim3' or 'se3', got {self.mode!r}")
        if self.linear_solver not in ("auto", "cholesky", "sparse", "cg"):
            raise LexisgError(
                "config.linear_solver: expected 'auto', 'cholesky', 'sparse' or 'cg', got "
                f"{self.linear_solver!r}"
            )
        if self.cg_preconditioner not in ("chain", "block_jacobi"):
            raise LexisgError(
                "config.cg_preconditioner: expected 'chain' or 'block_jacobi', got "
                f"{self.cg_preconditioner!r}"
            )
        if self.robust_loss not in (None, "huber", "cauchy"):
            raise LexisgError(
                "config.robust_loss: expected None, 'huber' or 'cauchy', got "
                f"{self.robust_loss!r}"
            )
        if not self.robust_scale > 0:
            raise LexisgError("config.robust_scale: must be positive")
        if self.init not in ("odometry", "chordal", "spanning_tree"):
            raise LexisgError(
                "config.init: expected 'odometry', 'chordal' or 'spanning_tree', got "
                f"{self.init!r}"
            )
        if self.chordal_rotation_steps < 0:
            raise LexisgError("config.chordal_rotation_steps: must be at least 0")
        if self.tiny_max_nodes < 0:
            raise LexisgError("config.tiny_max_nodes: must be at least 0")
        if self.max_iterations < 1:
            raise LexisgError("config.max_iterations: must be at least 1")

    def initial_lambda(self) -> float:
        """The damping LM starts with (``chordal_lambda_initial`` from the chordal start)."""
        if self.init == "chordal" and self.chordal_lambda_initial is not None:
            return self.chordal_lambda_initial
        return self.lambda_initial

    def for_batch(self, plannable: bool = True) -> "OptimizerConfig":
        """The config stacked graphs are solved with: ``"auto"`` keeps dense solves up
        to ``batch_dense_max_dof`` unknowns, or, when the stack's structure is traced
        (``plannable`` false: no batch plan, the alternative is CG), up to at least
        512 (256 graphs of 32 rooms, vmapped: dense 3.1 ms per graph, CG 15.7)."""
        limit = self.batch_dense_max_dof if plannable else max(self.batch_dense_max_dof, 512)
        if self.linear_solver != "auto" or limit == self.dense_max_dof:
            return self
        return dataclasses.replace(self, dense_max_dof=limit)

    def wants_sparse(self, num_nodes: int) -> bool:
        """Whether a graph of ``num_nodes`` capacity is solved by sparse Cholesky
        (when its structure is available on the host)."""
        if self.linear_solver == "auto":
            return num_nodes * block_size(self) > self.dense_max_dof
        return self.linear_solver == "sparse"

    def uses_tiny(self, num_nodes: int) -> bool:
        """Whether a single graph of ``num_nodes`` capacity is a tiny dense solve
        (see ``tiny_max_nodes``)."""
        return num_nodes <= self.tiny_max_nodes and self.uses_dense(num_nodes)

    def uses_dense(self, num_nodes: int) -> bool:
        """Whether the linear solves are dense for a graph of ``num_nodes`` capacity."""
        if self.linear_solver == "auto":
            return num_nodes * block_size(self) <= self.dense_max_dof
        return self.linear_solver == "cholesky"


def block_size(config: OptimizerConfig) -> int:
    """Degrees of freedom per room: 7 (Sim(3)) or 6 (SE(3))."""
    return 7 if config.mode == "sim3" else 6


@jdc.pytree_dataclass
class OptimizeInfo:
    """Per-graph outcome (a pytree; batched solves give one entry per graph)."""

    converged: jax.Array
    """``()`` bool: a tolerance was met (not stopped by the iteration limit or damping)."""
    iterations: jax.Array
    """``()`` int: LM steps taken (each one linear solve)."""
    accepted_steps: jax.Array
    """``()`` int: steps that lowered the cost."""
    initial_cost: jax.Array
    """``()`` cost at the initial poses."""
    final_cost: jax.Array
    """``()`` cost at the returned poses."""
    max_gradient: jax.Array
    """``()`` largest gradient entry at the returned poses."""
    status: jax.Array
    """``()`` int: 0 converged, 1 iteration limit, 2 damping limit, 3 non-finite."""
