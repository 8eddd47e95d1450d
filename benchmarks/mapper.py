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
2. **Memory**: one ``--stream`` frame run (default 20,000), sampling every 1,000
   frames the process RSS (``/proc/self/status``), what the map itself holds (deep
   ``sys.getsizeof`` of the room and edge records, superseded ones included, the
   per-frame and optimiser logs and the room graph), glibc's ``mallinfo2`` (bytes in
   use, and free bytes malloc keeps), the live ``jax.Array`` count and the number of
   XLA compilations so far. Loop closure merges revisits, so the map stays a few
   rooms; RSS minus the map must stay flat. glibc's default of one malloc arena per
   thread (up to 8 x cores) lets freed memory pile up in arenas (RSS grows while
   bytes in use do not): compare with ``MALLOC_ARENA_MAX=2`` in the environment.

Run from the repository root::

    .venv/bin/python benchmarks/mapper.py            # ~3-6 min on a shared 2-core box
    .venv/bin/python benchmarks/mapper.py --frames 1000 --stream 5000 --repeats 1
    MALLOC_ARENA_MAX=2 .venv/bin/python benchmarks/mapper.py --frames 1000 --repeats 1 --stream 20000
"""

from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

# As the ``lexisg`` command does: single-threaded XLA and OpenBLAS (small kernels, shared CPU).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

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


def _deep_bytes(obj: object, seen: set) -> int:
    """``sys.getsizeof`` of ``obj`` and everything it holds (each object once)."""
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    size = sys.getsizeof(obj)  # a numpy array that owns its data includes the data
    if isinstance(obj, onp.ndarray):
        return size + (_deep_bytes(obj.base, seen) if obj.base is not None else 0)
    if isinstance(obj, jax.Array):
        return size + obj.nbytes
    if isinstance(obj, dict):
        return size + sum(_deep_bytes(k, seen) + _deep_bytes(v, seen) for k, v in obj.items())
    if isinstance(obj, (list, tuple, set, frozenset)):
        return size + sum(_deep_bytes(v, seen) for v in obj)
    if hasattr(obj, "__dict__"):
        size += _deep_bytes(vars(obj), seen)
    elif hasattr(obj, "__dataclass_fields__"):  # slotted dataclasses (graph pytrees)
        size += sum(_deep_bytes(getattr(obj, f), seen) for f in obj.__dataclass_fields__)
    return size


def _map_bytes(mapper: StreamingMapper) -> int:
    """Everything the map holds: the state (the scene graph pytree, the hysteresis state,
    the loop-closure database), the frame store beside it (per room and per edge,
    superseded ones included: their ids, poses and provenance), the per-frame log and
    the optimiser log, as Python objects with their arrays."""
    return _deep_bytes([mapper.state, mapper.store, mapper.pairs, mapper.labels, mapper.log, mapper.optimizer_log],
                       set())


def _map_bytes_apart(mapper: StreamingMapper) -> int:
    """:func:`_map_bytes` computed in a forked copy of the process, so the walk's own
    temporaries (a set of every object's id, which grows with the map) never enter this
    process's heap: measured in-process, they stayed behind as freed-but-kept memory
    and pinned small-object arenas, and showed up as growth beyond the map."""
    if not hasattr(os, "fork"):
        return _map_bytes(mapper)
    r, w = os.pipe()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # JAX's warning on fork: the child runs no XLA
        pid = os.fork()
    if pid == 0:  # the child only reads Python objects and array sizes
        try:
            os.close(r)
            os.write(w, str(_map_bytes(mapper)).encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 64):
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return int(data)


def _map_array_bytes(mapper: StreamingMapper) -> int:
    """Only the data bytes of the map's big arrays."""
    total = 0
    for r in mapper.result().rooms:
        for a in (r.frame_ids, r.local_poses, r.points, r.colors, r.features, r.images):
            total += 0 if a is None else a.nbytes
        total += sum(d.nbytes for d in r.boundary_depth.values())
        o = r.objects
        total += sum(x.nbytes for x in (o.poses, o.features, o.aabb, o.extents, o.points, o.point_object))
    for e in mapper.result().edges:
        total += sum(x.nbytes for x in (e.measured, e.sqrt_info, e.p_ids, e.q_ids, e.T_pq, e.pair_valid))
    total += sum(a.nbytes for a in mapper.log._data.values())
    return total


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


def _libc():
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = _MallInfo2
        return libc
    except (OSError, AttributeError):  # not glibc >= 2.33
        return None


_LIBC = _libc()


def _malloc_mb() -> tuple:
    """glibc ``malloc`` bytes in use (``uordblks + hblkhd``) and free but kept
    (``fordblks``), MB; NaN without glibc. Python's small objects (pymalloc arenas) and
    XLA's own mmaps are outside both."""
    if _LIBC is None:
        return float("nan"), float("nan")
    mi = _LIBC.mallinfo2()
    return (mi.uordblks + mi.hblkhd) / 2**20, mi.fordblks / 2**20


_COMPILES = [0]


def _count_compiles(event: str, duration: float, **_: object) -> None:
    if event == "/jax/core/compile/backend_compile_duration":  # one XLA executable built
        _COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count_compiles)


