"""Benchmark: objects per ground-truth object before and after fusion across rooms.

SIMULATED inputs: seeded procedural apartments (``lexisg_jax.synthetic``) and the
simulated front end (``models/simulated/``: ground truth with model-like noise, no
learned model), mapped as the demo maps them (rooms, loop closure, the demo's
walking-time room cut). Per world and noise setting the mapper runs once with
fusion off; the "after" column is :func:`lexisg_jax.mapper.object_fusion.fuse_map_objects`
applied to that same map (what the mapper does at the end when fusion is on), so the
two differ by fusion only.

Reported per setting over the worlds: the map's object count against the ground
truth's *visible* objects (furniture instances seen in at least one frame; structure
excluded), the count ratio (mean, spread, worst), the number of ground-truth objects
claimed by more than one map object, and OpenLex3D top-5 frequencies (synonym /
clutter / incorrect / missing; 5 cm voxels) against the world's simulated OpenLex3D
ground truth (``lexisg_jax.metrics.synthetic_gt``), text features from the simulated
encoder, after the ATE alignment.

Usage::

    python benchmarks/object_fusion.py                        # 10 worlds, noise off and default
    python benchmarks/object_fusion.py --worlds 3 --noise zero --out fusion.md
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List

import numpy as onp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from scipy.spatial import cKDTree  # noqa: E402

from lexisg_jax.cli import _mapper_config, build_parser  # noqa: E402
from lexisg_jax.export.formats import openlex3d_triplet  # noqa: E402
from lexisg_jax.mapper.batch import map_sequence  # noqa: E402
from lexisg_jax.mapper.evaluation import score_map  # noqa: E402
from lexisg_jax.mapper.object_fusion import fuse_map_objects  # noqa: E402
from lexisg_jax.mapper.objects import apply_params  # noqa: E402
from lexisg_jax.metrics import PredictionTriplet, openlex3d_frequencies  # noqa: E402
from lexisg_jax.metrics.synthetic_gt import world_openlex3d_ground_truth  # noqa: E402
from lexisg_jax.synthetic import (  # noqa: E402
    FloorPlanConfig,
    PinholeCamera,
    SyntheticSequence,
    WalkthroughConfig,
    WorldConfig,
    make_world,
    plan_walkthrough,
)
from lexisg_jax.synthetic.groundtruth import STRUCTURE_CLASSES  # noqa: E402
from lexisg_jax.synthetic.sequence import CueThresholds  # noqa: E402
from models.simulated import SimulatedNoise, make_simulated_frontend  # noqa: E402


def _visible(world, seq) -> Dict[int, str]:
    seen = set()
    for i in range(seq.num_frames):
        seen |= set(onp.unique(seq.instance(i)).tolist())
    return {int(i): info.label for i, info in world.instances.items()
            if i in seen and info.label not in STRUCTURE_CLASSES}


def _assess(result, align, world, visible, ol_gt, prompts, text) -> Dict[str, float]:
    pts, inst, _, _ = world.sample_point_cloud(100_000, seed=0)
    tree = cKDTree(pts)
    claims: Dict[int, int] = {}
    count = 0
    for room in result.live_rooms():
        for k in range(room.objects.count):
            count += 1
            ids = inst[tree.query(apply_params(align, result.object_points_world(room, k)))[1]]
            ids = ids[onp.isin(ids, list(visible))]
            if ids.size:
                top = int(onp.bincount(ids).argmax())
                claims[top] = claims.get(top, 0) + 1
    tri = openlex3d_triplet(result)
    out = {"objects": count, "ratio": count / max(len(visible), 1),
           "claimed_twice": sum(1 for v in claims.values() if v > 1)}
    if tri.points.shape[0]:
        res = openlex3d_frequencies(PredictionTriplet(tri.embeddings, tri.index, apply_params(align, tri.points)),
                                    text, prompts, ol_gt, top_n=5)
        out.update({c: float(v) for c, v in res.freqs.items()})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=10)
    ap.add_argument("--rooms", type=int, default=4)
    ap.add_argument("--fps", type=float, default=3.0)
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--noise", choices=("zero", "default", "both"), default="both")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    settings = ["zero", "default"] if args.noise == "both" else [args.noise]
    demo_args = build_parser().parse_args(["demo", "--fps", str(args.fps)])
    cfg = _mapper_config(demo_args, fps=args.fps)
    cfg = dataclasses.replace(cfg, objects=dataclasses.replace(cfg.objects, fuse_across_rooms=False))
    rows: Dict[str, List[Dict[str, Dict[str, float]]]] = {s: [] for s in settings}
    t_all = time.perf_counter()
    for seed in range(1, args.worlds + 1):
        world = make_world(WorldConfig(seed=seed, plan=FloorPlanConfig(n_rooms=args.rooms)))
        walk = plan_walkthrough(world, WalkthroughConfig(seed=seed, revisits=1, fps=args.fps))
        seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(args.width, args.height, 90.0),
                                thresholds=CueThresholds(door=0.35), cache_size=walk.num_frames + 1)
        images = onp.stack([seq.rgb(i) for i in range(walk.num_frames)])
        visible = _visible(world, seq)
        ol_gt, prompts = world_openlex3d_ground_truth(world, seed=seed)
        for setting in settings:
            noise = SimulatedNoise.zero(seed=seed) if setting == "zero" else dataclasses.replace(
                SimulatedNoise(seed=seed), failure_prob=0.0)
            fe = make_simulated_frontend(seq, noise)
            text = onp.asarray(fe.cue_encoder.encode_text(list(prompts)), onp.float64)
            res = map_sequence(images, fe.reconstructor, fe.cue_encoder, fe.segmenter, cfg, timestamps=walk.timestamps)
            align = score_map(res, walk.timestamps, walk.poses_c2w).alignment
            before = _assess(res, align, world, visible, ol_gt, prompts, text)
            fused = fuse_map_objects(res, cfg.objects)
            after_rooms = [dataclasses.replace(r, objects=fused[r.id]) if r.id in fused else r for r in res.rooms]
            after = _assess(dataclasses.replace(res, rooms=after_rooms), align, world, visible, ol_gt, prompts, text)
            rows[setting].append({"before": before, "after": after, "visible": {"n": len(visible)}})
            print(f"seed {seed} noise {setting}: visible {len(visible)}, objects {before['objects']} -> "
                  f"{after['objects']}, claimed twice {before['claimed_twice']} -> {after['claimed_twice']}",
                  flush=True)
    wall = time.perf_counter() - t_all
    load = open("/proc/loadavg").read().split()[:3]
    lines = ["# One object per object: fusion across rooms and revisits", "",
             "Each room batch lifts its own objects, so an object seen from two rooms, or on two visits "
             "merged by a loop closure, came out two or three times. At the end of mapping, "
             "`lexisg_jax.mapper.object_fusion` fuses same-label objects whose points overlap in 3D (30 % of "
             "either object's points within 0.1 map units of the other's) into one, placed in the room that "
             "contains its centroid. Before = the mapper with fusion off; after = fusion applied to that same "
             "map. 'Visible GT' = furniture instances seen in at least one frame; 'claimed twice' = ground-truth "
             "objects that two or more map objects fall on (each map object's aligned points vote for the "
             "ground-truth instance of their nearest ground-truth points). OpenLex3D: top-5 category "
             "frequencies, 5 cm voxels, against the world's simulated OpenLex3D ground truth. "
             "Target: with noise off, the object count within 10 % of the visible ground truth.", "",
             f"`python benchmarks/object_fusion.py --worlds {args.worlds} --rooms {args.rooms} --fps {args.fps:g} "
             f"--width {args.width} --height {args.height} --noise {args.noise}`", "",
             f"SIMULATED front end. Machine: {platform.machine()} {os.cpu_count()}-core CPU VM, shared "
             f"(load average {' '.join(load)} at the end); {wall / 60:.1f} min in all. Worlds: seeds 1..{args.worlds}.",
             ""]
    cats = ("synonyms", "depictions", "vis_sim", "clutter", "incorrect", "missing")

    def stat(vals):
        return f"{statistics.mean(vals):.3f} ± {statistics.pstdev(vals):.3f}"

    for setting in settings:
        rs = rows[setting]
        lines += [f"Noise {setting} ({len(rs)} worlds):", "",
                  "| | objects (mean) | objects / visible GT: mean ± sd | worst | GT objects claimed twice (total) | "
                  + " | ".join(f"OpenLex3D {c}" for c in cats if c in rs[0]["after"]) + " |",
                  "|---|---|---|---|---|" + "---|" * sum(1 for c in cats if c in rs[0]["after"])]
        vis = statistics.mean(r["visible"]["n"] for r in rs)
        for phase in ("before", "after"):
            ratios = [r[phase]["ratio"] for r in rs]
            worst = max(ratios, key=lambda v: abs(v - 1.0))
            lines.append(f"| {phase} fusion | {statistics.mean(r[phase]['objects'] for r in rs):.1f} (GT visible {vis:.1f}) | "
                         f"{stat(ratios)} | {worst:.3f} | {sum(r[phase]['claimed_twice'] for r in rs)} | "
                         + " | ".join(stat([r[phase].get(c, float('nan')) for r in rs]) for c in cats if c in rs[0]["after"])
                         + " |")
        within = sum(1 for r in rs if abs(r["after"]["ratio"] - 1.0) <= 0.1)
        lines += ["", f"After fusion, {within} of {len(rs)} worlds are within 10 % of the visible ground-truth count.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
