"""Benchmark: render a 6-room apartment walkthrough at 320x240 (RGB, depth, instance, class).

Target: RGB + z-depth + instance + class at >= 10 frames/s at 320x240 on the 2-core
CPU (1,500 frames in under 3 minutes). Frames are fully shaded: mip-mapped bilinear
textures, room lights with soft shadows (a second Embree ray per half-resolution
pixel), corner occlusion, exposure, vignetting, lens blur and sensor noise.

Usage::

    PYTHONPATH=. python benchmarks/render.py               # 150-frame runs, extrapolated
    PYTHONPATH=. python benchmarks/render.py --full        # also the whole 1,500 frames
    PYTHONPATH=. python benchmarks/render.py --frames 300 --repeats 5

It reports the wall-clock and the process CPU time per frame (the machine may be
shared: the load average is printed), the median over ``--repeats`` warm runs of ``--frames`` consecutive frames
taken evenly from the 1,500-frame walkthrough (so all rooms are represented), the raw
Embree ray rate of the same views, and the extrapolated time for 1,500 frames. World
generation and walkthrough planning are timed separately (done once per scene).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.floorplan import FloorPlanConfig
from lexisg_jax.synthetic.render import Renderer
from lexisg_jax.synthetic.sequence import frame_cues
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--full", action="store_true", help="also render all 1,500 frames once")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    world = make_world(WorldConfig(seed=args.seed, plan=FloorPlanConfig(n_rooms=6, style="apartment")))
    t1 = time.perf_counter()
    walk = plan_walkthrough(world, WalkthroughConfig(seed=args.seed, n_frames=1500))
    t2 = time.perf_counter()
    cam = PinholeCamera.from_fov(320, 240, 90.0)
    renderer = Renderer(world)
    picks = np.linspace(0, 1499, args.frames).astype(int)
    renderer.render(cam, walk.poses_c2w[0])  # warm-up (BVH build, ray cache)

    times, cpu_times, cue_times, cast_times = [], [], [], []
    for _ in range(args.repeats):
        s, c = time.perf_counter(), time.process_time()
        for i in picks:
            f = renderer.render(cam, walk.poses_c2w[i])
        times.append(time.perf_counter() - s)
        cpu_times.append(time.process_time() - c)
        frames = [(renderer.render(cam, walk.poses_c2w[i]), int(walk.room_ids[i])) for i in picks[:30]]
        s = time.perf_counter()
        for f, room in frames:
            frame_cues(world, f, room)
        cue_times.append((time.perf_counter() - s) / len(frames))
        rays = cam.pixel_rays().reshape(-1, 3)
        s = time.perf_counter()
        for i in picks[:30]:
            renderer.cast(walk.poses_c2w[i], rays)
        cast_times.append((time.perf_counter() - s) / 30)
    per_frame = statistics.median(times) / len(picks)
    fps = 1.0 / per_frame
    rays_per_s = cam.width * cam.height / statistics.median(cast_times)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()}")
    print(f"world: {len(world.plan.rooms)} rooms incl. corridor, {len(world.mesh.faces)} triangles, "
          f"{len(world.objects())} objects; make_world {t1 - t0:.2f} s, plan_walkthrough {t2 - t1:.2f} s")
    print(f"render 320x240: {per_frame * 1e3:.1f} ms/frame = {fps:.1f} frames/s "
          f"(median of {args.repeats} x {len(picks)} frames; runs {[round(t, 2) for t in times]} s)")
    cpu = statistics.median(cpu_times) / len(picks)
    print(f"render 320x240, CPU time of this process: {cpu * 1e3:.1f} ms/frame = {1 / cpu:.1f} frames/s "
          "(what one free core would give)")
    print(f"ray cast only: {statistics.median(cast_times) * 1e3:.1f} ms/frame = {rays_per_s / 1e6:.2f} M rays/s")
    print(f"per-frame cue ground truth: {statistics.median(cue_times) * 1e3:.1f} ms/frame")
    print(f"extrapolated 1,500 frames: {1500 * per_frame:.1f} s (target < 180 s)")
    if args.full:
        s = time.perf_counter()
        for i in range(1500):
            renderer.render(cam, walk.poses_c2w[i])
        full = time.perf_counter() - s
        print(f"full 1,500 frames: {full:.1f} s = {1500 / full:.1f} frames/s")


if __name__ == "__main__":
    main()
