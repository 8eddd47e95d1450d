"""End to end on a small rendered apartment: render -> simulated front end -> mapper -> scores.

One 3-room apartment (no corridor), walked with one revisit at 3 frames/s and rendered
at 64 x 48 (about 210 frames); the hysteresis settings are scaled to that frame rate.
The simulated front end (models/simulated/) derives reconstructions from the ground
truth, so with its noise off the mapper must recover the trajectory exactly; cue
features come from the pixels. The claims over many worlds run on five fixed worlds
(marked slow) and on this fixture (cheap).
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


#: The fixed worlds of the many-world claims (the first five of the paper tables' --quick run).
CLAIM_SEEDS = (0, 1, 2, 3, 4)


def _quick_world_ates(seed: int):
    """ATE RMSE of LEXI-SG, rooms without loop closure and the sliding window on one world
    of ``benchmarks/paper_tables.py --quick`` (5 rooms + corridor, 2 fps, 64x48)."""
    world = make_world(WorldConfig(seed=seed, plan=FloorPlanConfig(n_rooms=5), texture_size=128))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=seed, revisits=1, fps=2.0))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(64, 48, 90.0), cache_size=walk.num_frames + 1)
    images = onp.stack([seq.rgb(i) for i in range(walk.num_frames)])
    config = MapperConfig(persistence=3, min_room_length=10, exit_persistence=2)
    noise = SimulatedNoise(seed=seed)
    out = {}
    for name, cfg, sliding in (("lexisg", config, False), ("no_lc", dataclasses.replace(config, loop_closure=False), False),
                               ("sliding", config, True)):
        out[name] = _run((seq, walk, images), noise, cfg, objects=False, sliding=sliding)[1].ate_rmse
    return out


@pytest.mark.slow
def test_end_to_end_claims_over_five_worlds():
    """What holds over the five fixed worlds (measured, not tuned; BENCHMARKS.md has the
    ten-world table): loop closure is no worse than none on at least four of them and
    better in the median; LEXI-SG's worst world stays under 0.3 m while the sliding
    window's worst is worse. Rooms beating the sliding window does NOT hold per world
    (two of five), so it is not asserted."""
    ates = {s: _quick_world_ates(s) for s in CLAIM_SEEDS}
    lc_ok = sum(ates[s]["lexisg"] <= ates[s]["no_lc"] for s in CLAIM_SEEDS)
    assert lc_ok >= 4, ates
    med = {k: float(onp.median([ates[s][k] for s in CLAIM_SEEDS])) for k in ("lexisg", "no_lc", "sliding")}
    assert med["lexisg"] < med["no_lc"], (med, ates)
    worst = {k: max(ates[s][k] for s in CLAIM_SEEDS) for k in ("lexisg", "no_lc", "sliding")}
    assert worst["lexisg"] < 0.3 and worst["lexisg"] < worst["sliding"], (worst, ates)


def test_default_noise_loop_closure_merges_and_is_no_worse(apartment):
    """The cheap single-world check of the claims above (the 3-room fixture)."""
    noise = SimulatedNoise(seed=SEED)
    rooms, s_rooms = _run(apartment, noise, objects=False)
    _, s_no_lc = _run(apartment, noise, dataclasses.replace(CONFIG, loop_closure=False), objects=False)
    assert any(r.merged_from for r in rooms.rooms)  # a revisited room was merged
    assert s_rooms.ate_rmse <= s_no_lc.ate_rmse, (s_rooms.ate_rmse, s_no_lc.ate_rmse)


def _visit(walk, room, start=0, count=24):
    """``count`` frame ids spread over the first run of frames in ``room`` from ``start``."""
    ids = onp.flatnonzero(walk.room_ids == room)
    ids = ids[ids >= start]
    run = ids[: onp.argmax(onp.diff(ids) > 1) + 1] if (onp.diff(ids) > 1).any() else ids
    return run[onp.linspace(0, len(run) - 1, count).round().astype(int)]


def test_merge_of_rooms_that_do_not_overlap_is_proposed_and_rejected():
    """Two rooms that never see each other are proposed for a merge (tau_s = -1: every
    stored room looks alike); the mapper's geometric verification rejects it. A revisit
    of one room, proposed the same way, is accepted (so the check can pass)."""
    from lexisg_jax.mapper.store import RoomFrames
    from lexisg_jax.mapper.streaming import StreamingMapper

    world = make_world(WorldConfig(seed=3, plan=FloorPlanConfig(n_rooms=5), texture_size=128))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=3, revisits=2, fps=3.0))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(64, 48, 90.0), cache_size=walk.num_frames + 1)
    fe = make_simulated_frontend(seq, SimulatedNoise(seed=3))
    config = dataclasses.replace(CONFIG, tau_s=-1.0, tau_r=1, loop_exclude_recent=0, lift_objects=False)
    rooms = [r.id for r in world.plan.rooms if not r.is_corridor]
    # the two rooms whose frames share the least
    a, b = min(((x, y) for x in rooms for y in rooms if x < y),
               key=lambda p: fe.reconstructor.covisibility(_visit(walk, p[0]), _visit(walk, p[1])))
    va, vb = _visit(walk, a), _visit(walk, b)
    assert fe.reconstructor.covisibility(va, vb) < 0.02

    def run(first, second):
        mapper = StreamingMapper(fe.reconstructor, fe.cue_encoder, None, config)
        for k, ids in enumerate((first, second)):
            imgs = onp.stack([seq.rgb(int(i)) for i in ids])
            feats = onp.asarray(fe.cue_encoder.encode_images(imgs))
            mapper._finalise_room(RoomFrames(id=k, frame_ids=onp.asarray(ids), segment=(int(ids[0]), int(ids[-1])),
                                             features=feats, images=imgs))
        return mapper

    m = run(va, vb)
    assert [(x, y) for x, y, _ in m.merge_rejections] == [(0, 1)], m.merge_rejections
    assert "overlap" in m.merge_rejections[0][2]
    assert not any(r.merged_from for r in m.rooms)
    # Positive control: a later visit of room a is merged with the first.
    later = onp.flatnonzero(walk.room_ids == a)
    later = later[later > va[-1] + 1]
    assert len(later), "the walk revisits room a"
    m2 = run(va, _visit(walk, a, start=int(later[0])))
    assert not m2.merge_rejections, m2.merge_rejections
    assert any(r.merged_from == (0, 1) for r in m2.rooms)
