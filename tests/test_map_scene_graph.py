"""A mapped scene as a SceneGraph pytree: what it holds, its ATE differentiated with respect
to the edge measurements (through ``optimize``'s implicit gradient), and ``jax.vmap`` over
several mapped scenes stacked in one capacity bucket.

Scenes come from the symbolic fake world (``tests/test_mapper_fakes.py``) with a noisy
fake reconstructor, so the ATE is not zero; the walk 0, 1, 2, 1, 0 closes loops.
"""

from __future__ import annotations

import jax
import jax_dataclasses as jdc
import numpy as onp
import pytest
from jax import numpy as jnp

from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.map_state import keyframe_positions
from lexisg_jax.metrics.ate import ate
from lexisg_jax.optim import OptimizerConfig, optimize
from lexisg_jax.scene_graph import (
    object_points_world,
    pad_scene_graph,
    room_points_world,
    stack_scene_graphs,
)
from lexisg_jax.sim3 import Sim3

from test_mapper_fakes import FakeReconstructor, FakeWorld, run_fake

CONFIG = MapperConfig(min_room_length=10, persistence=3)
SMALL = MapperConfig(min_room_length=10, persistence=3, node_capacity=8)  # small graphs: quicker compiles
SOLVER = OptimizerConfig(robust_loss="huber", robust_scale=3.0, dense_max_dof=512)


def _scene(seed: int, config: MapperConfig = CONFIG):
    world = FakeWorld(visits=(0, 1, 2, 1, 0), frames_per_room=40)
    rec = FakeReconstructor(world, scale_std=0.05, drift_deg_per_m=1.0, pair_rot_deg=1.0, pair_trans=0.02, seed=seed)
    return world, run_fake(world, reconstructor=rec, config=config)


def _sorted_rows(x):
    x = onp.asarray(x)
    return x[onp.lexsort(x.T[::-1])]


def test_the_scene_graph_holds_the_map():
    world, result = _scene(0)
    sg = result.scene_graph
    live = result.live_rooms()
    assert any(r.merged_from for r in result.rooms)
    assert int(onp.asarray(sg.rooms.node_mask).sum()) == len(live)
    # Room clouds in the world frame from the pytree equal the map's own.
    pts, owner = room_points_world(sg)
    ours = onp.asarray(pts)[onp.asarray(owner) >= 0]
    theirs, _, _ = result.merged_points_world()
    onp.testing.assert_allclose(_sorted_rows(ours), _sorted_rows(theirs), atol=1e-9)
    # Objects: one per live room, parented to its node, labels in the table.
    assert int(onp.asarray(sg.objects.mask).sum()) == sum(r.objects.count for r in live) > 0
    parents = set(onp.asarray(sg.objects.room)[onp.asarray(sg.objects.mask)].tolist())
    assert parents == {r.node for r in live if r.objects.count}
    assert set(result.labels.names) == {lab for r in live for lab in r.objects.labels}
    opts, oown = object_points_world(sg)
    assert onp.isfinite(onp.asarray(opts)[onp.asarray(oown) >= 0]).all()
    # Frame ranges of each live room node; keyframe positions from the pytree's poses.
    start = onp.asarray(sg.room_attrs.frame_start)
    assert all(start[r.node] == r.segment[0] for r in live)
    ids, kf = result.keyframe_rows()
    ids2, _, poses = result.keyframes()
    onp.testing.assert_array_equal(ids, ids2)
    onp.testing.assert_allclose(onp.asarray(keyframe_positions(sg.rooms, kf))[: ids.size], poses[:, 4:7], atol=1e-9)
    assert result.scene_graph is sg  # cached while the map is unchanged


def _ate_fn(kf, gt):
    def scene_ate(rooms, delta):
        """ATE of the keyframes after re-solving the graph with every edge measurement
        moved by ``delta`` (tangent, right-multiplied)."""
        z = Sim3(rooms.edges.measured.wxyz_xyz_logs) @ Sim3.exp(delta)
        solved, _ = optimize(jdc.replace(rooms, edges=jdc.replace(rooms.edges, measured=z)), SOLVER, validate=False)
        return ate(gt, keyframe_positions(solved, kf), mask=kf.mask).rmse
    return scene_ate


@pytest.mark.slow
def test_grad_of_a_mapped_scenes_ate_wrt_edge_measurements_and_vmap_over_scenes():
    scenes = [_scene(s, SMALL) for s in (0, 1, 2)]
    # One capacity bucket for all: rooms, edges, objects, points and keyframes.
    sgs = [r.scene_graph for _, r in scenes]
    caps = [max(int(x) for x in c) for c in zip(*[(s.rooms.node_mask.shape[0], s.rooms.edges.valid.shape[0],
                                                  s.objects.mask.shape[0], s.room_points.shape[0],
                                                  s.object_points.shape[0]) for s in sgs])]
    sgs = [pad_scene_graph(s, *caps) for s in sgs]
    k = max(r.keyframe_rows()[0].size for _, r in scenes)
    rows = [r.keyframe_rows(capacity=int(2 ** onp.ceil(onp.log2(k)))) for _, r in scenes]
    gts = []
    for (world, _), (ids, kf) in zip(scenes, rows):
        gt = onp.zeros((kf.mask.shape[0], 3))
        gt[: ids.size] = world.poses[ids, 4:7]
        gts.append(jnp.asarray(gt))
    e = caps[1]
    zero = jnp.zeros((e, 7))

    # jax.grad of one mapped scene's ATE with respect to its edge measurements.
    world, result = scenes[0]
    f = _ate_fn(rows[0][1], gts[0])
    value, grad = jax.value_and_grad(f, argnums=1)(sgs[0].rooms, zero)
    ids, _, poses = result.keyframes()
    direct = float(ate(jnp.asarray(world.poses[ids, 4:7]), jnp.asarray(poses[:, 4:7])).rmse)
    assert 1e-4 < float(value) and abs(float(value) - direct) < 1e-3 * max(direct, 1e-3), (float(value), direct)
    g = onp.asarray(grad)
    valid = onp.asarray(sgs[0].rooms.edges.valid)
    assert onp.isfinite(g).all() and onp.abs(g[valid]).max() > 0 and not g[~valid].any()
    # The gradient predicts a re-solve: central difference along a random tangent direction.
    v = onp.where(valid[:, None], onp.random.default_rng(0).normal(size=(e, 7)), 0.0)
    eps = 1e-4
    fd = (float(f(sgs[0].rooms, eps * jnp.asarray(v))) - float(f(sgs[0].rooms, -eps * jnp.asarray(v)))) / (2 * eps)
    assert abs(fd - float(onp.sum(g * v))) <= 0.05 * abs(fd) + 1e-6, (fd, float(onp.sum(g * v)))

    # jax.vmap over the three mapped scenes' graphs, stacked: equal to one at a time.
    stacked = stack_scene_graphs(sgs)
    kfs = jax.tree.map(lambda *x: jnp.stack(x), *[kf for _, kf in rows])
    batched = jax.vmap(lambda rooms, kf, gt: _ate_fn(kf, gt)(rooms, zero))(stacked.rooms, kfs, jnp.stack(gts))
    single = [float(_ate_fn(kf, gt)(s.rooms, zero)) for s, (_, kf), gt in zip(sgs, rows, gts)]
    onp.testing.assert_allclose(onp.asarray(batched), single, rtol=1e-6, atol=1e-9)
    assert len(set(onp.round(single, 6).tolist())) == 3  # three different scenes
