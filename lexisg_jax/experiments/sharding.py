"""The batched solve and score sharded over devices (and hosts) along the scene axis.

Every scene is independent, so the batch is split over a one-axis device mesh
(``"scenes"``) with :func:`jax.shard_map`: each device solves its own slice with the
same vmapped program as :func:`~lexisg_jax.experiments.solve_and_score`, and its LM
loop runs until *its* scenes converge (no cross-device traffic inside the solve).
The batch is padded to a multiple of the device count with copies of scene 0, which
are dropped from the result. The per-scene arithmetic is the one-device program's,
so the results agree with it to rounding.

Several devices on one machine (GPUs, or CPU devices forced with
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before JAX is imported) are used
as they are. Forced CPU devices run on one thread pool of XLA's CPU client, as many
threads as cores unless the ``NPROC`` environment variable says otherwise; a device's LM
while loop holds a pool thread while it waits for its body, so with as many devices as
threads every thread waits and the call never returns (2 devices on a 2-core machine).
Set ``NPROC`` to a few times the device count (``NPROC=8`` for 4 devices) before JAX
starts, or run one process per device with :func:`jax.distributed.initialize` on
localhost. Across hosts, call :func:`jax.distributed.initialize` first on
every process (with ``coordinator_address``, ``num_processes`` and ``process_id``, or
from the cluster's environment under SLURM / Open MPI / Cloud TPU), build the *same*
:class:`~lexisg_jax.experiments.scenes.SceneBatch` on every process (the seeds make
it deterministic), then call :func:`sharded_solve_and_score`: the mesh spans
``jax.devices()`` of all processes and every process gets all scores back.
"""

from __future__ import annotations

from functools import partial

import jax
import numpy as onp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..errors import LexisgError
from ..graph import RoomPoseGraph
from ..optim import OptimizeInfo, OptimizerConfig, optimize
from ..optim.api import _validate
from .graphs import Knobs
from .run import Scores, _prepare, _score
from .scene_batch import SceneBatch

__all__ = ["scene_mesh", "shard_scenes", "sharded_optimize", "sharded_solve_and_score"]

AXIS = "scenes"


def scene_mesh(devices=None) -> Mesh:
    """A one-axis mesh ``("scenes",)`` over ``devices`` (default: every device of every
    process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(onp.asarray(devices), (AXIS,))


def _pad_scenes(scenes, multiple: int):
    s = int(jax.tree.leaves(scenes)[0].shape[0])
    extra = (-s) % multiple
    if extra == 0:
        return scenes
    take = onp.concatenate([onp.arange(s), onp.zeros(extra, int)])
    return jax.tree.map(lambda x: onp.asarray(x)[take], scenes)


def shard_scenes(scenes, mesh: Mesh):
    """The batch (a :class:`SceneBatch` or a stacked graph) padded to a multiple of the mesh size and placed with its scene axis
    split over the mesh (``NamedSharding(mesh, P("scenes"))`` on every leaf)."""
    padded = _pad_scenes(scenes, mesh.devices.size)
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree.map(lambda x: jax.device_put(onp.asarray(x), sharding), padded)


@partial(jax.jit, static_argnums=(2, 3, 4))
def _sharded(scenes, knobs, config, tolerance, mesh):
    spec = PartitionSpec(AXIS)
    fn = jax.shard_map(
        lambda sc, kn: _score(sc, kn, config, tolerance),
        mesh=mesh, in_specs=(spec, PartitionSpec()), out_specs=spec, check_vma=False,
    )
    return fn(scenes, knobs)


def _gather(x: jax.Array) -> onp.ndarray:
    if jax.process_count() == 1:
        return onp.asarray(jax.device_get(x))
    from jax.experimental import multihost_utils

    return onp.asarray(multihost_utils.process_allgather(x, tiled=True))


def sharded_solve_and_score(
    scenes: SceneBatch,
    config: OptimizerConfig | None = None,
    knobs: Knobs | None = None,
    *,
    mesh: Mesh | None = None,
    tolerance: int = 10,
) -> Scores:
    """:func:`~lexisg_jax.experiments.solve_and_score` with the scenes split over
    ``mesh`` (default :func:`scene_mesh`); returns host (numpy) scores of the ``S``
    scenes, on every process."""
    knobs = Knobs() if knobs is None else knobs
    config = _prepare(scenes, knobs, config)
    mesh = scene_mesh() if mesh is None else mesh
    placed = shard_scenes(scenes, mesh)
    out = _sharded(placed, knobs, config, int(tolerance), mesh)
    s = scenes.num_scenes
    return jax.tree.map(lambda x: _gather(x)[:s], out)


@partial(jax.jit, static_argnums=(1, 2))
def _sharded_optimize(graph, config, mesh):
    spec = PartitionSpec(AXIS)
    fn = jax.shard_map(
        lambda g: optimize(g, config, validate=False),
        mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False,
    )
    return fn(graph)


def sharded_optimize(
    graph: RoomPoseGraph, config: OptimizerConfig | None = None, *, mesh: Mesh | None = None
) -> tuple[RoomPoseGraph, OptimizeInfo]:
    """:func:`lexisg_jax.optimize` of a stacked graph with the stack split over ``mesh``
    (dense or CG solves per device; no sparse plan); returns host (numpy) arrays."""
    config = OptimizerConfig() if config is None else config
    if graph.node_mask.ndim != 2:
        raise LexisgError("graph: sharded_optimize needs a stacked graph (stack_graphs)")
    _validate(graph)
    mesh = scene_mesh() if mesh is None else mesh
    s = int(graph.node_mask.shape[0])
    out = _sharded_optimize(shard_scenes(graph, mesh), config, mesh)
    return jax.tree.map(lambda x: _gather(x)[:s], out)
