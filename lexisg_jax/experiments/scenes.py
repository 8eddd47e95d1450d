"""Many scenes' room graphs, stacked in capacity buckets, with what a sweep re-draws.

A :class:`SceneBatch` holds ``S`` scenes on a leading axis. Simulated scenes
(:func:`make_scenes`, from :func:`lexisg_jax.random_graphs.random_room_graph`) keep
the parts the measurements were drawn from, so a sweep can rebuild them inside one
compiled call at another noise level:

* ``relative``: the true relative pose ``T_i^-1 T_j`` of every edge,
* ``unit_noise``: the standard-normal draw of every edge (``Z = rel exp(sigma * eps)``,
  recovered exactly from the generated measurement),
* ``pair_noise`` / ``pair_outlier``: ``P`` per-frame pair estimates of every edge
  (inliers ``rel exp(sigma * eps_p)``, outliers ``rel exp(garbage)``), for sweeps of
  the transition-fusion settings (:func:`lexisg_jax.rooms.transition_edges.fuse_sim3`),
* ``cue_scores`` / ``boundaries``: a SIMULATED per-frame room-transition score of a
  walk through the scene's rooms (low inside a room, a burst at each door crossing,
  plus spurious spikes) and the true first frame of every room after the first, for
  replaying the hysteresis (:func:`lexisg_jax.rooms.hysteresis.run_hysteresis`).

Scenes read from files (:func:`scenes_from_graphs`, :func:`scenes_from_g2o`) keep
their measurements as they are (no noise re-draw, no fusion samples, no cue scores),
and ground truth only when it is given.
"""

from __future__ import annotations

from os import PathLike
from typing import Sequence

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp
from tqdm.auto import tqdm

from ..errors import LexisgError
from ..graph import EdgeKind, RoomPoseGraph, capacity_bucket, edge_capacity, node_capacity, pad_graph
from ..random_graphs import random_room_graph
from ..sim3 import Sim3
from .graphs import build_graphs
from .scene_batch import SceneBatch

__all__ = ["make_scenes", "scenes_from_graphs", "scenes_from_g2o"]

def _unit_noise(rel: onp.ndarray, measured: onp.ndarray, sig: onp.ndarray) -> onp.ndarray:
    """``eps`` with ``measured = rel exp(sig * eps)`` (edges along the first axis)."""
    d = (Sim3(jnp.asarray(rel)).inverse() @ Sim3(jnp.asarray(measured))).log()
    return onp.asarray(d) / sig


def _cue_walk(rng, num_rooms: int, frames_per_room: tuple[int, int], spikes_per_room: float):
    """SIMULATED transition scores of a walk through ``num_rooms`` rooms in order."""
    lengths = rng.integers(frames_per_room[0], frames_per_room[1] + 1, num_rooms)
    starts = onp.concatenate([[0], onp.cumsum(lengths)])
    t = int(starts[-1])
    scores = onp.clip(0.15 + 0.08 * rng.standard_normal(t), 0.0, 1.0)
    for b in starts[1:-1]:  # door crossing: a burst of 6 high frames around the boundary
        w = slice(max(b - 3, 0), b + 3)
        scores[w] = onp.clip(0.8 + 0.08 * rng.standard_normal(scores[w].shape), 0.0, 1.0)
    for _ in range(rng.poisson(spikes_per_room * num_rooms)):  # spurious spikes, 1-3 frames
        s = int(rng.integers(0, t))
        scores[s : s + int(rng.integers(1, 4))] = 0.6 + 0.3 * rng.random()
    return scores, starts[1:-1]


def _scene_arrays(sample, seed: int, sig: onp.ndarray, pairs: int, outlier_fraction: float,
                  frames_per_room, spikes_per_room) -> dict:
    g = sample.graph
    rng = onp.random.default_rng([seed, 0x5CE7E])
    gt = onp.asarray(sample.ground_truth.wxyz_xyz_logs)
    i, j = onp.asarray(g.edges.i), onp.asarray(g.edges.j)
    rel = onp.asarray((Sim3(jnp.asarray(gt[i])).inverse() @ Sim3(jnp.asarray(gt[j]))).normalize().wxyz_xyz_logs)
    meas = onp.asarray(g.edges.measured.wxyz_xyz_logs)
    eps = _unit_noise(rel, meas, onp.concatenate([onp.full(3, sig[0]), onp.full(3, sig[1]), [sig[2]]]))
    eps[~onp.asarray(g.edges.valid)] = 0.0
    e = rel.shape[0]
    scores, bounds = _cue_walk(rng, sample.num_rooms, frames_per_room, spikes_per_room)
    return dict(
        relative=rel, unit_noise=eps, pair_noise=rng.standard_normal((e, pairs, 7)),
        pair_outlier=rng.random((e, pairs)) < outlier_fraction, cue_scores=scores, boundaries=bounds,
    )


