"""Map a small synthetic apartment with the Python API (what ``lexisg demo`` does, in brief).

    python examples/map_synthetic.py [output folder]

Builds a 3-room apartment, renders a walkthrough at 96 x 72, runs LEXI-SG and the
sliding-window baseline with the SIMULATED front end (models/simulated.py: outputs
derived from ground truth with model-like noise, not learned models), prints their
ATE, and writes the outputs and the two pictures. About a minute on a laptop CPU.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as onp  # noqa: E402

from lexisg_jax.export import export_all  # noqa: E402
from lexisg_jax.mapper.batch import map_sequence  # noqa: E402
from lexisg_jax.mapper.config import MapperConfig  # noqa: E402
from lexisg_jax.mapper.evaluation import score_map  # noqa: E402
from lexisg_jax.mapper.sliding_window import map_sliding_window  # noqa: E402
from lexisg_jax.synthetic.camera import PinholeCamera  # noqa: E402
from lexisg_jax.synthetic.floorplan import FloorPlanConfig  # noqa: E402
from lexisg_jax.synthetic.sequence import CueThresholds, SyntheticSequence  # noqa: E402
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough  # noqa: E402
from lexisg_jax.synthetic.world import WorldConfig, make_world  # noqa: E402
from lexisg_jax.viz import plot_timeline, plot_top_down  # noqa: E402
from models.simulated import SimulatedNoise, make_simulated_frontend  # noqa: E402


def main(out: Path) -> None:
    world = make_world(WorldConfig(seed=0, plan=FloorPlanConfig(n_rooms=3)))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=0, revisits=1, fps=3.0))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(96, 72, 90.0),
                            thresholds=CueThresholds(door=0.25), cache_size=walk.num_frames + 1)
    images = onp.stack([seq.rgb(i) for i in range(walk.num_frames)])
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
    export_all(result, out)
    plot_top_down(result, out / "map_top_down.png", gt_positions=walk.poses_c2w[:, :3, 3], align=scores.alignment)
    plot_timeline(result, out / "room_timeline.png", gt_room_ids=walk.room_ids)
    print(f"outputs in {out}/")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("example_out"))
