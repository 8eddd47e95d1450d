"""Seeded synthetic Sim(3) room pose graphs: a walk through rooms with loop closures.

The generator imitates what LEXI-SG's back end sees (paper sections III.B-III.G):
a camera walks through the rooms of a building laid out on a grid; every room has
its own reference pose ``T_ri`` (world-from-room, ``Sim3``) whose scale is arbitrary
(monocular reconstruction); consecutive rooms are joined by *transition* edges and
some revisits of nearby rooms by *loop-closure* edges. Measurements are the true
relative poses perturbed by noise on rotation, translation and log-scale. The
initial guess chains the transition measurements from the anchor (odometry
initialisation), so it drifts in rotation, translation and scale.

Everything is drawn from ``numpy.random.default_rng(seed)``: the same seed gives the
same graph on every machine.

Example
-------
>>> sample = random_room_graph(32, seed=0)
>>> sample.graph.poses.wxyz_xyz_logs.shape[0] >= 32
True
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as onp
from jax import numpy as jnp
from jaxlie import SO3

from .graph import EdgeKind, RoomEdges, RoomPoseGraph
from .sim3 import Sim3

__all__ = ["RandomRoomGraph", "random_room_graph", "perturb_poses"]


@dataclass(frozen=True)
class RandomRoomGraph:
    """A synthetic room graph and the ground truth it was drawn from."""

    graph: RoomPoseGraph
    """The graph: initial poses (odometry chained), edges, masks, anchor."""
    ground_truth: Sim3
    """``(N,)`` true world-from-room poses (same capacity as ``graph.poses``)."""
    num_rooms: int
    """Number of real (unpadded) rooms."""
    num_edges: int
    """Number of real (unpadded) edges."""


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


def _walk(rng: onp.random.Generator, num_rooms: int, spacing: float) -> onp.ndarray:
    """Grid cells of a self-avoiding-where-possible walk, ``(num_rooms, 2)`` ints."""
    cells = [(0, 0)]
    visited = {(0, 0)}
    steps = [(1, 0), (-1, 0), (0, 1), (0, -1)]
    for _ in range(num_rooms - 1):
        x, y = cells[-1]
        free = [(x + dx, y + dy) for dx, dy in steps if (x + dx, y + dy) not in visited]
        if free:
            nxt = free[rng.integers(len(free))]
        else:  # boxed in: jump to a free neighbour of some visited cell
            order = rng.permutation(len(cells))
            nxt = None
            for k in order:
                cx, cy = cells[k]
                cand = [
                    (cx + dx, cy + dy)
                    for dx, dy in steps
                    if (cx + dx, cy + dy) not in visited
                ]
                if cand:
                    nxt = cand[rng.integers(len(cand))]
                    break
            assert nxt is not None
        cells.append(nxt)
        visited.add(nxt)
    return onp.asarray(cells, dtype=onp.float64) * spacing


def _pad(x: onp.ndarray, cap: int) -> jnp.ndarray:
    """``x`` padded with copies of its first row to ``cap`` rows, float64."""
    x = onp.asarray(x, onp.float64)
    return jnp.asarray(onp.concatenate([x, onp.broadcast_to(x[:1], (cap - x.shape[0],) + x.shape[1:])]))


#: Smallest bucket (rows) of the jitted Sim(3) algebra: graphs up to this size share one compilation.
_MIN_BUCKET = 64


@jax.jit
def _ground_truth(tilt, yaw, pos, log_s):
    rot = SO3.from_rpy_radians(tilt[:, 0], tilt[:, 1], yaw)
    gt = Sim3.from_rotation_translation_log_scale(rot, pos, log_s)
    return gt.wxyz_xyz_logs, gt.as_matrix()


@jax.jit
def _measure(gt_i, gt_j, noise):
    """``Z_ij = (T_i^-1 T_j) exp(noise)`` (parameters) and its matrices."""
    meas = (Sim3(gt_i).inverse() @ Sim3(gt_j) @ Sim3.exp(noise)).normalize()
    return meas.wxyz_xyz_logs, meas.as_matrix()


@jax.jit
def _from_matrix(mats):
    return Sim3.from_matrix(mats).normalize().wxyz_xyz_logs


def _sim3_np(params: onp.ndarray, dtype) -> Sim3:
    return Sim3(wxyz_xyz_logs=jnp.asarray(params, dtype=dtype))


def random_room_graph(
    num_rooms: int,
    seed: int = 0,
    *,
    loop_closure_fraction: float = 0.25,
    rotation_noise: float = 0.02,
    translation_noise: float = 0.05,
    log_scale_noise: float = 0.02,
    room_spacing: float = 6.0,
    room_log_scale_range: float = 0.7,
    node_capacity: int | None = None,
    edge_capacity: int | None = None,
    dtype=jnp.float64,
) -> RandomRoomGraph:
    """Draw a room pose graph.

    Parameters
    ----------
    num_rooms
        Number of rooms ``N >= 2`` visited by the walk (one node each).
    seed
        Seed of ``numpy.random.default_rng``.
    loop_closure_fraction
        Target number of loop closures as a fraction of ``N``; closures join
        rooms at most one grid cell apart that are not consecutive in the walk
        (fewer are made if there are not enough such pairs).
    rotation_noise, translation_noise, log_scale_noise
        Standard deviations of the measurement noise (radians per axis, metres in
        the frame of room ``i`` per axis, log-scale), also used for ``sqrt_info``.
    room_spacing
        Grid spacing of the floor plan in metres.
    room_log_scale_range
        True room log-scales are uniform in ``[-range, range]`` (monocular scale).
    node_capacity, edge_capacity
        Capacities (default: next power of two of the real counts); padded
        entries are masked out.
    dtype
        Floating dtype of every float array.

    Returns
    -------
    RandomRoomGraph
        ``graph.poses`` is the odometry-chained initial guess; the anchor is node 0,
        whose initial pose equals its true pose.
    """
    if num_rooms < 2:
        raise ValueError("num_rooms must be at least 2")
    rng = onp.random.default_rng(seed)
    n = int(num_rooms)

    # Ground truth: walk on a grid, yaw random, small tilt, arbitrary scale.
    xy = _walk(rng, n, room_spacing)
    pos = onp.concatenate([xy, rng.normal(0.0, 0.2, (n, 1))], axis=1)
    yaw = rng.uniform(-onp.pi, onp.pi, n)
    tilt = rng.normal(0.0, 0.05, (n, 2))
    log_s = rng.uniform(-room_log_scale_range, room_log_scale_range, n)
    bn = max(_MIN_BUCKET, _next_pow2(n))  # the Sim(3) algebra runs jitted on a few bucket shapes
    gt_params, gt_mats = (onp.asarray(x)[:n] for x in _ground_truth(_pad(tilt, bn), _pad(yaw, bn), _pad(pos, bn),
                                                                    _pad(log_s, bn)))

    # Edges: the walk, then loop closures between nearby non-consecutive rooms.
    ei = list(range(n - 1))
    ej = list(range(1, n))
    kinds = [EdgeKind.TRANSITION] * (n - 1)
    cand = []
    for a in range(n):
        d = onp.abs(xy[a + 2 :] - xy[a]).max(axis=1) if a + 2 < n else onp.zeros(0)
        for off in onp.nonzero(d <= room_spacing * 1.01)[0]:
            cand.append((a, a + 2 + int(off)))
    n_lc = min(len(cand), int(round(loop_closure_fraction * n)))
    if n_lc:
        for k in rng.choice(len(cand), size=n_lc, replace=False):
            a, b = cand[int(k)]
            ei.append(a)
            ej.append(b)
            kinds.append(EdgeKind.LOOP_CLOSURE)
    m = len(ei)

    # Measurements Z_ij = (T_i^-1 T_j) exp(noise).
    sig = onp.concatenate(
        [onp.full(3, translation_noise), onp.full(3, rotation_noise), [log_scale_noise]]
    )
    noise = rng.normal(0.0, 1.0, (m, 7)) * sig
    ia, ja = onp.asarray(ei), onp.asarray(ej)
    bm = max(_MIN_BUCKET, _next_pow2(m))
    meas_params, mats = (onp.asarray(x)[:m] for x in _measure(
        _pad(gt_params[ia], bm), _pad(gt_params[ja], bm), _pad(noise, bm)))

    # Initial guess: chain the transition measurements from the anchor.
    chain = onp.empty((n, 4, 4))
    chain[0] = gt_mats[0]
    for k in range(n - 1):
        chain[k + 1] = chain[k] @ mats[k]
    init = onp.array(_from_matrix(_pad(chain, bn)))[:n]
    init[0] = gt_params[0]

    cap_n = _next_pow2(n) if node_capacity is None else int(node_capacity)
    cap_e = _next_pow2(m) if edge_capacity is None else int(edge_capacity)
    if cap_n < n or cap_e < m:
        raise ValueError("capacity smaller than the graph")
    ident = onp.array([1.0, 0, 0, 0, 0, 0, 0, 0])

    def pad_rows(x: onp.ndarray, cap: int, fill: onp.ndarray) -> onp.ndarray:
        extra = onp.broadcast_to(fill, (cap - x.shape[0],) + x.shape[1:])
        return onp.concatenate([x, extra], axis=0)

    poses = pad_rows(init, cap_n, ident)
    gt_pad = pad_rows(gt_params, cap_n, ident)
    sqrt_info = onp.broadcast_to(onp.diag(1.0 / sig), (m, 7, 7))
    edges = RoomEdges(
        i=jnp.asarray(pad_rows(ia, cap_e, onp.array(0)), dtype=jnp.int32),
        j=jnp.asarray(pad_rows(ja, cap_e, onp.array(0)), dtype=jnp.int32),
        kind=jnp.asarray(
            pad_rows(onp.asarray(kinds), cap_e, onp.array(EdgeKind.ODOMETRY)),
            dtype=jnp.int32,
        ),
        measured=_sim3_np(pad_rows(meas_params, cap_e, ident), dtype),
        sqrt_info=jnp.asarray(pad_rows(sqrt_info, cap_e, onp.eye(7)), dtype=dtype),
        valid=jnp.asarray(onp.arange(cap_e) < m),
    )
    graph = RoomPoseGraph(
        poses=_sim3_np(poses, dtype),
        node_mask=jnp.asarray(onp.arange(cap_n) < n),
        anchor=jnp.asarray(0, dtype=jnp.int32),
        edges=edges,
    )
    return RandomRoomGraph(
        graph=graph, ground_truth=_sim3_np(gt_pad, dtype), num_rooms=n, num_edges=m
    )


def perturb_poses(
    graph: RoomPoseGraph,
    seed: int,
    *,
    max_rotation: float = onp.pi / 2,
    max_log_scale: float = float(onp.log(3.0)),
    translation_sigma: float = 1.0,
) -> RoomPoseGraph:
    """Perturb every non-anchor real node's initial pose on the right.

    Rotations by a uniformly random axis and an angle uniform in
    ``[0, max_rotation]``, log-scales by a uniform offset in
    ``[-max_log_scale, max_log_scale]``, translations by Gaussian noise.
    """
    rng = onp.random.default_rng(seed)
    n = graph.node_mask.shape[0]
    axis = rng.normal(size=(n, 3))
    axis /= onp.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, max_rotation, (n, 1))
    tang = onp.concatenate(
        [
            rng.normal(0.0, translation_sigma, (n, 3)),
            axis * angle,
            rng.uniform(-max_log_scale, max_log_scale, (n, 1)),
        ],
        axis=1,
    )
    keep = onp.asarray(graph.node_mask) & (onp.arange(n) != int(graph.anchor))
    tang = onp.where(keep[:, None], tang, 0.0)
    dtype = graph.poses.wxyz_xyz_logs.dtype
    p = graph.poses
    rot = p.rotation() @ SO3.exp(jnp.asarray(tang[:, 3:6], dtype=dtype))
    new = Sim3.from_rotation_translation_log_scale(
        rot,
        p.translation() + jnp.asarray(tang[:, :3], dtype=dtype),
        p.log_scale() + jnp.asarray(tang[:, 6], dtype=dtype),
    )
    return RoomPoseGraph(
        poses=new, node_mask=graph.node_mask, anchor=graph.anchor, edges=graph.edges
    )