def _pad_to(x: onp.ndarray, n: int, fill) -> onp.ndarray:
    x = onp.asarray(x)
    tail = onp.broadcast_to(onp.asarray(fill, x.dtype), (n - x.shape[0],) + x.shape[1:])
    return onp.concatenate([x, tail], axis=0)


def _stack(graphs: Sequence[RoomPoseGraph], ground_truth, parts: list[dict], num_rooms, seeds,
           sigma, has_gt, simulated: bool) -> SceneBatch:
    nc = capacity_bucket(max(node_capacity(g) for g in graphs))
    ec = capacity_bucket(max(edge_capacity(g) for g in graphs))
    padded = [pad_graph(g, nc, ec) for g in graphs]
    graph = jax.tree.map(lambda *xs: jnp.stack(xs), *padded)
    ident = onp.array([1.0, 0, 0, 0, 0, 0, 0, 0])
    tc = capacity_bucket(max(len(p["cue_scores"]) for p in parts), minimum=1)
    dtype = graph.poses.wxyz_xyz_logs.dtype
    f = lambda x: jnp.asarray(onp.stack(x), dtype)  # noqa: E731
    return SceneBatch(
        graph=graph,
        ground_truth=f([_pad_to(g, nc, ident) for g in ground_truth]),
        has_ground_truth=jnp.asarray(has_gt, bool),
        relative=f([_pad_to(p["relative"], ec, ident) for p in parts]),
        unit_noise=f([_pad_to(p["unit_noise"], ec, 0.0) for p in parts]),
        sigma=f(sigma),
        noise_factor=f([_pad_to(p["noise_factor"], ec, 1.0) for p in parts]),
        pair_noise=f([_pad_to(p["pair_noise"], ec, 0.0) for p in parts]),
        pair_outlier=jnp.asarray(onp.stack([_pad_to(p["pair_outlier"], ec, False) for p in parts])),
        cue_scores=f([_pad_to(p["cue_scores"], tc, 0.0) for p in parts]),
        num_frames=jnp.asarray([len(p["cue_scores"]) for p in parts], jnp.int32),
        boundaries=jnp.asarray(onp.stack([_pad_to(p["boundaries"], nc, -1) for p in parts]), jnp.int32),
        num_rooms=jnp.asarray(num_rooms, jnp.int32),
        seeds=jnp.asarray(seeds, jnp.int64 if jax.config.jax_enable_x64 else jnp.int32),
        simulated=simulated,
    )


def make_scenes(
    num_scenes: int,
    num_rooms: int | tuple[int, int] = (12, 24),
    *,
    seed: int = 0,
    rotation_noise: float = 0.02,
    translation_noise: float = 0.05,
    log_scale_noise: float = 0.02,
    loop_closure_fraction: float = 0.25,
    loop_closure_noise: float = 1.0,
    pairs: int = 16,
    outlier_fraction: float = 0.2,
    frames_per_room: tuple[int, int] = (30, 60),
    spikes_per_room: float = 0.5,
    dtype=jnp.float64,
    progress: bool = True,
) -> SceneBatch:
    """Draw ``num_scenes`` SIMULATED scenes and stack them in one capacity bucket.

    Scene ``k`` is ``random_room_graph(n_k, seed + k, ...)`` with ``n_k`` rooms (the
    given number, or drawn uniformly from the ``(low, high)`` range), plus ``pairs``
    pair estimates per edge (a fraction ``outlier_fraction`` of them outliers) and a
    simulated cue-score walk (see the module docstring). ``loop_closure_noise``
    multiplies the true noise of the loop-closure measurements while their square-root
    information stays the nominal one (a front end whose loop closures are worse than
    it reports). A tqdm bar shows the host-side generation when ``progress``.
    """
    if num_scenes < 1:
        raise LexisgError("num_scenes: must be at least 1")
    lo, hi = (num_rooms, num_rooms) if isinstance(num_rooms, int) else num_rooms
    if not 2 <= lo <= hi:
        raise LexisgError(f"num_rooms: need 2 <= low <= high, got {num_rooms}")
    if pairs < 1:
        raise LexisgError("pairs: must be at least 1")
    rng = onp.random.default_rng(seed)
    counts = rng.integers(lo, hi + 1, num_scenes)
    sig = onp.array([translation_noise, rotation_noise, log_scale_noise], float)
    graphs, gts, parts = [], [], []
    for k in tqdm(range(num_scenes), desc="scenes", disable=not progress):
        sample = random_room_graph(
            int(counts[k]), seed + k, loop_closure_fraction=loop_closure_fraction,
            rotation_noise=rotation_noise, translation_noise=translation_noise,
            log_scale_noise=log_scale_noise, dtype=dtype,
        )
        graphs.append(sample.graph)
        gts.append(onp.asarray(sample.ground_truth.wxyz_xyz_logs))
        part = _scene_arrays(sample, seed + k, sig, pairs, outlier_fraction, frames_per_room,
                             spikes_per_room)
        kind = onp.asarray(sample.graph.edges.kind)
        part["noise_factor"] = onp.where(kind == EdgeKind.LOOP_CLOSURE, loop_closure_noise, 1.0)
        parts.append(part)
    batch = _stack(graphs, gts, parts, counts, onp.arange(num_scenes) + seed,
                   onp.broadcast_to(sig, (num_scenes, 3)), onp.ones(num_scenes, bool), True)
    if loop_closure_noise != 1.0:  # the stored graphs carry the true (scaled) noise
        batch = jdc.replace(batch, graph=jax.jit(build_graphs)(batch))
    return batch


