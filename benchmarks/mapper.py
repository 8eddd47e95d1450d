"""Benchmark: the streaming mapper's own time per frame and its memory on a long stream.

The front end is the cheap symbolic fake of ``tests/test_mapper_fakes.py`` (8 x 8
images carrying their frame id, ground-truth reconstructions), so nearly all time is
the mapper's; the mapper's clock excludes every front-end call anyway
(``MapResult.timing.mapper = total - front_end``).

Two measurements:

1. **Throughput**: ``--frames`` frames (default 3,000) walking through 6 rooms in a
   loop (rooms every 40 frames, loop closures on every revisit, objects on, global
   optimisation after every room). Reported: mapper frames/s excluding front-end
   time, and the split (per-frame path, optimiser). The first pass compiles; the
   reported numbers are medians of ``--repeats`` warm passes.
2. **Memory**: one ``--stream`` frame run (default 20,000), sampling the process RSS
   (``/proc/self/status``) and the bytes the map itself holds (room records, edges,
   per-frame log) every 1,000 frames. Loop closure merges revisits, so the map stays
   a few rooms; RSS minus the map must stay flat.

Run from the repository root::

    .venv/bin/python benchmarks/mapper.py            # ~3-6 min on a shared 2-core box
    .venv/bin/python benchmarks/mapper.py --frames 1000 --stream 5000 --repeats 1
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

# As the ``lexisg`` command does: single-threaded XLA (small kernels, shared CPU).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as onp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from test_mapper_fakes import FakeEncoder, FakeReconstructor, FakeSegmenter, FakeWorld  # noqa: E402

from lexisg_jax.mapper.config import MapperConfig  # noqa: E402
from lexisg_jax.mapper.streaming import StreamingMapper  # noqa: E402

CONFIG = MapperConfig(min_room_length=10, persistence=3)


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _map_bytes(mapper: StreamingMapper) -> int:
    """Bytes of every array the map holds (rooms, edges, log)."""
    total = 0
    for r in mapper.rooms:
        for a in (r.frame_ids, r.local_poses, r.points, r.colors, r.features, r.images):
            total += 0 if a is None else a.nbytes
        total += sum(d.nbytes for d in r.boundary_depth.values())
        o = r.objects
        total += sum(x.nbytes for x in (o.poses, o.features, o.aabb, o.extents, o.points, o.point_object))
    for e in mapper.edges:
        total += sum(x.nbytes for x in (e.measured, e.sqrt_info, e.p_ids, e.q_ids, e.T_pq, e.pair_valid))
    total += sum(a.nbytes for a in mapper.log._data.values())
    return total


def _world(frames: int) -> FakeWorld:
    laps = (0, 1, 2, 3, 4, 5, 4, 3, 2, 1)
    visits = [laps[k % len(laps)] for k in range(frames // 40 + 1)]
    return FakeWorld(visits=tuple(visits), frames_per_room=40)


def _run(world: FakeWorld, frames: int, sample_every: int = 0):
    rec = FakeReconstructor(world, scale_std=0.05, drift_deg_per_m=0.3, pair_rot_deg=0.5, pair_trans=0.01)
    mapper = StreamingMapper(rec, FakeEncoder(world, noise=0.05), FakeSegmenter(world), CONFIG)
    samples = []
    t0 = time.perf_counter()
    for i in range(frames):
        mapper.add_frame(world.image(i), i, float(world.timestamps[i]))
        if sample_every and (i + 1) % sample_every == 0:
            samples.append((i + 1, _rss_mb(), _map_bytes(mapper) / 2**20, len(mapper.live_rooms()) if hasattr(mapper, "live_rooms") else sum(r.live for r in mapper.rooms)))
    result = mapper.finish()
    return result, time.perf_counter() - t0, samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stream", type=int, default=20000)
    args = ap.parse_args()

    world = _world(max(args.frames, args.stream))
    print(f"throughput: {args.frames} frames, fake front end, rooms of 40 frames, loop closure + objects on")
    _run(world, min(args.frames, 1000))  # compile pass (includes loop closures, so LM compiles)
    rows = []
    for k in range(args.repeats):
        res, wall, _ = _run(world, args.frames)
        t = res.timing
        rows.append((t.frames / t.mapper, t.mapper / t.frames * 1e3, t.optimizer, t.front_end, wall,
                     len(res.rooms), sum(1 for r in res.rooms if r.merged_from)))
        print(f"  pass {k}: mapper {rows[-1][0]:.0f} frames/s ({rows[-1][1]:.2f} ms/frame), optimiser "
              f"{t.optimizer:.2f} s, front end {t.front_end:.2f} s (excluded), wall {wall:.1f} s, "
              f"{rows[-1][5]} batches, {rows[-1][6]} merges")
    fps = statistics.median(r[0] for r in rows)
    print(f"median mapper throughput: {fps:.0f} frames/s ({1e3 / fps:.2f} ms/frame), excluding front-end time")
    no_opt = statistics.median(args.frames / max(r[1] * args.frames / 1e3 - r[2], 1e-9) for r in rows)
    print(f"median without the optimiser's time as well: {no_opt:.0f} frames/s")

    if args.stream <= 0:
        return
    print(f"memory: {args.stream}-frame stream, RSS and map bytes every 1000 frames")
    res, wall, samples = _run(world, args.stream, sample_every=1000)
    print("  frames  RSS_MB  map_MB  RSS-map_MB  live_rooms")
    for n, rss, mb, live in samples:
        print(f"  {n:6d}  {rss:6.1f}  {mb:6.2f}  {rss - mb:9.1f}  {live:5d}")
    base = [rss - mb for _, rss, mb, _ in samples]
    half = base[len(base) // 2 :]
    print(f"  RSS-map: first {base[0]:.1f} MB, max {max(base):.1f} MB, growth over the second half "
          f"{half[-1] - half[0]:+.1f} MB; mapper {res.timing.frames / res.timing.mapper:.0f} frames/s, wall {wall:.0f} s")


if __name__ == "__main__":
    main()
