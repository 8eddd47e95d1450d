# %% [markdown]
# # A batched experiment: 64 scenes, a parameter sweep, one call
#
# `lexisg_jax.experiments` draws many SIMULATED scenes (room pose graphs of random walks with
# loop closures; per-frame transition-cue scores of the walk), stacks them in one capacity
# bucket, and solves and scores every scene at every grid point of a sweep in one compiled,
# `vmap`ped call. Here: measurement noise x Huber threshold, with the room-change hysteresis
# threshold replayed over the stored cue scores.
#
#     python examples/sweep_scenes.py      # or run this notebook

# %%
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np

import lexisg_jax as lx
from lexisg_jax import experiments as ex

SMALL = os.environ.get("LEXISG_EXAMPLE_SIZE") == "small"
OUT = Path(os.environ.get("LEXISG_EXAMPLE_OUT", "example_out"))
OUT.mkdir(parents=True, exist_ok=True)
SCENES, ROOMS = (8, (4, 6)) if SMALL else (64, (8, 16))

# %%
scenes = ex.make_scenes(SCENES, ROOMS, seed=0, outlier_fraction=0.2)
print(scenes.num_scenes, "scenes, node capacity", scenes.graph.node_mask.shape[1],
      "edge capacity", scenes.graph.edges.valid.shape[1])

# %% [markdown]
# One call: 4 noise levels x 3 Huber thresholds x 3 hysteresis thresholds = 36 grid points,
# each solving and scoring every scene.

# %%
t0 = time.perf_counter()
result = ex.sweep(
    scenes,
    lx.OptimizerConfig(robust_loss="huber"),
    noise_scale=[0.5, 1.0, 2.0, 4.0],
    robust_scale=[1.0, 3.0, 10.0],
    hysteresis={"threshold": [0.4, 0.5, 0.7]},
)
print(f"sweep of {len(result.settings)} settings x {scenes.num_scenes} scenes in {time.perf_counter() - t0:.1f} s "
      "(compile included)")
table = result.table()
print(table.head())

# %%
print(result.summary().round(4).to_string())

# %% [markdown]
# Room ATE against the noise level (mean over the scenes, with the spread and the worst scene),
# and the room-change detection against the hysteresis threshold.

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4))
rows = table[table["hysteresis.threshold"] == 0.5]
for k, group in rows.groupby("robust_scale"):
    stats = group.groupby("noise_scale").ate_rmse.agg(["mean", "std", "max"])
    axes[0].errorbar(stats.index, stats["mean"], yerr=stats["std"], capsize=3, label=f"Huber k = {k:g}")
    axes[0].plot(stats.index, stats["max"], ":", color=axes[0].lines[-1].get_color())
axes[0].plot(stats.index, rows.groupby("noise_scale").ate_initial.mean(), "k--", label="initial guess")
axes[0].set(xscale="log", yscale="log", xlabel="noise scale", ylabel="room ATE (m)",
            title="solved room ATE: mean, std, worst (dotted)")
axes[0].legend()
h = table[(table.noise_scale == 1.0) & (table.robust_scale == 1.0)].groupby("hysteresis.threshold")
axes[1].plot(h.boundary_precision.mean(), "o-", label="precision")
axes[1].plot(h.boundary_recall.mean(), "s-", label="recall")
axes[1].set(xlabel="hysteresis threshold", ylim=(0, 1.05), title="room changes on simulated cue scores")
axes[1].legend()
fig.tight_layout()
fig.savefig(OUT / "sweep_scenes.png")
table.to_csv(OUT / "sweep_scenes.csv", index=False)