def scenes_from_graphs(
    graphs: Sequence[RoomPoseGraph], ground_truth: Sequence[Sim3 | None] | None = None
) -> SceneBatch:
    """Stack graphs (e.g. read from files) as scenes; ``ground_truth[k]`` (``Sim3``
    of graph ``k``'s node capacity, or ``None``) enables the ATE of scene ``k``."""
    graphs = list(graphs)
    if not graphs:
        raise LexisgError("graphs: nothing to stack")
    gt_list = list(ground_truth) if ground_truth is not None else [None] * len(graphs)
    if len(gt_list) != len(graphs):
        raise LexisgError(f"ground_truth: {len(gt_list)} entries for {len(graphs)} graphs")
    gts, parts, has = [], [], []
    for k, (g, gt) in enumerate(zip(graphs, gt_list)):
        n = node_capacity(g)
        if gt is not None and tuple(gt.wxyz_xyz_logs.shape) != (n, 8):
            raise LexisgError(f"ground_truth[{k}]: shape {tuple(gt.wxyz_xyz_logs.shape)}, expected ({n}, 8)")
        gts.append(onp.asarray(g.poses.wxyz_xyz_logs if gt is None else gt.wxyz_xyz_logs))
        has.append(gt is not None)
        e = edge_capacity(g)
        parts.append(dict(
            relative=onp.asarray(g.edges.measured.wxyz_xyz_logs), unit_noise=onp.zeros((e, 7)),
            noise_factor=onp.ones(e),
            pair_noise=onp.zeros((e, 1, 7)), pair_outlier=onp.zeros((e, 1), bool),
            cue_scores=onp.zeros(1), boundaries=onp.zeros(0, int),
        ))
    rooms = [int(onp.asarray(g.node_mask).sum()) for g in graphs]
    return _stack(graphs, gts, parts, rooms, onp.full(len(graphs), -1), onp.zeros((len(graphs), 3)),
                  onp.asarray(has), False)


def scenes_from_g2o(
    paths: Sequence[str | PathLike[str]],
    ground_truth_paths: Sequence[str | PathLike[str] | None] | None = None,
) -> SceneBatch:
    """Read g2o files as scenes; a ground-truth g2o file's vertices (same ids, same
    order) give the ATE reference of its scene."""
    from ..io.g2o import read_g2o

    graphs, gts = [], []
    gt_paths = list(ground_truth_paths) if ground_truth_paths is not None else [None] * len(paths)
    for path, gt_path in zip(paths, gt_paths):
        g, ids = read_g2o(path)
        graphs.append(g)
        if gt_path is None:
            gts.append(None)
            continue
        ref, ref_ids = read_g2o(gt_path, node_capacity=node_capacity(g))
        if not onp.array_equal(onp.asarray(ref_ids)[: len(ids)], onp.asarray(ids)):
            raise LexisgError(f"ground_truth_paths: {gt_path} has other vertex ids than {path}")
        gts.append(ref.poses)
    return scenes_from_graphs(graphs, gts)