def _world(frames: int) -> FakeWorld:
    laps = (0, 1, 2, 3, 4, 5, 4, 3, 2, 1)
    visits = [laps[k % len(laps)] for k in range(frames // 40 + 1)]
    return FakeWorld(visits=tuple(visits), frames_per_room=40)


def _run(world: FakeWorld, frames: int, sample_every: int = 0, show=None):
    rec = FakeReconstructor(world, scale_std=0.05, drift_deg_per_m=0.3, pair_rot_deg=0.5, pair_trans=0.01)
    mapper = StreamingMapper(rec, FakeEncoder(world, noise=0.05), FakeSegmenter(world), CONFIG)
    samples = []
    t0 = time.perf_counter()
    for i in range(frames):
        mapper.add_frame(world.image(i), i, float(world.timestamps[i]))
        if sample_every and (i + 1) % sample_every == 0:
            used, free = _malloc_mb()
            samples.append((i + 1, _rss_mb(), _map_bytes_apart(mapper) / 2**20, _map_array_bytes(mapper) / 2**20,
                            used, free, mapper.live_room_count(), len(jax.live_arrays()), _COMPILES[0]))
            if show is not None:
                show(samples[-1])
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
    print(f"memory: {args.stream}-frame stream, sampled every 1000 frames; "
          f"MALLOC_ARENA_MAX={os.environ.get('MALLOC_ARENA_MAX', 'unset (glibc default: 8 x cores)')}")
    print("  map = deep size of the map's state (scene graph, detector, database) and frame store (rooms, edges incl.")
    print("  superseded ones), logs, walked in a forked copy of the process; arrays = their big arrays' data only;")
    print("  malloc used / free-kept from glibc mallinfo2")
    print("  jax_arrays = live jax.Array buffers; compiles = XLA compilations so far in the process")
    print("  frames  RSS_MB  map_MB  arrays_MB  RSS-map_MB  malloc_used_MB  malloc_free_MB  live_rooms  jax_arrays  compiles")

    def show(sample: tuple) -> None:
        n, rss, mb, arr, used, free, live, nja, nc = sample
        print(f"  {n:6d}  {rss:6.1f}  {mb:6.2f}  {arr:9.2f}  {rss - mb:10.1f}  {used:14.1f}  {free:14.1f}  {live:10d}"
              f"  {nja:10d}  {nc:8d}", flush=True)

    res, wall, samples = _run(world, args.stream, sample_every=1000, show=show)
    base = [s[1] - s[2] for s in samples]
    half = samples[len(samples) // 2 :]
    d_rss_map = (half[-1][1] - half[-1][2]) - (half[0][1] - half[0][2])
    d_used_map = (half[-1][4] - half[-1][2]) - (half[0][4] - half[0][2])
    d_free = half[-1][5] - half[0][5]
    print(f"  RSS-map: first {base[0]:.1f} MB, max {max(base):.1f} MB; over the second half "
          f"({half[0][0]}->{half[-1][0]}): RSS-map {d_rss_map:+.1f} MB, malloc_used-map {d_used_map:+.1f} MB, "
          f"malloc_free {d_free:+.1f} MB, map {half[-1][2] - half[0][2]:+.1f} MB; "
          f"mapper {res.timing.frames / res.timing.mapper:.0f} frames/s, wall {wall:.0f} s")
    span = half[-1][0] - half[0][0]
    print(f"  growth beyond the map over the second half: {d_rss_map * 1024 / span:.3f} KB per frame "
          f"(map {(half[-1][2] - half[0][2]) * 1024 / span:.3f} KB per frame)")
    if _LIBC is not None:  # experiment: how much of RSS is free memory malloc keeps
        rss0 = _rss_mb()
        _LIBC.malloc_trim(0)
        print(f"  after the run: RSS {rss0:.1f} MB, after malloc_trim(0) {_rss_mb():.1f} MB")


if __name__ == "__main__":
    main()
