"""End to end on a small rendered apartment: render -> simulated front end -> mapper -> scores.

One 3-room apartment (no corridor), walked with one revisit at 3 frames/s and rendered
at 64 x 48 (about 210 frames); the hysteresis settings are scaled to that frame rate.
The simulated front end (models/simulated.py) derives its outputs from the ground
truth, so with its noise off the mapper must recover the trajectory exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as onp
import pytest

from lexisg_jax.mapper.batch import map_sequence
from lexisg_jax.mapper.config import MapperConfig
from lexisg_jax.mapper.evaluation import score_map
from lexisg_jax.mapper.sliding_window import map_sliding_window
from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.floorplan import FloorPlanConfig
from lexisg_jax.synthetic.sequence import CueThresholds, SyntheticSequence
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world
from models.simulated import SimulatedNoise, make_simulated_frontend

SEED = 0
CONFIG = MapperConfig(persistence=4, min_room_length=12, exit_persistence=3)


@pytest.fixture(scope="module")
def apartment():
    world = make_world(WorldConfig(seed=SEED, plan=FloorPlanConfig(n_rooms=3)))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=SEED, revisits=1, fps=3.0))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(64, 48, 90.0),
                            thresholds=CueThresholds(door=0.25), cache_size=walk.num_frames + 1)
    images = onp.stack([seq.rgb(i) for i in range(walk.num_frames)])
    return seq, walk, images


def _run(apartment, noise, config=CONFIG, objects=True, sliding=False):
    seq, walk, images = apartment
    fe = make_simulated_frontend(seq, noise)
    run = map_sliding_window if sliding else map_sequence
    result = run(images, fe.reconstructor, fe.cue_encoder, fe.segmenter if objects else None,
                 config=config, timestamps=walk.timestamps)
    return result, score_map(result, walk.timestamps, walk.poses_c2w)


def _rooms_found(result, gt_rooms):
    """GT room id -> whether some live room's frames are mostly in that GT room."""
    fr = result.frame_rooms()
    majority = {rid: int(onp.bincount(gt_rooms[fr == rid]).argmax()) for rid in set(fr.tolist()) if rid >= 0}
    return {int(g): g in majority.values() for g in onp.unique(gt_rooms)}


def test_noise_off_recovers_trajectory_and_every_room(apartment):
    _, walk, _ = apartment
    result, scores = _run(apartment, SimulatedNoise.zero(seed=SEED))
    assert not result.failed_rooms()
    assert scores.keyframes > 100
    assert scores.ate_rmse < 0.01
    found = _rooms_found(result, walk.room_ids)
    assert len(found) == 3 and all(found.values()), found
    # Objects were lifted into the rooms, and live in room frames that follow the graph.
    assert sum(r.objects.count for r in result.live_rooms()) > 0


def test_default_noise_rooms_beat_sliding_window_and_loop_closure_helps(apartment):
    noise = SimulatedNoise(seed=SEED)
    rooms, s_rooms = _run(apartment, noise, objects=False)
    _, s_no_lc = _run(apartment, noise, dataclasses.replace(CONFIG, loop_closure=False), objects=False)
    _, s_window = _run(apartment, noise, objects=False, sliding=True)
    # Loop closure actually merged a revisited room in this walk.
    assert any(r.merged_from for r in rooms.rooms)
    assert s_rooms.ate_rmse < s_window.ate_rmse, (s_rooms.ate_rmse, s_window.ate_rmse)
    assert s_rooms.ate_rmse <= s_no_lc.ate_rmse, (s_rooms.ate_rmse, s_no_lc.ate_rmse)
