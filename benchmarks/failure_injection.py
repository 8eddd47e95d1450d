"""Benchmark: does one failed reconstruction displace the rest of the map?

For each of ``--worlds`` procedural apartments (world seed ``k``, noise seed ``k``), the
simulated front end maps the walkthrough twice with the same noise:

* **clean**: no reconstruction fails (``failure_prob = 0``);
* **injected**: the same run, except that one reconstruction call fails the way the
  simulated reconstructor reports a failure (``SimulatedNoise.failure_prob``, here set to 1
  for that call only: every pose but the anchor, the depth and the points NaN). The call is
  the middle one of the clean run's reconstruction calls, chosen before the injected run and
  without looking at any result.

Both runs are scored with the keyframe ATE (evo's association and Sim(3) alignment, as
``lexisg eval``); the claim is ``ATE(injected) <= 2 x ATE(clean)`` for every world. The
report gives each world's two ATEs, their ratio, the keyframes scored, the rooms and how the
failed room shows in the map, then the mean, spread and worst ratio.

Everything here is SIMULATED (procedural worlds, simulated front end derived from ground
truth with model-like noise). Objects are not lifted (they do not enter the ATE).

Run from the repository root::

    python benchmarks/failure_injection.py                 # 20 worlds (tens of minutes on 2 cores)
    python benchmarks/failure_injection.py --quick         # 3 small worlds, a few minutes
    python benchmarks/failure_injection.py --write         # also write benchmarks/results/failure_injection.md
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as onp  # noqa: E402

import _machine  # noqa: E402  (benchmarks/_machine.py)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lexisg_jax.mapper.batch import map_sequence  # noqa: E402
from lexisg_jax.mapper.config import MapperConfig  # noqa: E402
from lexisg_jax.mapper.evaluation import score_map  # noqa: E402
from lexisg_jax.synthetic.camera import PinholeCamera  # noqa: E402
from lexisg_jax.synthetic.floorplan import FloorPlanConfig  # noqa: E402
from lexisg_jax.synthetic.sequence import CueThresholds, SyntheticSequence  # noqa: E402
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough  # noqa: E402
from lexisg_jax.synthetic.world import WorldConfig, make_world  # noqa: E402
from models.simulated import SimulatedNoise, SimulatedReconstructor, make_simulated_frontend  # noqa: E402

BOUND = 2.0


class _FailOneCall:
    """The simulated reconstructor, except that call number ``fail_at`` (0-based) goes to a
    copy of it with ``failure_prob = 1`` (same noise otherwise, same image index): that one
    batch comes back as the simulated front end's failed reconstruction."""

    def __init__(self, clean: SimulatedReconstructor, fail_at: int | None) -> None:
        self._clean = clean
        self._failing = SimulatedReconstructor(
            clean.source, dataclasses.replace(clean.noise, failure_prob=1.0), index=clean._index
        )
        self.fail_at = fail_at
        self.calls: list[tuple[int, int, bool]] = []  # (first frame, frames, failed)

    def reconstruct(self, images, frame_ids):
        fail = len(self.calls) == self.fail_at
        recon, record = (self._failing if fail else self._clean).reconstruct_with_record(images, frame_ids)
        ids = onp.asarray(record.frame_ids)
        self.calls.append((int(ids.min()), int(ids.size), bool(record.failed)))
        return recon

    def relative_pose(self, images_p, images_q):
        return self._clean.relative_pose(images_p, images_q)

    def __getattr__(self, name):
        return getattr(self._clean, name)


def _config(fps: float) -> MapperConfig:
    """The demo's room-cut settings for ``fps`` (as ``lexisg demo``), objects off."""
    return MapperConfig(
        persistence=max(3, round(1.3 * fps)), min_room_length=max(10, round(4.2 * fps)),
        exit_persistence=max(2, round(0.8 * fps)), lift_objects=False,
    )


def _map(seq, walk, fe, recon, cfg):
    result = map_sequence(seq, recon, fe.cue_encoder, None, cfg, timestamps=walk.timestamps)
    if not result.live_rooms():
        return result, float("nan"), 0
    s = score_map(result, walk.timestamps, walk.poses_c2w)
    return result, s.ate_rmse, s.keyframes


