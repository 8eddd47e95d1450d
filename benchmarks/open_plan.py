"""Benchmark: the open-plan split, on against off, on open-plan and ordinary apartments.

SIMULATED inputs: seeded synthetic apartments (:mod:`lexisg_jax.synthetic`) rendered by
ray casting, and the simulated front end (``models/simulated/``: ground truth
corrupted by model-like noise, no learned model). Two sets of worlds with the same
seeds: ``open`` (``open_plan_prob=1``: the living room is joined to its neighbour by
a wide frameless opening, no doorway cue) and ``ordinary`` (``open_plan_prob=0``).

Each world is mapped once by LEXI-SG with the split on (``MapperConfig.open_plan_split``,
objects off) and scored through the product's own path,
:func:`lexisg_jax.mapper.evaluation.score_map` (ATE alignment, then Hydra's size-weighted
voxel room precision / recall at 10 cm and HOV-SG's bird's-eye ones at 5 cm, over the
rooms of the output: each open-plan area of a split room is a room,
:func:`lexisg_jax.rooms.open_plan.map_areas`). The split runs after reconstruction and
the mapper reads its labels nowhere else, so "off" is the same map with every
``RoomRecord.areas`` cleared (each room whole), scored the same way. Mean, spread
(standard deviation) and worst over the worlds.

Usage::

    python benchmarks/open_plan.py                    # 10 + 10 worlds, ~15-25 min on a shared 2-core VM
    python benchmarks/open_plan.py --scenes 2 --out open_plan_quick.md
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Dict, List

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import numpy as onp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import _machine  # noqa: E402

import paper_tables as pt  # noqa: E402

from lexisg_jax.mapper.config import MapperConfig  # noqa: E402
from lexisg_jax.scene_graph.areas import join_room_areas  # noqa: E402
from lexisg_jax.mapper.evaluation import score_map  # noqa: E402
from models.simulated import SimulatedNoise  # noqa: E402

METRICS = ("hydra_p", "hydra_r", "hovsg_p", "hovsg_r")
LABELS = {"hydra_p": "precision (Hydra)", "hydra_r": "recall (Hydra)", "hovsg_p": "precision (HOV-SG)",
          "hovsg_r": "recall (HOV-SG)"}


def _scores(result, scene: pt.Scene) -> Dict[str, float]:
    m = score_map(result, scene.walk.timestamps, scene.walk.poses_c2w, scene.gt_points, scene.boxes)
    return {"hydra_p": m.room_precision, "hydra_r": m.room_recall, "hovsg_p": m.hovsg_room_precision,
            "hovsg_r": m.hovsg_room_recall, "rooms": m.rooms_output}


def _whole(result):
    """The same map with every room whole (no open-plan areas)."""
    return dataclasses.replace(result, scene_graph=join_room_areas(result.scene_graph),
                               frames=[dataclasses.replace(f, areas=None) for f in result.frames])


def _build(seed: int, args: argparse.Namespace, open_plan: bool) -> pt.Scene:
    orig = pt.FloorPlanConfig

    def plan(**kw):
        return orig(**kw, open_plan_prob=1.0 if open_plan else 0.0)

    pt.FloorPlanConfig = plan  # build_scene draws FloorPlanConfig(n_rooms=...)
    try:
        return pt.build_scene(seed, args)
    finally:
        pt.FloorPlanConfig = orig


def _stats(vals: List[float]) -> str:
    v = onp.asarray(vals, float)
    return f"{v.mean():.3f} | {v.std():.3f} | {v.min():.3f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=10, help="worlds per kind (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rooms", type=int, default=3, help="rooms per apartment besides corridors (default 3)")
    p.add_argument("--verify-off", type=int, default=1,
                   help="worlds per kind also mapped with the split off, to check that they score as the cleared "
                        "map (default 1)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "open_plan.md"))
    args = p.parse_args(argv)
    # The quick preset of paper_tables: 2 fps, 64x48, 128-texel textures.
    args.fps, args.width, args.height, args.texture_size = 2.0, 64, 48, 128
    args.revisits, args.gt_points, args.openlex3d_density = 1, 100_000, 50.0
    command = "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(__file__, ROOT)] + sys.argv[1:])
    load0 = open("/proc/loadavg").read().split()[:3]
    t_start = time.perf_counter()
    rows: Dict[str, List[Dict[str, object]]] = {"open": [], "ordinary": []}
    verified: List[float] = []
    for kind in rows:
        for seed in range(args.seed, args.seed + args.scenes):
            sc = _build(seed, args, kind == "open")
            cfg = MapperConfig(persistence=max(3, round(1.3 * args.fps)),
                               min_room_length=max(10, round(4.2 * args.fps)),
                               exit_persistence=max(2, round(0.8 * args.fps)), open_plan_split=True)
            run = pt.run_mapper(sc, "lexisg", cfg, SimulatedNoise(seed=seed), objects=False)
            if run.scores is None:
                print(f"{kind} seed {seed}: failed ({run.error})", flush=True)
                continue
            on = _scores(run.result, sc)
            off = _scores(_whole(run.result), sc)
            if seed < args.seed + args.verify_off:  # a run with the split off scores as the cleared map
                plain = pt.run_mapper(sc, "lexisg", dataclasses.replace(cfg, open_plan_split=False),
                                      SimulatedNoise(seed=seed), objects=False)
                gap = max(abs(float(v) - float(off[k])) for k, v in _scores(plain.result, sc).items())
                verified.append(gap)
                print(f"{kind} seed {seed}: split-off run vs cleared map, largest score difference {gap:.2e}",
                      flush=True)
            n_split = sum(r.areas is not None for r in run.result.live_rooms())
            rows[kind].append({"seed": seed, "off": off, "on": on, "split": n_split,
                               "rooms": len(run.result.live_rooms()), "out": on["rooms"],
                               "gt": len(sc.boxes.unique_rooms)})
            print(f"{kind} seed {seed}: {n_split} of {len(run.result.live_rooms())} rooms split; "
                  + " ".join(f"{m} {off[m]:.3f}->{on[m]:.3f}" for m in METRICS), flush=True)
            sc.seq._cache.clear()
    wall = time.perf_counter() - t_start
    load1 = open("/proc/loadavg").read().split()[:3]

    md = ["# Open-plan split: room precision and recall, on against off", "",
          pt.SIMULATED_NOTE, "",
          f"Command: `{command}`  ",
          f"Machine: 2-core CPU VM, shared with other jobs ({platform.python_implementation()} "
          f"{platform.python_version()}); load average {' '.join(load0)} at the start, {' '.join(load1)} at the "
          f"end; {wall / 60:.1f} min in all.  ",
          f"Worlds: seeds {args.seed}..{args.seed + args.scenes - 1}, {args.rooms} rooms (+ corridor when 4 or more), "
          "one revisit, 2 fps, 64x48 pixels; `open`: every adjacent living/kitchen/dining pair joined open-plan; "
          "`ordinary`: doors only. One LEXI-SG run per world (objects off), scored by `score_map`: `on` is the "
          "map as the mapper returns it (each open-plan area a room of the output), `off` the same map with "
          "every room whole.", ""]
    for kind, rs in rows.items():
        if not rs:
            continue
        md += [f"## {kind} worlds ({len(rs)})", "",
               f"Rooms split: {sum(int(r['split']) for r in rs)} of {sum(int(r['rooms']) for r in rs)}, "
               f"{sum(int(r['out']) for r in rs)} rooms in the output with the split on "
               f"(ground-truth rooms: {sum(int(r['gt']) for r in rs)}).", "",
               "| metric | off: mean | std | worst | on: mean | std | worst | on - off: mean | worst |",
               "|---|---|---|---|---|---|---|---|---|"]
        for m in METRICS:
            a = [float(r["off"][m]) for r in rs]
            b = [float(r["on"][m]) for r in rs]
            d = onp.asarray(b) - onp.asarray(a)
            md.append(f"| {LABELS[m]} | {_stats(a)} | {_stats(b)} | {d.mean():+.3f} | {d.min():+.3f} |")
        md += ["", "Per world (off -> on):", "",
               "| seed | rooms | split | " + " | ".join(LABELS[m] for m in METRICS) + " |",
               "|---|---|---|" + "---|" * len(METRICS)]
        for r in rs:
            md.append(f"| {r['seed']} | {r['rooms']} | {r['split']} | " + " | ".join(
                f"{float(r['off'][m]):.3f} -> {float(r['on'][m]):.3f}" for m in METRICS) + " |")
        md.append("")
    if verified:
        md += [f"Check: {len(verified)} worlds were also mapped with the split off; their scores differ from the "
               f"cleared map's by at most {max(verified):.1e}.", ""]
    md += ["Worst is the lowest value over the worlds (the largest drop for on - off).", "",
           "Reading: Hydra's precision is size-weighted, so splitting a room can never lower it (each area's best "
           "ground-truth overlap is at least its part of the whole room's); recall can fall, because a ground-truth "
           "room cut in two is matched by its larger half only. HOV-SG's precision is an unweighted mean over "
           "predicted rooms and can fall either way. The mapper's own rooms are often already mixed (batches "
           "that run past a door, floor seen through doorways), so the split also fires on some rooms of the "
           "ordinary worlds; it is off by default (`MapperConfig(open_plan_split=True)` turns it on) because it "
           "trades recall for precision there too."]
    out = _machine.write_report(md, args.out)
    print(f"wrote {out} ({wall:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
