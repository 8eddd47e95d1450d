# %% [markdown]
# # Quickstart: a g2o pose graph in, solved, plotted
#
# Reads the 12-room SE(3) example graph `examples/data/rooms.g2o` (a seeded random walk through
# rooms with loop closures, initialised by chaining its noisy transitions), solves it with
# Levenberg-Marquardt and plots the room positions before and after, with the edges.
#
#     python examples/quickstart_optimize.py      # or run this notebook

# %%
import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np

import lexisg_jax as lx

HERE = Path.cwd() if "__file__" not in globals() else Path(__file__).resolve().parent
DATA = next(p for p in (HERE / "data", HERE.parent / "examples" / "data") if p.exists())
OUT = Path(os.environ.get("LEXISG_EXAMPLE_OUT", "example_out"))
OUT.mkdir(parents=True, exist_ok=True)

# %%
graph, vertex_ids = lx.read_g2o(DATA / "rooms.g2o")
config = lx.OptimizerConfig(mode="se3")
solved, info = lx.optimize(graph, config)
print(f"cost {float(info.initial_cost):.1f} -> {float(info.final_cost):.3f} in {int(info.iterations)} "
      f"LM steps; converged {bool(info.converged)}")
lx.write_g2o(OUT / "rooms_solved.g2o", solved, vertex_ids)

# %% [markdown]
# Room positions seen from above: the chained initial guess drifts; the solved graph closes the
# loops (loop-closure edges dashed).

# %%
live = np.asarray(graph.node_mask)
edges = graph.edges
fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
for ax, g, title in zip(axes, (graph, solved), ("initial (chained odometry)", "solved")):
    xyz = np.asarray(g.poses.translation())
    for i, j, kind, ok in zip(np.asarray(edges.i), np.asarray(edges.j), np.asarray(edges.kind), np.asarray(edges.valid)):
        if ok:
            ax.plot(xyz[[i, j], 0], xyz[[i, j], 1], "--" if kind == lx.EdgeKind.LOOP_CLOSURE else "-", color="0.6", lw=1)
    ax.scatter(xyz[live, 0], xyz[live, 1], c=np.arange(live.sum()), cmap="viridis", zorder=3)
    ax.set_title(title)
    ax.set_xlabel("x (m)")
    ax.set_aspect("equal")
axes[0].set_ylabel("y (m)")
fig.tight_layout()
fig.savefig(OUT / "quickstart_rooms.png")
