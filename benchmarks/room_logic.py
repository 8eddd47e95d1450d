"""Room-level mapping logic: hysteresis sweep, edge fusion, loop-closure similarity.

Run from the repository root:

    .venv/bin/python benchmarks/room_logic.py            # default: 15 warm runs each
    .venv/bin/python benchmarks/room_logic.py --repeats 31

Three workloads, float64 throughout, each one jitted call:

1. *hysteresis*: :func:`lexisg_jax.rooms.hysteresis.run_hysteresis` over 100,000 frames for
   64 parameter sets (threshold, persistence, min_room_length and decay all vary) in
   one ``jax.vmap`` over the parameter axis;
2. *fusion*: :func:`lexisg_jax.rooms.transition_edges.estimate_transition_edge` on 10,000
   pairs (eq. 2 for every pair, then the robust Sim(3) mean), 30 % outliers; also
   :func:`~lexisg_jax.rooms.transition_edges.fuse_sim3` alone on the same 10,000 estimates;
3. *loop closure*: :func:`lexisg_jax.rooms.loop_closure.detect_loop_closure` of one
   60-image room against a database of 200 rooms of 60 images, 1024-d features.

Prints one markdown table: compile time (first call, including tracing), warm
median and min/max over ``--repeats`` runs (each ``block_until_ready``), and whether
the warm median meets the 50 ms target. The machine is shared with other jobs, so
the minimum is the better estimate of the cost and the median the honest number.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as onp  # noqa: E402
from jax import numpy as jnp  # noqa: E402

from lexisg_jax.rooms.hysteresis import hysteresis_params, run_hysteresis  # noqa: E402
from lexisg_jax.rooms.loop_closure import RoomDatabase, detect_loop_closure  # noqa: E402
from lexisg_jax.protocols import PairEstimate  # noqa: E402
from lexisg_jax.sim3 import Sim3  # noqa: E402
from lexisg_jax.rooms.transition_edges import estimate_transition_edge, fuse_sim3  # noqa: E402

TARGET_MS = 50.0


def _time(fn, *args, repeats: int):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, times


def hysteresis_case(block=None, label=""):
    rng = onp.random.default_rng(0)
    frames, sets = 100_000, 64
    # A cue that comes and goes: rooms of ~200 frames with ~15-frame doorways, noise.
    cue = (onp.arange(frames) % 200) >= 185
    scores = jnp.asarray(onp.clip(0.8 * cue + rng.normal(0.0, 0.25, frames), 0.0, 1.0))
    params = hysteresis_params(
        threshold=rng.uniform(0.4, 0.7, sets),
        persistence=rng.integers(2, 10, sets),
        min_room_length=rng.integers(10, 60, sets),
        decay=rng.choice([0.5, 1.0, 2.0], sets),
    )
    fn = jax.jit(jax.vmap(lambda p: run_hysteresis(scores, p, block=block)[1]))

    def check(out):
        assert out.shape == (sets, frames) and bool(out.any())

    return "hysteresis: 100,000 frames x 64 parameter sets (one vmap)" + label, fn, (params,), check


def _pair_inputs(m: int):
    key = jax.random.split(jax.random.PRNGKey(1), 6)
    fi = fj = 60
    poses_i = Sim3.sample_uniform(key[0], (fi,))
    poses_j = Sim3.sample_uniform(key[1], (fj,))
    truth = Sim3.sample_uniform(key[2])
    p = jax.random.randint(key[3], (m,), 0, fi)
    q = jax.random.randint(key[4], (m,), 0, fj)
    tp = jax.tree.map(lambda a: a[p], poses_i)
    tq = jax.tree.map(lambda a: a[q], poses_j)
    t_pq = tp.inverse() @ truth @ tq @ Sim3.exp(0.01 * jax.random.normal(key[5], (m, 7)))
    junk = Sim3.sample_uniform(key[5], (m,))
    out = onp.random.default_rng(2).uniform(size=m) < 0.3
    t_pq = Sim3(jnp.where(jnp.asarray(out)[:, None], junk.wxyz_xyz_logs, t_pq.wxyz_xyz_logs))
    pairs = PairEstimate(T_pq=t_pq, confidence=jnp.ones(m), valid=jnp.ones(m, bool))
    return poses_i, poses_j, p, q, pairs


def fusion_case():
    m = 10_000
    poses_i, poses_j, p, q, pairs = _pair_inputs(m)
    fn = jax.jit(estimate_transition_edge)

    def check(edge):
        assert bool(edge.valid) and 0.25 < float(edge.outliers.mean()) < 0.35

    return (f"transition edge: eq. 2 + fusion of {m:,} pairs", fn,
            (poses_i, poses_j, p, q, pairs), check)


def fuse_only_case():
    m = 10_000
    poses_i, poses_j, p, q, pairs = _pair_inputs(m)
    from lexisg_jax.rooms.transition_edges import pair_room_transforms

    samples = jax.jit(pair_room_transforms)(poses_i, poses_j, p, q, pairs.T_pq)
    fn = jax.jit(lambda s: fuse_sim3(s))

    def check(edge):
        assert bool(edge.valid)

    return f"fuse_sim3 alone: {m:,} estimates", fn, (samples,), check


def loop_closure_case():
    rng = onp.random.default_rng(3)
    rooms, images, dim = 200, 60, 1024
    centres = rng.normal(size=(rooms, dim))
    feats = centres[:, None, :] + 0.15 * rng.normal(size=(rooms, images, dim))
    feats /= onp.linalg.norm(feats, axis=-1, keepdims=True)
    # Built directly (database_add copies the whole array per room); same layout.
    db = RoomDatabase(
        features=jnp.asarray(feats),
        image_mask=jnp.ones((rooms, images), bool),
        frame_ids=jnp.asarray(onp.arange(rooms * images, dtype=onp.int32).reshape(rooms, images)),
        node=jnp.arange(rooms, dtype=jnp.int32),
        room_mask=jnp.ones((rooms,), bool),
    )
    query = jnp.asarray(centres[17] + 0.15 * rng.normal(size=(images, dim)))
    fn = jax.jit(lambda d, f: detect_loop_closure(d, f))

    def check(cand):
        assert bool(cand.found) and int(cand.node) == 17

    return (
        f"loop closure: {images}-image room vs {rooms} rooms x {images} images, {dim}-d",
        fn,
        (db, query),
        check,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    print(f"jax {jax.__version__}, {platform.processor() or platform.machine()}, "
          f"devices {jax.devices()}, x64 {jax.config.jax_enable_x64}")
    print()
    print("| workload | compile (s) | warm median (ms) | warm min / max (ms) | <= 50 ms |")
    print("|---|---:|---:|---:|:---:|")
    plain = lambda: hysteresis_case(block=0, label=", plain scan for comparison")  # noqa: E731
    for case in (hysteresis_case, plain, fusion_case, fuse_only_case, loop_closure_case):
        name, fn, inputs, check = case()
        compile_s, times = _time(fn, *inputs, repeats=args.repeats)
        check(fn(*inputs))
        ms = [1e3 * t for t in times]
        med = statistics.median(ms)
        ok = "yes" if med <= TARGET_MS else "no"
        print(f"| {name} | {compile_s:.2f} | {med:.1f} | {min(ms):.1f} / {max(ms):.1f} | {ok} |",
              flush=True)


if __name__ == "__main__":
    main()
