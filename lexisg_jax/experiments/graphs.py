"""The room pose graphs an experiment's scenes give under a sweep's settings (jit-able):
measurements re-drawn at a noise scale, pair estimates fused with given fusion
settings, square-root information from the nominal noise."""

from __future__ import annotations

from typing import Any

import jax
import jax_dataclasses as jdc
from jax import numpy as jnp

from ..graph import RoomEdges, RoomPoseGraph
from ..rooms.hysteresis import HysteresisParams
from ..sim3 import Sim3
from ..rooms.transition_edges import EdgeFusionParams, fuse_sim3
from .scene_batch import OUTLIER_SIGMA, SceneBatch

__all__ = ["Knobs", "build_graphs"]


@jdc.pytree_dataclass
class Knobs:
    """Settings a sweep varies (each a scalar, or stacked along a grid axis)."""

    noise_scale: Any = 1.0
    robust_scale: Any = 1.0
    fusion: EdgeFusionParams | None = None
    hysteresis: HysteresisParams | None = None


def _tangent_sigma(sigma: jax.Array) -> jax.Array:
    """``(3,)`` (translation, rotation, log-scale) -> ``(7,)`` in tangent order."""
    return jnp.concatenate([jnp.repeat(sigma[:2], 3), sigma[2:]])


def _chain(meas: jax.Array, anchor_pose: jax.Array, num_rooms, n: int) -> jax.Array:
    """Initial guess: transitions ``0..n-2`` (edges ``k -> k+1``) chained from node 0."""
    e = meas.shape[0]
    ident = jnp.zeros(8, meas.dtype).at[0].set(1.0)

    def step(pose, k):
        z = meas[jnp.minimum(k, e - 1)]
        nxt = (Sim3(pose) @ Sim3(z)).normalize().wxyz_xyz_logs
        nxt = jnp.where(k + 1 < num_rooms, nxt, ident)
        return nxt, nxt

    _, rest = jax.lax.scan(step, anchor_pose, jnp.arange(n - 1))
    return jnp.concatenate([anchor_pose[None], rest], axis=0)


def _fused_edges(rel, pair_noise, pair_outlier, sig7, factor, params: EdgeFusionParams):
    """Fuse the ``P`` pair estimates of every edge: ``(E, 8)`` measured, ``(E, 7, 7)``."""
    garbage = jnp.asarray(
        [OUTLIER_SIGMA[0]] * 3 + [OUTLIER_SIGMA[1]] * 3 + [OUTLIER_SIGMA[2]], rel.dtype
    )
    noise = pair_noise * jnp.where(pair_outlier[..., None], garbage, sig7 * factor[:, None, None])

    def one(r, d):
        samples = Sim3(r[None]) @ Sim3.exp(d)
        fused = fuse_sim3(samples, None, params)
        return fused.measured.wxyz_xyz_logs, fused.sqrt_info

    return jax.vmap(one)(rel, noise)


def _one_graph(scene: SceneBatch, knobs: Knobs) -> RoomPoseGraph:
    """One scene's graph under ``knobs`` (unbatched ``scene`` fields)."""
    g = scene.graph
    if not scene.simulated:
        measured, sqrt_info, poses = g.edges.measured.wxyz_xyz_logs, g.edges.sqrt_info, g.poses.wxyz_xyz_logs
    else:
        sig7 = _tangent_sigma(scene.sigma) * knobs.noise_scale
        if knobs.fusion is None:
            noise = scene.unit_noise * sig7 * scene.noise_factor[:, None]
            measured = (Sim3(scene.relative) @ Sim3.exp(noise)).normalize().wxyz_xyz_logs
            sqrt_info = jnp.broadcast_to(jnp.diag(1.0 / sig7), g.edges.sqrt_info.shape)
        else:
            measured, sqrt_info = _fused_edges(
                scene.relative, scene.pair_noise, scene.pair_outlier, sig7, scene.noise_factor,
                knobs.fusion,
            )
        valid = g.edges.valid
        ident = jnp.zeros(8, measured.dtype).at[0].set(1.0)
        measured = jnp.where(valid[:, None], measured, ident)
        sqrt_info = jnp.where(valid[:, None, None], sqrt_info, jnp.eye(7, dtype=measured.dtype))
        poses = _chain(measured, scene.ground_truth[0], scene.num_rooms, g.node_mask.shape[0])
    sqrt_info = sqrt_info / knobs.robust_scale
    return RoomPoseGraph(
        poses=Sim3(poses), node_mask=g.node_mask, anchor=g.anchor,
        edges=RoomEdges(i=g.edges.i, j=g.edges.j, kind=g.edges.kind, measured=Sim3(measured),
                        sqrt_info=sqrt_info, valid=g.edges.valid),
    )


def build_graphs(scenes: SceneBatch, knobs: Knobs | None = None) -> RoomPoseGraph:
    """The stacked graphs the scenes give under ``knobs`` (jit-able)."""
    knobs = Knobs() if knobs is None else knobs
    return jax.vmap(_one_graph, in_axes=(0, None))(scenes, knobs)
