"""Mapped scenes as pytrees: gradients and vmap.

Three small apartments (SIMULATED front end, `models/simulated/`: outputs derived from
ground truth with model-like noise, not learned models) are mapped by LEXI-SG. Each map's
`scene_graph` is a `SceneGraph` pytree; its keyframes are `(room node, camera-to-room pose)`
rows, so the ATE is a jittable function of the room graph. We differentiate one scene's ATE
with respect to every edge measurement (through `optimize`'s implicit gradient) and solve and
score all three scenes in one `jax.vmap`, stacked in one capacity bucket.

    python examples/map_grad_vmap.py      # LEXISG_EXAMPLE_SIZE=small for a quick run
"""

import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np

from lexisg_jax.graph import EdgeKind
from lexisg_jax.mapper.batch import map_sequence
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.map_state import keyframe_positions
from lexisg_jax.metrics.ate import ate
from lexisg_jax.optim import OptimizerConfig, optimize
from lexisg_jax.scene_graph import pad_scene_graph, stack_scene_graphs
from lexisg_jax.sim3 import Sim3
from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.floorplan import FloorPlanConfig
from lexisg_jax.synthetic.sequence import CueThresholds, SyntheticSequence
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world
from models.simulated import SimulatedNoise, make_simulated_frontend

SMALL = os.environ.get("LEXISG_EXAMPLE_SIZE") == "small"
WIDTH, HEIGHT = (48, 36) if SMALL else (96, 72)
CONFIG = MapperConfig(persistence=4, min_room_length=12, exit_persistence=3, lift_objects=False, node_capacity=16)
SOLVER = OptimizerConfig(robust_loss="huber", robust_scale=3.0, dense_max_dof=512)  # the mapper's


def mapped_scene(seed):
    world = make_world(WorldConfig(seed=seed, plan=FloorPlanConfig(n_rooms=3)))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=seed, revisits=1, fps=3.0))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(WIDTH, HEIGHT, 90.0),
                            thresholds=CueThresholds(door=0.25), cache_size=walk.num_frames + 1)
    fe = make_simulated_frontend(seq, SimulatedNoise(seed=seed))
    result = map_sequence(seq, fe.reconstructor, fe.cue_encoder, None, CONFIG, timestamps=walk.timestamps)
    return walk, result


scenes = [mapped_scene(s) for s in (0, 1, 2)]
for walk, result in scenes:
    print(result)

# One capacity bucket for the three scene graphs and their keyframe rows.

graphs = [r.scene_graph for _, r in scenes]
caps = [max(c) for c in zip(*[(g.rooms.node_mask.shape[0], g.rooms.edges.valid.shape[0], g.objects.mask.shape[0],
                               g.room_points.shape[0], g.object_points.shape[0]) for g in graphs])]
graphs = [pad_scene_graph(g, *caps) for g in graphs]
k = 1 << int(np.ceil(np.log2(max(r.keyframe_rows()[0].size for _, r in scenes))))
rows, gts = [], []
for walk, result in scenes:
    ids, kf = result.keyframe_rows(capacity=k)
    gt = np.zeros((k, 3))
    gt[: ids.size] = walk.poses_c2w[ids, :3, 3]
    rows.append(kf)
    gts.append(jnp.asarray(gt))


def scene_ate(rooms, keyframes, gt, delta):
    """ATE of the keyframes after re-solving with every edge measurement moved by ``delta``."""
    z = Sim3(rooms.edges.measured.wxyz_xyz_logs) @ Sim3.exp(delta)
    solved, _ = optimize(jdc.replace(rooms, edges=jdc.replace(rooms.edges, measured=z)), SOLVER, validate=False)
    return ate(gt, keyframe_positions(solved, keyframes), mask=keyframes.mask).rmse


zero = jnp.zeros((caps[1], 7))

# `jax.grad` of the first scene's ATE with respect to its edge measurements (tangent space):
# which edges would move the trajectory towards the truth.

value, grad = jax.value_and_grad(scene_ate, argnums=3)(graphs[0].rooms, rows[0], gts[0], zero)
valid = np.asarray(graphs[0].rooms.edges.valid)
kind = np.asarray(graphs[0].rooms.edges.kind)
print(f"ATE {float(value):.4f} m [simulated]; |d ATE / d edge| per live edge (kind):")
for e in np.flatnonzero(valid):
    print(f"  edge {e} ({'loop closure' if kind[e] == EdgeKind.LOOP_CLOSURE else 'transition'}): {np.linalg.norm(np.asarray(grad)[e]):.3e}")

# `jax.vmap` over the three scenes' stacked graphs: solve and score in one call.

stacked = stack_scene_graphs(graphs)
kfs = jax.tree.map(lambda *x: jnp.stack(x), *rows)
batched = jax.jit(jax.vmap(lambda g, kf, gt: scene_ate(g, kf, gt, zero)))(stacked.rooms, kfs, jnp.stack(gts))
print("ATE per scene (one vmapped call) [simulated]:", np.round(np.asarray(batched), 4).tolist())