def run_world(seed: int, rooms: int, size: tuple[int, int], fps: float) -> dict:
    world = make_world(WorldConfig(seed=seed, plan=FloorPlanConfig(n_rooms=rooms)))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=seed, revisits=1, fps=fps))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(*size, 90.0), thresholds=CueThresholds(door=0.35),
                            cache_size=walk.num_frames + 1)
    cfg = _config(fps)
    noise = SimulatedNoise(seed=seed, failure_prob=0.0)
    out = {"seed": seed, "frames": walk.num_frames}
    for name in ("clean", "injected"):
        fe = make_simulated_frontend(seq, noise)
        fail_at = None if name == "clean" else out["calls_clean"] // 2
        recon = _FailOneCall(fe.reconstructor, fail_at)
        t0 = time.perf_counter()
        result, ate, keyframes = _map(seq, walk, fe, recon, cfg)
        out[f"wall_{name}"] = time.perf_counter() - t0
        out[f"ate_{name}"] = ate
        out[f"keyframes_{name}"] = keyframes
        out[f"rooms_{name}"] = len(result.live_rooms())
        out[f"failed_rooms_{name}"] = len(result.failed_rooms())
        out[f"calls_{name}"] = len(recon.calls)
        if fail_at is not None:
            first, count, failed = recon.calls[fail_at]
            assert failed, "the injected call did not fail"
            out["failed_batch"] = f"frames {first}..{first + count - 1}"
    out["ratio"] = out["ate_injected"] / out["ate_clean"]
    return out




def report(rows: list[dict], args, load: str, wall: float) -> str:
    ratios = [r["ratio"] for r in rows]
    worst = max(rows, key=lambda r: r["ratio"])
    n_over = sum(x > BOUND for x in ratios)
    cmd = "python benchmarks/failure_injection.py" + (" --quick" if args.quick else f" --worlds {args.worlds}")
    lines = [
        *_machine.report_head("One failed reconstruction against the same run without it (simulated)",
                              f"{cmd} --write"),
        f"Machine: {_machine.describe()}, shared with other jobs (load average {load}); XLA single-threaded. "
        f"{len(rows)} worlds, {wall / 60:.0f} min of mapping.",
        "",
        f"Input (SIMULATED): procedural apartments of {args.rooms} rooms besides the corridor (world seed = noise "
        f"seed = k for k = {min(r['seed'] for r in rows)}..{max(r['seed'] for r in rows)}), walked at {args.fps:g} frames/s with one revisit, "
        f"{args.width} x {args.height} pixels; the simulated front end with its default noise and no random "
        "failures; the demo's room-cut settings, loop closure on, objects off. Each world is mapped twice: "
        "**clean** (nothing fails) and **injected** (the middle reconstruction call of the clean run fails the way "
        "the simulated reconstructor reports a failure: every pose but the anchor, the depth and the points NaN). "
        "ATE: keyframe ATE RMSE after Sim(3) alignment (evo's), over the keyframes that have a pose.",
        "",
        "| world | frames | failed batch | ATE clean (m) | ATE injected (m) | ratio | rooms clean / injected (failed) |",
        "|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['frames']} | {r['failed_batch']} | {r['ate_clean']:.4f} | {r['ate_injected']:.4f} | "
            f"{r['ratio']:.2f} | "
            f"{r['rooms_clean']} / {r['rooms_injected']} ({r['failed_rooms_injected']}) |"
        )
    spread = statistics.stdev(ratios) if len(ratios) > 1 else 0.0
    lines += [
        "",
        f"Ratio ATE(injected) / ATE(clean) over {len(rows)} worlds: mean **{statistics.mean(ratios):.2f}**, "
        f"standard deviation {spread:.2f}, median {statistics.median(ratios):.2f}, range "
        f"{min(ratios):.2f}..{max(ratios):.2f}; worst **{worst['ratio']:.2f}** (world {worst['seed']}: "
        f"{worst['ate_clean']:.4f} m -> {worst['ate_injected']:.4f} m). Bound {BOUND:g}x: "
        + ("**met** in every world." if n_over == 0 else f"**not met** in {n_over} of {len(rows)} worlds."),
        "",
        "What it means: a ratio near 1 says the failed batch cost only its own frames (they have no pose and are "
        "not scored) and the rooms after it stayed where they belong; a ratio far above 1 says the failure "
        "displaced the rest of the map (the rooms after it were placed through a weak or wrong link). Where the "
        "injected run has no failed room, the failed call spanned the frames of two visits (a loop-closure merge's "
        "verification reconstruction): the merge is refused instead of a room being marked failed. "
        "A ratio below 1 comes from a different map (other room cuts and links after the failure), not from the "
        "failure helping.",
    ]
    return "\n".join(lines) + "\n"


