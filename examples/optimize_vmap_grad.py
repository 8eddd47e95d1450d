# %% [markdown]
# # Differentiable, batched Sim(3) room-graph alignment
#
# Only `lexisg_jax` (no torch, no front-end): random room pose graphs (a SIMULATED walk through
# rooms with loop closures and noise on rotation, translation and scale) are solved one at a
# time and as a stack in one `vmap`ped call, and a function of the solved poses is
# differentiated with respect to every edge measurement and weight (implicit gradients at the
# optimum, not unrolled iterations).
#
#     python examples/optimize_vmap_grad.py      # or run this notebook

# %%
import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import jax_dataclasses as jdc
import matplotlib.pyplot as plt
import numpy as np

import lexisg_jax as lx
from lexisg_jax.random_graphs import random_room_graph

SMALL = os.environ.get("LEXISG_EXAMPLE_SIZE") == "small"
OUT = Path(os.environ.get("LEXISG_EXAMPLE_OUT", "example_out"))
OUT.mkdir(parents=True, exist_ok=True)
ROOMS = 8 if SMALL else 16

# %% [markdown]
# ## One graph

# %%
sample = random_room_graph(ROOMS, seed=0)
graph = sample.graph
print("cost before", float(lx.cost(graph)))
solved, info = lx.optimize(graph, lx.OptimizerConfig())
print("cost after ", float(info.final_cost), "iterations", int(info.iterations), "converged", bool(info.converged))

# %% [markdown]
# ## A batch of graphs of different true sizes, padded to one bucket, solved in one compiled call

# %%
sizes = [5, 6, 7, 8] if SMALL else [12, 20, 28, 32]
graphs = [random_room_graph(n, seed=s, node_capacity=max(sizes), edge_capacity=2 * max(sizes)).graph
          for s, n in enumerate(sizes)]
solved_batch, infos = lx.optimize(lx.stack_graphs(graphs))
print("final costs", np.asarray(infos.final_cost).round(3))
print("converged  ", np.asarray(infos.converged))

# %% [markdown]
# ## Gradients through the alignment
#
# `loss` is the squared distance between the solved position of the last room and its ground
# truth. Its gradient with respect to every edge measurement and every edge's square-root
# information comes from the implicit function theorem at the optimum.

# %%
last = sample.num_rooms - 1
target = sample.ground_truth.translation()[last]


def loss(measured, sqrt_info):
    edges = jdc.replace(graph.edges, measured=lx.Sim3(measured), sqrt_info=sqrt_info)
    out, _ = lx.optimize(jdc.replace(graph, edges=edges), validate=False)
    return jnp.sum((out.poses.translation()[last] - target) ** 2)


g_meas, g_info = jax.grad(loss, argnums=(0, 1))(graph.edges.measured.wxyz_xyz_logs, graph.edges.sqrt_info)
print("finite gradients:", bool(jnp.all(jnp.isfinite(g_meas))), bool(jnp.all(jnp.isfinite(g_info))))

# %% [markdown]
# Which edges move the last room? The gradient's size per edge (transitions in blue, loop
# closures in orange; padded slots are zero).

# %%
m = sample.num_edges
kind = np.asarray(graph.edges.kind)[:m]
size_meas = np.linalg.norm(np.asarray(g_meas)[:m], axis=1)
size_info = np.linalg.norm(np.asarray(g_info)[:m].reshape(m, -1), axis=1)
colors = np.where(kind == lx.EdgeKind.LOOP_CLOSURE, "tab:orange", "tab:blue")
fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
axes[0].bar(np.arange(m), size_meas, color=colors)
axes[0].set_title("|d loss / d measurement| per edge")
axes[1].bar(np.arange(m), size_info, color=colors)
axes[1].set_title("|d loss / d sqrt_info| per edge")
for ax in axes:
    ax.set_xlabel("edge")
    ax.set_yscale("log")
fig.tight_layout()
fig.savefig(OUT / "alignment_gradients.png")
