# %% [markdown]
# # Learning edge weights through the optimiser
#
# The information weights of each edge kind (transition, loop closure) and residual group
# (translation, rotation, log-scale) are learned with optax by gradient descent on the room ATE
# of the solved graphs, differentiated through the solve (implicit function theorem). The
# SIMULATED front end here reports every edge with the same nominal noise, but its loop closures
# are really 4x noisier: the hand-set weights trust them too much. Learned on training scenes,
# compared on separate held-out scenes.
#
#     python examples/learn_edge_weights.py      # or run this notebook

# %%
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np

from lexisg_jax import experiments as ex
from lexisg_jax.experiments.learning import learn_edge_weights, scene_ate

SMALL = os.environ.get("LEXISG_EXAMPLE_SIZE") == "small"
OUT = Path(os.environ.get("LEXISG_EXAMPLE_OUT", "example_out"))
OUT.mkdir(parents=True, exist_ok=True)
TRAIN, TEST, ROOMS, STEPS = (2, 2, (4, 6), 2) if SMALL else (16, 32, (10, 16), 30)

# %%
train = ex.make_scenes(TRAIN, ROOMS, seed=0, loop_closure_noise=4.0)
test = ex.make_scenes(TEST, ROOMS, seed=1000, loop_closure_noise=4.0)
t0 = time.perf_counter()
learned = learn_edge_weights(train, steps=STEPS, learning_rate=0.1, progress=True)
print(f"{STEPS} Adam steps in {time.perf_counter() - t0:.1f} s (compile included)")
print(learned.table().round(3).to_string(index=False))

# %% [markdown]
# Held-out scenes (other seeds): room ATE with the hand-set weights and with the learned ones.

# %%
default, tuned = scene_ate(test), scene_ate(test, learned.log_weights)
for name, a in (("hand-set", default), ("learned", tuned)):
    print(f"{name:9s} ATE mean {a.mean():.4f} m  std {a.std():.4f}  worst {a.max():.4f}")
print(f"learned better on {(tuned < default).sum()} of {len(default)} held-out scenes")

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 4))
axes[0].plot(learned.loss_history, "o-")
axes[0].set(xlabel="Adam step", ylabel="mean training ATE (m)", title="training loss")
top = max(default.max(), tuned.max()) * 1.05
axes[1].scatter(default, tuned)
axes[1].plot([0, top], [0, top], "k--", lw=1)
axes[1].set(xlim=(0, top), ylim=(0, top), xlabel="hand-set weights: ATE (m)", ylabel="learned weights: ATE (m)",
            title="held-out scenes (below the line: learned is better)")
fig.tight_layout()
fig.savefig(OUT / "learned_weights.png")
