# %% [markdown]
# # Mapping a synthetic apartment end to end
#
# What `lexisg demo` does, in brief, with the Python API: a procedural 3-room apartment, a
# rendered walkthrough, LEXI-SG and the sliding-window baseline run with the SIMULATED front end
# (`models/simulated/`: outputs derived from ground truth with model-like noise, not learned
# models), their ATE, the exported map and its pictures.
#
#     python examples/map_synthetic.py [output folder]      # or run this notebook

# %%
import os
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np

from lexisg_jax.export import export_all
from lexisg_jax.mapper.batch import map_sequence
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.evaluation import score_map
from lexisg_jax.mapper.sliding_window import map_sliding_window
from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.floorplan import FloorPlanConfig
from lexisg_jax.synthetic.sequence import CueThresholds, SyntheticSequence
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world
from lexisg_jax.viz import plot_timeline, plot_top_down
from models.simulated import SimulatedNoise, make_simulated_frontend

SMALL = os.environ.get("LEXISG_EXAMPLE_SIZE") == "small"
ARG = sys.argv[1] if len(sys.argv) > 1 and not sys.argv[1].startswith("-") else None
OUT = Path(ARG or os.environ.get("LEXISG_EXAMPLE_OUT", "example_out"))
OUT.mkdir(parents=True, exist_ok=True)
WIDTH, HEIGHT = (48, 36) if SMALL else (96, 72)

# %% [markdown]
# The apartment and its walkthrough (3 frames/s, one revisit), rendered.

# %%
world = make_world(WorldConfig(seed=0, plan=FloorPlanConfig(n_rooms=3)))
walk = plan_walkthrough(world, WalkthroughConfig(seed=0, revisits=1, fps=3.0))
seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(WIDTH, HEIGHT, 90.0),
                        thresholds=CueThresholds(door=0.25), cache_size=walk.num_frames + 1)
images = np.stack([seq.rgb(i) for i in range(walk.num_frames)])
print(walk.num_frames, "frames of", WIDTH, "x", HEIGHT)
fig, axes = plt.subplots(1, 6, figsize=(12, 2))
for ax, k in zip(axes, np.linspace(0, walk.num_frames - 1, 6).astype(int)):
    ax.imshow(images[k])
    ax.set_title(f"frame {k}, room {walk.room_ids[k]}", fontsize=8)
    ax.axis("off")
fig.savefig(OUT / "walkthrough_frames.png")

# %% [markdown]
# LEXI-SG and the sliding-window baseline on the same frames.

# %%
fe = make_simulated_frontend(seq, SimulatedNoise(seed=0))
config = MapperConfig(persistence=4, min_room_length=12, exit_persistence=3)  # tuned for 3 frames/s
result = map_sequence(images, fe.reconstructor, fe.cue_encoder, fe.segmenter, config,
                      timestamps=walk.timestamps, progress=True)
baseline = map_sliding_window(images, fe.reconstructor, fe.cue_encoder, None, config,
                              timestamps=walk.timestamps)
scores = score_map(result, walk.timestamps, walk.poses_c2w)
base = score_map(baseline, walk.timestamps, walk.poses_c2w)
print(f"LEXI-SG ATE {scores.ate_rmse:.4f} m ({len(result.live_rooms())} rooms), "
      f"sliding window ATE {base.ate_rmse:.4f} m ({len(baseline.live_rooms())} windows)  [simulated front end]")

# %% [markdown]
# The exported map, seen from above (points coloured by room, ground-truth trajectory), and the
# room timeline against the true rooms.

# %%
export_all(result, OUT)
top = plot_top_down(result, OUT / "map_top_down.png", gt_positions=walk.poses_c2w[:, :3, 3], align=scores.alignment)
timeline = plot_timeline(result, OUT / "room_timeline.png", gt_room_ids=walk.room_ids)
fig, axes = plt.subplots(1, 2, figsize=(14, 5))
for ax, path in zip(axes, (top, timeline)):
    ax.imshow(plt.imread(path))
    ax.axis("off")
fig.tight_layout()
print(f"outputs in {OUT}/")