_LINE = re.compile(
    r"world (?P<seed>\d+): (?P<frames>\d+) frames, failed (?P<failed_batch>frames \d+\.\.\d+); ATE clean "
    r"(?P<ate_clean>[\d.na]+) m, injected (?P<ate_injected>[\d.na]+) m, ratio (?P<ratio>[\d.na]+); rooms "
    r"(?P<rooms_clean>\d+) / (?P<rooms_injected>\d+) \((?P<failed_rooms_injected>\d+) failed\); "
    r"(?P<wall_clean>[\d.]+) s \+ (?P<wall_injected>[\d.]+) s"
    r"(?:; keyframes (?P<keyframes_clean>\d+) / (?P<keyframes_injected>\d+))?(?:; load (?P<load>[\d.]+))?"
)


def _line(r: dict) -> str:
    """One world's result as one log line (``--from-logs`` reads these back)."""
    return (f"world {r['seed']}: {r['frames']} frames, failed {r['failed_batch']}; ATE clean {r['ate_clean']:.4f} m, "
            f"injected {r['ate_injected']:.4f} m, ratio {r['ratio']:.2f}; rooms {r['rooms_clean']} / "
            f"{r['rooms_injected']} ({r['failed_rooms_injected']} failed); "
            f"{r['wall_clean']:.0f} s + {r['wall_injected']:.0f} s; "
            f"keyframes {r['keyframes_clean']} / {r['keyframes_injected']}; load {_machine.load()}")


def _rows_from_logs(paths: list[str]) -> list[dict]:
    rows: dict = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            m = _LINE.match(line)
            if m:
                r = {k: v for k, v in m.groupdict().items() if v is not None}
                for k in ("seed", "frames", "rooms_clean", "rooms_injected", "failed_rooms_injected",
                          "keyframes_clean", "keyframes_injected"):
                    if k in r:
                        r[k] = int(r[k])
                for k in ("ate_clean", "ate_injected", "wall_clean", "wall_injected"):
                    r[k] = float(r[k])
                r["ratio"] = r["ate_injected"] / r["ate_clean"]  # full precision, not the log's rounding
                rows[r["seed"]] = r
    return [rows[k] for k in sorted(rows)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=20)
    ap.add_argument("--first", type=int, default=0, help="first world seed (to split a sweep across processes)")
    ap.add_argument("--rooms", type=int, default=4)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--fps", type=float, default=3.0)
    ap.add_argument("--quick", action="store_true", help="3 worlds of 3 rooms at 48 x 36")
    ap.add_argument("--from-logs", nargs="+", default=None, metavar="LOG",
                    help="build the report from the per-world lines of earlier runs' output instead of running")
    ap.add_argument("--write", action="store_true", help="write benchmarks/results/failure_injection.md")
    args = ap.parse_args()
    if args.quick:
        args.worlds, args.rooms, args.width, args.height = 3, 3, 48, 36
    if args.from_logs:
        rows = _rows_from_logs(args.from_logs)
        loads = [float(r["load"]) for r in rows if "load" in r]
        load = f"between {min(loads):.1f} and {max(loads):.1f} after the worlds that recorded it" if loads else "not recorded"
        wall = sum(r["wall_clean"] + r["wall_injected"] for r in rows)
        args.worlds = len(rows)
    else:
        load0 = _machine.load()
        t0 = time.perf_counter()
        rows = []
        for k in range(args.first, args.first + args.worlds):
            r = run_world(k, args.rooms, (args.width, args.height), args.fps)
            rows.append(r)
            print(_line(r), flush=True)
        load, wall = f"{load0} at the start, {_machine.load()} at the end", time.perf_counter() - t0
    text = report(rows, args, load, wall)
    print(text)
    if args.write:
        (ROOT / "benchmarks" / "results" / "failure_injection.md").write_text(text)


if __name__ == "__main__":
    main()
