"""Tables shaped like LEXI-SG's section IV (Tables II-VIII) on seeded synthetic apartments.

Everything here runs on SIMULATED inputs: procedural apartments rendered by ray
casting (:mod:`lexisg_jax.synthetic`) and the simulated front end
(:mod:`models.simulated`: ground truth corrupted by model-like noise, not learned
models). The numbers exercise the mapper and the metrics end to end; they are not
comparable to the paper's numbers (other scenes, no learned models).

Per scene (seed ``s``: world, walkthrough and front-end noise all seeded by ``s``):

* runs: LEXI-SG (rooms, loop closure, batch 60, objects); rooms without loop
  closure; the sliding-window baseline (window 30, no loop closure); rooms with batch
  30 and 90; and (unless ``--no-gt-variant``) "LEXI-SG GT": the same mapper with the
  reconstruction noise switched off (ground-truth poses and depth up to the gauge,
  cue and segmenter noise kept) -- the protocol of the paper's Tables IV and V.
* metrics (``lexisg_jax.metrics``): keyframe ATE RMSE (evo's association, Sim(3)
  Umeyama, via :func:`lexisg_jax.mapper.evaluation.score_map`); chamfer distance per
  GT room (the ATE alignment applied to the map, no ICP unless ``--icp``, 0.5 m clip);
  room precision / recall in Hydra's variant (10 cm voxels, size-weighted) and
  HOV-SG's (bird's-eye view, 5 cm, unweighted means); OpenLex3D frequencies (top-5,
  5 cm) of the object map against the synthetic ground truth
  (:mod:`lexisg_jax.metrics.synthetic_gt`), text features from the simulated encoder;
  per-stage runtime of the LEXI-SG run (Table VIII's rows).

Usage::

    python benchmarks/paper_tables.py                            # default: 2 scenes
    python benchmarks/paper_tables.py --scenes 10 --rooms 5 --quick   # the many-world run

A summary section gives, per method and metric, the mean, standard deviation and worst
case over the worlds, and how many worlds each end-to-end claim held on.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import platform
import shlex
import subprocess
import sys
import time
import traceback
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as onp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from lexisg_jax.mapper.batch import map_sequence  # noqa: E402
from lexisg_jax.mapper.config import MapperConfig  # noqa: E402
from lexisg_jax.mapper.evaluation import room_boxes_from, score_map  # noqa: E402
from lexisg_jax.mapper.sliding_window import map_sliding_window  # noqa: E402
from lexisg_jax.metrics import (  # noqa: E402
    GtRoomBev,
    PredictedRoom,
    PredictionTriplet,
    chamfer_per_room,
    hovsg_room_metrics,
    hydra_room_metrics,
    openlex3d_frequencies,
)
from lexisg_jax.metrics.openlex3d import CATEGORIES  # noqa: E402
from lexisg_jax.metrics.synthetic_gt import world_openlex3d_ground_truth  # noqa: E402
from lexisg_jax.sim3 import Sim3  # noqa: E402
from lexisg_jax.synthetic import (  # noqa: E402
    FloorPlanConfig,
    PinholeCamera,
    SyntheticSequence,
    WalkthroughConfig,
    WorldConfig,
    make_world,
    plan_walkthrough,
)
from models.simulated import GROUND_TRUTH_USE, SimulatedNoise, make_simulated_frontend  # noqa: E402

SIMULATED_NOTE = (
    "**Simulated inputs**: synthetic apartments (`lexisg_jax.synthetic`) and the simulated front end "
    "(`models/simulated/`, no learned model). Not comparable to the paper's numbers."
)
X = "X"  # the paper's mark for a failed run / room
RUN_LABELS = {
    "lexisg": "LEXI-SG",
    "gt": "LEXI-SG GT",
    "sliding": "sliding window",
    "no_lc": "rooms, no LC",
    "b30": "batch 30",
    "b90": "batch 90",
}


# --- per-stage timing (Table VIII) -----------------------------------------------------

#: Mapper methods timed (exclusive of nested timed calls) -> Table VIII row.
MAPPER_HOOKS = {
    "_fill_record": "PCD building",
    "_estimate_edge": "Transition pairs",
    "_loop_candidate": "Loop closure (semantic)",
    "_try_loop_closure": "Loop closure (verification)",
    "_lift": "Object segmentation",
    "_optimize": "Optimisation",
}
#: Front-end calls -> row (inside loop closure or object lifting they count there).
MODEL_STAGES = {
    "encode_images": "Feature extraction",
    "encode_text": "Feature extraction",
    "reconstruct": "Model inference",
    "relative_pose": "Transition pairs",
    "segment": "Object segmentation",
}
STAGE_ORDER = ("Feature extraction", "Model inference", "PCD building", "Transition pairs",
               "Loop closure (semantic)", "Loop closure (verification)", "Object segmentation",
               "Optimisation")
ABSORBING = ("Loop closure (verification)", "Object segmentation")


class StageClock:
    """Exclusive wall time per stage: a nested timed call's time goes to the inner stage."""

    def __init__(self) -> None:
        self.totals: Dict[str, float] = defaultdict(float)
        self.calls: Dict[str, int] = defaultdict(int)
        self._stack: List[List[Any]] = []  # [name, start, child seconds]

    def inside(self, names) -> bool:
        return any(s[0] in names for s in self._stack)

    @contextlib.contextmanager
    def stage(self, name: str):
        self._stack.append([name, time.perf_counter(), 0.0])
        try:
            yield
        finally:
            n, t0, child = self._stack.pop()
            dt = time.perf_counter() - t0
            self.totals[n] += dt - child
            self.calls[n] += 1
            if self._stack:
                self._stack[-1][2] += dt


class _Timed:
    """A front-end model with its protocol methods timed (everything else forwarded)."""

    def __init__(self, inner: Any, clock: StageClock) -> None:
        self._inner = inner
        self._clock = clock

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def _call(self, method: str, *args: Any, **kwargs: Any) -> Any:
        fn = getattr(self._inner, method)
        if self._clock.inside(ABSORBING):
            return fn(*args, **kwargs)
        with self._clock.stage(MODEL_STAGES[method]):
            return fn(*args, **kwargs)


class TimedReconstructor(_Timed):
    def reconstruct(self, images, frame_ids):
        return self._call("reconstruct", images, frame_ids)

    def relative_pose(self, images_p, images_q):
        return self._call("relative_pose", images_p, images_q)


class TimedCueEncoder(_Timed):
    def encode_images(self, images):
        return self._call("encode_images", images)

    def encode_text(self, prompts):
        return self._call("encode_text", prompts)


class TimedSegmenter(_Timed):
    def segment(self, images, frame_ids):
        return self._call("segment", images, frame_ids)


@contextlib.contextmanager
def hooked_mapper(clock: StageClock):
    """Time the mapper's internal stages (class attributes patched, restored after).

    Hooks that the mapper does not have (it is still changing) are skipped and
    reported; their time then shows up under "other".
    """
    from lexisg_jax.mapper import streaming

    cls = streaming.StreamingMapper
    saved, missing = {}, []
    for attr, row in MAPPER_HOOKS.items():
        orig = getattr(cls, attr, None)
        if orig is None:
            missing.append(attr)
            continue
        saved[attr] = orig

        def wrap(orig=orig, row=row, attr=attr):
            def timed(self, *a, **k):
                if row == "Transition pairs" and clock.inside(ABSORBING):
                    return orig(self, *a, **k)
                with clock.stage(row):
                    return orig(self, *a, **k)

            timed.__name__ = attr
            return timed

        setattr(cls, attr, wrap())
    try:
        yield missing
    finally:
        for attr, orig in saved.items():
            setattr(cls, attr, orig)


# --- scenes --------------------------------------------------------------------------------


@dataclasses.dataclass
class Scene:
    seed: int
    world: Any
    walk: Any
    seq: Any
    images: onp.ndarray
    gt_points: onp.ndarray
    boxes: Any
    room_names: Dict[int, str]
    render_s: float
    ol_gt: Any
    prompts: Tuple[str, ...]


def build_scene(seed: int, args: argparse.Namespace) -> Scene:
    world = make_world(WorldConfig(seed=seed, plan=FloorPlanConfig(n_rooms=args.rooms),
                                   texture_size=args.texture_size))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=seed, revisits=args.revisits, fps=args.fps))
    camera = PinholeCamera.from_fov(args.width, args.height, 90.0)
    seq = SyntheticSequence(world, walk, camera, cache_size=walk.num_frames + 1)
    t0 = time.perf_counter()
    images = onp.stack([seq.rgb(i) for i in range(walk.num_frames)])
    render_s = time.perf_counter() - t0
    gt_points = world.sample_point_cloud(args.gt_points, seed=seed)[0]
    boxes = room_boxes_from(world.plan.room_boxes())
    names = {r.id: r.name for r in world.plan.rooms}
    ol_gt, prompts = world_openlex3d_ground_truth(world, points_per_m2=args.openlex3d_density, seed=seed)
    return Scene(seed, world, walk, seq, images, gt_points, boxes, names, render_s, ol_gt, prompts)


def recon_free_noise(seed: int) -> SimulatedNoise:
    """Default noise with every reconstruction / pair error off (poses and depth exact)."""
    return dataclasses.replace(
        SimulatedNoise(seed=seed), scale_log_std=0.0, rotation_drift=0.0, translation_drift=0.0,
        depth_log_std=0.0, depth_outlier_prob=0.0, failure_prob=0.0, pair_scale_log_std=0.0,
        pair_rotation_std=0.0, pair_translation_std=0.0, pair_failure_prob=0.0, pair_max_angle=180.0,
    )


@dataclasses.dataclass
class RunResult:
    name: str
    result: Any = None
    scores: Any = None
    error: str = ""
    seconds: float = 0.0
    stages: Optional[Dict[str, float]] = None
    missing_hooks: Tuple[str, ...] = ()


def run_mapper(scene: Scene, name: str, cfg: MapperConfig, noise: SimulatedNoise, objects: bool,
               sliding: bool = False, profile: bool = False) -> RunResult:
    fe = make_simulated_frontend(scene.seq, noise)
    clock = StageClock()
    rec, cue, seg = fe.reconstructor, fe.cue_encoder, (fe.segmenter if objects else None)
    if profile:
        rec, cue = TimedReconstructor(rec, clock), TimedCueEncoder(cue, clock)
        seg = TimedSegmenter(seg, clock) if seg is not None else None
    cfg = dataclasses.replace(cfg, lift_objects=objects)
    t0 = time.perf_counter()
    out = RunResult(name)
    try:
        with (hooked_mapper(clock) if profile else contextlib.nullcontext([])) as missing:
            if sliding:
                res = map_sliding_window(scene.images, rec, cue, seg, cfg, timestamps=scene.walk.timestamps)
            else:
                res = map_sequence(scene.images, rec, cue, seg, cfg, timestamps=scene.walk.timestamps)
        out.result = res
        out.missing_hooks = tuple(missing)
        if profile:
            out.stages = dict(clock.totals)
        if res.live_rooms():
            out.scores = score_map(res, scene.walk.timestamps, scene.walk.poses_c2w)
        else:
            out.error = "no live room"
    except Exception as err:  # a failed run is a table entry ("X"), not a crash
        out.error = f"{type(err).__name__}: {err}"
        traceback.print_exc()
    out.seconds = time.perf_counter() - t0
    return out


# --- metrics on a run -------------------------------------------------------------------------


def _alignment(run: RunResult) -> Sim3:
    return Sim3(onp.asarray(run.scores.alignment, onp.float64))


def chamfer_rooms(scene: Scene, run: RunResult, icp: bool) -> Dict[int, Optional[Tuple[float, float, float]]]:
    """Room id -> (chamfer, accuracy, completion), None where the room has no points."""
    pts, _, _ = run.result.merged_points_world()
    if pts.shape[0] == 0:
        return {}
    res = chamfer_per_room(pts, scene.gt_points, scene.boxes, alignment=_alignment(run), icp=icp)
    return {int(k): (None if v.chamfer is None else (float(v.chamfer), float(v.accuracy), float(v.completion)))
            for k, v in res.items()}


def room_metrics(scene: Scene, run: RunResult) -> Dict[str, float]:
    align = _alignment(run)
    est = {}
    rooms = {r.id: r for r in run.result.live_rooms()}
    for group in run.result.room_groups():  # rooms a length cut split are one space
        pts = [run.result.room_points_world(rooms[k]) for k in group if rooms[k].points.shape[0]]
        if pts:
            est[group[0]] = onp.asarray(align.apply(onp.concatenate(pts)), onp.float64)
    hy = hydra_room_metrics(scene.gt_points, scene.boxes, est, voxel_size=0.1)
    height = float(scene.world.plan.height)
    labels = scene.boxes.assign(scene.gt_points)
    gts = []
    for k, rid in enumerate(scene.boxes.unique_rooms):
        p = scene.gt_points[labels == k].copy()
        if p.shape[0] == 0:
            continue
        p[:, 2] = 0.0
        gts.append(GtRoomBev(rid, p, 0.0, height, height / 2))
    preds = []
    for rid, p in est.items():
        lo, hi = onp.percentile(p[:, 2], [1, 99])
        preds.append(PredictedRoom(rid, p, float(lo), float(hi - lo)))
    hv = hovsg_room_metrics(gts, preds)
    return {"hydra_p": hy.total_precision, "hydra_r": hy.total_recall, "hovsg_p": hv.precision,
            "hovsg_r": hv.recall, "rooms": len(est), "gt_rooms": len(gts)}


def openlex3d_scores(scene: Scene, run: RunResult, noise: SimulatedNoise) -> Optional[Dict[str, float]]:
    from lexisg_jax.export.formats import openlex3d_triplet

    tri = openlex3d_triplet(run.result)
    if tri.points.shape[0] == 0:
        return None
    pts = onp.asarray(_alignment(run).apply(tri.points), onp.float64)
    fe = make_simulated_frontend(scene.seq, noise)
    text = onp.asarray(fe.cue_encoder.encode_text(list(scene.prompts)), onp.float64)
    res = openlex3d_frequencies(PredictionTriplet(tri.embeddings, tri.index, pts), text, scene.prompts,
                                scene.ol_gt, top_n=5)
    out = dict(res.freqs)
    out["objects"] = res.num_objects
    out["pred_objects"] = int(tri.embeddings.shape[0])
    return out


# --- markdown ----------------------------------------------------------------------------------


def fmt(v: Optional[float], nd: int = 3) -> str:
    return X if v is None or not onp.isfinite(v) else f"{v:.{nd}f}"


def table(header: List[str], rows: List[List[str]]) -> List[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def mean_or_x(vals: List[Optional[float]]) -> Optional[float]:
    """The paper averages only when every entry exists ('-' otherwise)."""
    if not vals or any(v is None for v in vals):
        return None
    return float(onp.mean(vals))


def batch_use(per, seeds, key) -> str:
    """How many batches of run ``key`` were subsampled, and the segment lengths."""
    sub = tot = 0
    lengths: List[int] = []
    largest = 0
    for s in seeds:
        r = per[s]["runs"].get(key)
        if r is None or r.result is None:
            continue
        for q in r.result.rooms:
            largest = max(largest, len(q.frame_ids))
            if q.merged_from:
                continue
            n = int(q.segment[1] - q.segment[0] + 1)
            lengths.append(n)
            tot += 1
            sub += int(n > len(q.frame_ids))
    if not lengths:
        return "-"
    return f"{sub} / {tot} ({int(onp.median(lengths))}, {max(lengths)}); largest batch {largest}"


def machine_info() -> List[str]:
    lines = [f"- `nproc`: {os.cpu_count()} (`os.cpu_count`)"]
    try:
        nproc = subprocess.run(["nproc"], capture_output=True, text=True, timeout=10).stdout.strip()
        lines[0] = f"- `nproc`: {nproc}"
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout.splitlines()[:10]
        lines.append("- `lscpu | head`:")
        lines += ["", "```", *lscpu, "```", ""]
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        lines.append(f"- load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} "
                     "(the machine is shared with other jobs; timings are noisy)")
    except OSError:
        pass
    lines.append(f"- python {platform.python_version()}, jax {jax.__version__}, backend {jax.default_backend()}")
    return lines


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", type=int, default=2, help="number K of seeded apartments (default 2)")
    p.add_argument("--seed", type=int, default=0, help="first seed; scenes use seed, seed+1, ... (default 0)")
    p.add_argument("--rooms", type=int, default=3, help="rooms per apartment besides corridors (3..12, default 3)")
    p.add_argument("--fps", type=float, default=6.0, help="walkthrough frame rate (default 6)")
    p.add_argument("--revisits", type=int, default=1, help="extra trips to earlier rooms (default 1)")
    p.add_argument("--texture-size", type=int, default=512, help="texels per texture side (quality preset; 128 is quick)")
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--gt-points", type=int, default=100_000, help="GT cloud samples for chamfer / rooms")
    p.add_argument("--openlex3d-density", type=float, default=600.0, help="OpenLex3D GT points per m^2")
    p.add_argument("--icp", action="store_true", help="ICP refinement before chamfer (5 cm voxels, 0.1 m)")
    p.add_argument("--no-gt-variant", action="store_true", help="skip the 'LEXI-SG GT' run")
    p.add_argument("--no-ablations", action="store_true", help="skip the batch-size and loop-closure runs")
    p.add_argument("--no-openlex3d", action="store_true", help="skip the OpenLex3D scores")
    p.add_argument("--quick", action="store_true",
                   help="quality preset for many worlds: 2 fps, 64x48, 128-texel textures, no GT variant, no "
                        "batch-size runs, no OpenLex3D")
    p.add_argument("--front-ends", default="",
                   help="also map each world with these front ends side by side (e.g. image,simulated: the "
                        "front-end column; rooms mode, loop closure, objects off; see image_pipeline.py)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "paper_tables.md"))
    args = p.parse_args(argv)
    if args.quick:
        args.fps, args.width, args.height, args.texture_size = 2.0, 64, 48, 128
        args.no_gt_variant, args.no_openlex3d = True, True
    if args.scenes < 1:
        p.error("--scenes must be >= 1")
    seeds = [args.seed + k for k in range(args.scenes)]
    command = "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(__file__, ROOT)] + sys.argv[1:])
    print(f"paper_tables: seeds {seeds} (SIMULATED inputs)", flush=True)
    t_start = time.perf_counter()

    per: Dict[int, Dict[str, Any]] = {}
    for seed in seeds:
        t0 = time.perf_counter()
        sc = build_scene(seed, args)
        print(f"seed {seed}: {len(sc.world.plan.rooms)} rooms, {sc.walk.num_frames} frames, rendered in "
              f"{sc.render_s:.1f} s", flush=True)
        noise = SimulatedNoise(seed=seed)
        # Room-cut frame counts follow fixed walking times (as the demo's): 1.3 s of
        # sustained cue, rooms of at least 4.2 s, 0.8 s of absence after an entry.
        base = MapperConfig(persistence=max(3, round(1.3 * args.fps)), min_room_length=max(10, round(4.2 * args.fps)),
                            exit_persistence=max(2, round(0.8 * args.fps)))
        runs: Dict[str, RunResult] = {}
        # The GT variant runs first: it goes through every stage of the full run, so the
        # JIT compilation of the first scene lands there and not in the profiled run.
        if not args.no_gt_variant:
            runs["gt"] = run_mapper(sc, "gt", base, recon_free_noise(seed), objects=True)
        runs["lexisg"] = run_mapper(sc, "lexisg", base, noise, objects=True, profile=True)
        runs["sliding"] = run_mapper(sc, "sliding", base, noise, objects=False, sliding=True)
        if not args.no_ablations:
            runs["no_lc"] = run_mapper(sc, "no_lc", dataclasses.replace(base, loop_closure=False), noise, False)
            if not args.quick:
                for b in (30, 90):
                    runs[f"b{b}"] = run_mapper(sc, f"b{b}", dataclasses.replace(base, max_batch=b), noise, False)
        for k, r in runs.items():
            ate = fmt(r.scores.ate_rmse if r.scores else None, 4)
            print(f"  {k:8s} {r.seconds:6.1f} s  ATE {ate}  {r.error}", flush=True)
        info: Dict[str, Any] = {"scene": sc, "runs": runs, "chamfer": {}, "rooms": {}, "openlex3d": {}}
        for k in ("lexisg", "sliding", "gt"):
            r = runs.get(k)
            if r is None or r.scores is None:
                continue
            try:
                info["chamfer"][k] = chamfer_rooms(sc, r, args.icp)
                if k != "sliding":
                    info["rooms"][k] = room_metrics(sc, r)
                    if not args.no_openlex3d:
                        info["openlex3d"][k] = openlex3d_scores(sc, r, noise if k == "lexisg" else recon_free_noise(seed))
            except Exception as err:
                traceback.print_exc()
                info.setdefault("metric_errors", []).append(f"{k}: {type(err).__name__}: {err}")
        if args.front_ends:
            from image_pipeline import run_front_end

            fe_base = dataclasses.replace(base, lift_objects=False)
            info["front_ends"] = {n: run_front_end(sc, n, fe_base) for n in args.front_ends.split(",")}
        info["seconds"] = time.perf_counter() - t0
        per[seed] = info
        # Free the frames of this scene before the next one.
        sc.seq._cache.clear()
    wall = time.perf_counter() - t_start

    md = render_markdown(args, seeds, per, command, wall)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(md) + "\n", encoding="utf-8")
    print(f"wrote {out} ({wall:.1f} s)", flush=True)
    return 0


def _stats(vals: List[Optional[float]], worst: str = "max", nd: int = 3) -> List[str]:
    """mean, std, worst over the finished runs (failed ones counted and shown)."""
    ok = [v for v in vals if v is not None and onp.isfinite(v)]
    if not ok:
        return [X, X, X, f"0/{len(vals)}"]
    w = max(ok) if worst == "max" else min(ok)
    return [fmt(float(onp.mean(ok)), nd), fmt(float(onp.std(ok)), nd), fmt(w, nd), f"{len(ok)}/{len(vals)}"]


def summary_markdown(seeds, per, ate) -> List[str]:
    """Mean, standard deviation and worst case per metric and method over all scenes,
    and how often each end-to-end claim holds (every method ran on the same inputs)."""
    md = ["", f"## Summary over {len(seeds)} worlds", "",
          "Every method ran on the same rendered frames and the same front-end noise per world. Worst = the "
          "largest ATE / chamfer, the smallest precision / recall. " + SIMULATED_NOTE, ""]
    rows = []
    for k in RUN_LABELS:
        if not any(k in per[s]["runs"] for s in seeds):
            continue
        rows.append([RUN_LABELS[k], "ATE RMSE (m)"] + _stats([ate(s, k) for s in seeds]))
    for k in ("sliding", "lexisg", "gt"):
        vals = []
        for s in seeds:
            ch = per[s]["chamfer"].get(k)
            cell = [v[0] for v in ch.values() if v is not None] if ch else []
            vals.append(float(onp.mean(cell)) if cell else None)
        if any(v is not None for v in vals):
            rows.append([RUN_LABELS[k], "chamfer, mean over rooms (m)"] + _stats(vals))
    for k in ("lexisg", "gt"):
        for key, name in (("hydra_p", "room precision (Hydra)"), ("hydra_r", "room recall (Hydra)")):
            vals = [per[s]["rooms"].get(k, {}).get(key) for s in seeds]
            if any(v is not None for v in vals):
                rows.append([RUN_LABELS[k], name] + _stats(vals, worst="min", nd=2))
    md += table(["method", "metric", "mean", "std", "worst", "finished"], rows)

    def claim(a: str, b: str, strict: bool) -> Optional[str]:
        pairs = [(ate(s, a), ate(s, b)) for s in seeds]
        pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
        if not pairs:
            return None
        held = sum(1 for x, y in pairs if (x < y if strict else x <= y))
        ratio = [x / y for x, y in pairs if y > 0]
        return (f"{held}/{len(pairs)} worlds (ATE ratio median {onp.median(ratio):.2f}, worst {max(ratio):.2f})"
                if ratio else f"{held}/{len(pairs)} worlds")

    md += ["", "End-to-end claims, per world (as measured; nothing tuned to make them hold):", ""]
    for text, a, b, strict in (("rooms + loop closure beat the sliding window (lower ATE)", "lexisg", "sliding", True),
                               ("rooms without loop closure beat the sliding window", "no_lc", "sliding", True),
                               ("loop closure on is no worse than off (rooms)", "lexisg", "no_lc", False)):
        c = claim(a, b, strict)
        if c is not None:
            md.append(f"- {text}: {c}")
    merges = [sum(1 for q in per[s]["runs"]["lexisg"].result.rooms if q.merged_from)
              for s in seeds if per[s]["runs"].get("lexisg") and per[s]["runs"]["lexisg"].result is not None]
    if merges:
        md.append(f"- loop-closure merges per world (LEXI-SG): mean {onp.mean(merges):.1f}, min {min(merges)}, "
                  f"max {max(merges)}")
    return md


def render_markdown(args, seeds, per, command, wall) -> List[str]:
    md = ["# LEXI-SG paper tables on synthetic data", "", SIMULATED_NOTE, "", GROUND_TRUTH_USE, ""]
    md += [f"Command: `{command}`", "", f"Seeds: {seeds} (world, walkthrough and front-end noise of scene "
           f"*s* all use seed *s*); {args.rooms} rooms per apartment (plus a corridor when >= 4), {args.width}x{args.height} "
           f"pinhole (90 deg), textures {args.texture_size} texels, walkthrough {args.fps:g} fps with "
           f"{args.revisits} revisit(s).", "",
           f"Harness wall time: **{wall:.1f} s** (rendering, mapping, metrics).", "", "Machine:", ""]
    md += machine_info()
    md += ["", "Scenes:", ""]
    md += table(["seed", "rooms (GT)", "frames", "objects", "render s", "scene s"],
                [[str(s), ", ".join(per[s]["scene"].room_names[r] for r in sorted(per[s]["scene"].room_names)),
                  str(per[s]["scene"].walk.num_frames), str(len(per[s]["scene"].world.objects())),
                  f"{per[s]['scene'].render_s:.1f}", f"{per[s]['seconds']:.1f}"] for s in seeds])
    errors = [f"- seed {s} {k}: {r.error}" for s in seeds for k, r in per[s]["runs"].items() if r.error]
    errors += [f"- seed {s} metrics {e}" for s in seeds for e in per[s].get("metric_errors", [])]
    if errors:
        md += ["", "Failed runs / metrics (shown as X):", "", *errors]

    md += ["", "Maps (per run: live rooms / loop-closure merges / failed batches / objects / keyframes):", ""]
    keys = [k for k in RUN_LABELS if any(k in per[s]["runs"] for s in seeds)]
    rows = []
    for s in seeds:
        cells = [str(s)]
        for k in keys:
            r = per[s]["runs"].get(k)
            if r is None or r.result is None:
                cells.append(X)
                continue
            res = r.result
            cells.append(f"{len(res.live_rooms())} / {sum(1 for q in res.rooms if q.merged_from)} / "
                         f"{len(res.failed_rooms())} / {sum(q.objects.count for q in res.live_rooms())} / "
                         f"{r.scores.keyframes if r.scores else 0}")
        rows.append(cells)
    md += table(["seed"] + [RUN_LABELS[k] for k in keys], rows)

    def ate(s, k):
        r = per[s]["runs"].get(k)
        return None if r is None or r.scores is None else float(r.scores.ate_rmse)

    cols = [f"seed {s}" for s in seeds] + ["avg"]
    md += summary_markdown(seeds, per, ate)
    # Table II / III (ATE per scene)
    md += ["", "## ATE per scene (Tables II/III shape)", "",
           "Keyframe ATE RMSE (m), Sim(3) Umeyama alignment, evo's association. " + SIMULATED_NOTE, ""]
    rows = []
    for label, k in (("Sliding window (window 30, no loop closure)", "sliding"),
                     ("LEXI-SG (rooms, loop closure, batch 60)", "lexisg"),
                     ("LEXI-SG GT (reconstruction noise off)", "gt")):
        if all(k not in per[s]["runs"] for s in seeds):
            continue
        vals = [ate(s, k) for s in seeds]
        rows.append([label] + [fmt(v) for v in vals] + [fmt(mean_or_x(vals))])
    md += table(["method"] + cols, rows)

    # Table I-like chamfer per room
    md += ["", "## Chamfer distance per room (Table I shape)", "",
           "Chamfer (m) = mean of accuracy and completion RMSE, nearest neighbours clipped at 0.5 m; the map is "
           f"moved by the ATE's Sim(3) alignment{' then ICP' if args.icp else ' (no ICP)'}; both clouds split by "
           "the GT room boxes; GT = 100k-point area-uniform sample of the exposed surfaces (a laser-scan "
           "stand-in). Cells: chamfer (accuracy / completion). X = no reconstructed points in that room. "
           "Completion counts GT surface the batches never saw (clipped at 0.5 m), so coverage matters as much "
           "as pose error; with the 0.5 m clip, the noisy runs' scattered depth outliers also 'complete' unseen "
           "surface by chance, which is why LEXI-SG GT (exact depth: best accuracy) can have the worse "
           "completion. " + SIMULATED_NOTE, ""]
    for s in seeds:
        sc = per[s]["scene"]
        rids = sorted(sc.room_names)
        rows = []
        for label, k in (("Sliding window", "sliding"), ("LEXI-SG", "lexisg"), ("LEXI-SG GT", "gt")):
            ch = per[s]["chamfer"].get(k)
            if ch is None:
                if k in per[s]["runs"]:
                    rows.append([label] + [X] * len(rids))
                continue
            cells = []
            for r in rids:
                v = ch.get(r)
                cells.append(X if v is None else f"{v[0]:.3f} ({v[1]:.3f} / {v[2]:.3f})")
            rows.append([label] + cells)
        md += [f"Seed {s}:", ""] + table(["method"] + [sc.room_names[r] for r in rids], rows) + [""]

    # Table IV room segmentation
    md += ["## Room segmentation precision / recall (Table IV shape)", "",
           "Predicted rooms = the mapper's live room clouds (after loop-closure merges), Sim(3)-aligned. "
           "**Hydra variant**: 10 cm voxels, GT voxels from the GT cloud assigned to the room boxes, predicted "
           "voxels outside every GT room dropped, size-weighted totals. **HOV-SG variant**: bird's-eye view "
           "(heights set to the floor), 5 cm voxels, share radius 5 cm, unweighted means over rooms; a predicted "
           "room's floor level / height from the 1st-99th percentile of its heights. The paper's Hydra / HOV-SG "
           "rows are other systems; here both variants score LEXI-SG. " + SIMULATED_NOTE, ""]
    rows = []
    for metric, key in (("Precision", "p"), ("Recall", "r")):
        for variant in ("hydra", "hovsg"):
            for label, k in (("LEXI-SG", "lexisg"), ("LEXI-SG GT", "gt")):
                if all(k not in per[s]["runs"] for s in seeds):
                    continue
                vals = [per[s]["rooms"].get(k, {}).get(f"{variant}_{key}") for s in seeds]
                rows.append([metric, f"{label} [{'Hydra' if variant == 'hydra' else 'HOV-SG'} metric]"]
                            + [fmt(v, 2) for v in vals] + [fmt(mean_or_x(vals), 2)])
    md += table(["", "method [variant]"] + cols, rows)
    md += ["", "Rooms found / GT rooms: " + "; ".join(
        f"seed {s}: " + ", ".join(f"{lab} {per[s]['rooms'][k]['rooms']}/{per[s]['rooms'][k]['gt_rooms']}"
                                  for lab, k in (("LEXI-SG", "lexisg"), ("GT", "gt")) if k in per[s]["rooms"])
        for s in seeds)]

    # Table V OpenLex3D
    md += ["", "## OpenLex3D frequencies (Table V shape)", "",
           "Object map of the run (the simulated segmenter's tracklets lifted by the mapper), Sim(3)-aligned, "
           "against the synthetic OpenLex3D ground truth (`lexisg_jax/metrics/synthetic_gt.py`: simulated "
           "annotation -- synonyms from the class name and fixed tables, no depictions, visually-similar table, "
           "clutter = touching objects of the same room). Top-5 labels over the scene's prompt list by cosine "
           "similarity with the simulated text encoder's features; 5 cm voxels; M = GT point farther than 5 cm "
           "from the prediction. LEXI-SG GT uses exact poses and depth, as the paper's Table V protocol. "
           "With simulated features every synonym of a class shares one text vector, so S is optimistic "
           "wherever the label is right. Each room batch lifts its own objects, so an object seen from two "
           "rooms appears twice (pred > GT objects); the noisy runs' thicker object shells reach more GT points "
           "within 5 cm (lower M) than exact depth does. " + SIMULATED_NOTE, ""]
    rows = []
    for label, k in (("LEXI-SG GT (exact poses/depth)", "gt"), ("LEXI-SG (full simulated pipeline)", "lexisg")):
        for s in seeds:
            o = per[s]["openlex3d"].get(k)
            if k not in per[s]["runs"]:
                continue
            if o is None:
                rows.append([label, str(s)] + [X] * 6 + ["-"])
                continue
            rows.append([label, str(s)] + [fmt(o[c], 2) for c in CATEGORIES]
                        + [f"{o['pred_objects']} / {o['objects']}"])
        vals = [per[s]["openlex3d"].get(k) for s in seeds if k in per[s]["runs"]]
        if vals and all(v is not None for v in vals):
            rows.append([label, "mean"] + [fmt(float(onp.mean([v[c] for v in vals])), 2) for c in CATEGORIES]
                        + ["-"])
    md += table(["method", "seed", "S ↑", "D ↓", "VS ↓", "C ↓", "M ↓", "I ↓", "pred / GT objects"], rows)

    # Table VI / VII ablations
    if not args.no_ablations:
        md += ["", "## Ablation: room-based reconstruction and loop closure (Table VI shape)", "",
               "Average keyframe ATE RMSE (m) over the scenes (per scene in the columns). " + SIMULATED_NOTE, ""]
        rows = []
        for rb, lc, k in (("✗", "✗", "sliding"), ("✓", "✗", "no_lc"), ("✓", "✓", "lexisg")):
            vals = [ate(s, k) for s in seeds]
            rows.append([rb, lc] + [fmt(v) for v in vals] + [fmt(mean_or_x(vals))])
        md += table(["Room-based", "Loop closure"] + cols, rows)
    if not args.no_ablations and not args.quick:
        md += ["", "## Ablation: batch size (Table VII shape)", "",
               "Average keyframe ATE RMSE (m); rooms mode with loop closure. " + SIMULATED_NOTE, ""]
        rows = []
        for b, k in ((30, "b30"), (60, "lexisg"), (90, "b90")):
            vals = [ate(s, k) for s in seeds]
            rows.append([str(b)] + [fmt(v) for v in vals] + [fmt(mean_or_x(vals))] + [batch_use(per, seeds, k)])
        md += table(["Batch size"] + cols + ["segment batches subsampled / all (segment frames: median, max); largest batch incl. merges"], rows)
        md += ["", "A batch is subsampled only when its room segment is longer than the batch size; where no "
               "segment is, two batch sizes give the same segment batches. Loop-closure merges re-reconstruct the "
               "union of two rooms' batch frames (the mapper's choice; it may exceed the batch size, see "
               "'largest batch'), so batch sizes still differ through merges."]

    if args.front_ends:
        from image_pipeline import front_end_table

        names = args.front_ends.split(",")
        md += ["", "## Front ends: image-only and simulated", "",
               "The same rendered frames mapped by each front end with the same mapper (rooms mode, loop "
               "closure, objects off). `image`: COLMAP on keyframes of each room batch (at most 24 frames), "
               "the other frames by PnP, plane-sweep depth, pixel-novelty room cues, from the pixels and the "
               "camera intrinsics alone; `simulated`: ground truth with model-like noise, batch 60. "
               + SIMULATED_NOTE, ""]
        md += front_end_table({s: per[s]["front_ends"] for s in seeds}, names)

    # Table VIII runtime
    md += ["", "## Runtime per stage (Table VIII shape)", "",
           "LEXI-SG run (rooms, loop closure, batch 60, objects), summed over the scenes. Exclusive wall time "
           "per stage: front-end calls are timed by wrappers, mapper stages by timing the mapper's methods "
           "(`_fill_record`, `_estimate_edge`, `_loop_candidate`, `_try_loop_closure`, `_lift`, `_optimize`); "
           "model calls inside loop-closure verification or object lifting count there. \"Model inference\", "
           "\"Feature extraction\" and the segmenter part of \"Object segmentation\" are the **simulated** front "
           "end (ground-truth lookups plus noise, CPU), so their times say nothing about MapAnything / dino.txt "
           "/ SAM2; rendering the input frames is not included. JIT compilation: unless `--no-gt-variant`, the "
           "LEXI-SG GT run of each scene goes first and compiles what the profiled run needs; compilations "
           "for shapes first seen in the profiled run are still included. " + SIMULATED_NOTE, ""]
    totals: Dict[str, float] = defaultdict(float)
    mapper_total = 0.0
    frames = 0
    missing = set()
    for s in seeds:
        r = per[s]["runs"]["lexisg"]
        if r.stages is None or r.result is None:
            continue
        for k2, v in r.stages.items():
            totals[k2] += v
        mapper_total += r.result.timing.total
        frames += int(r.result.timing.frames)
        missing |= set(r.missing_hooks)
    if frames:
        staged = sum(totals.values())
        other = max(mapper_total - staged, 0.0)
        rows = [[k2, f"{totals.get(k2, 0.0):.2f}", f"{100 * totals.get(k2, 0.0) / mapper_total:.2f}"]
                for k2 in STAGE_ORDER]
        rows.append(["Other (cue scoring, hysteresis, bookkeeping)", f"{other:.2f}",
                     f"{100 * other / mapper_total:.2f}"])
        wo = mapper_total - totals.get("Object segmentation", 0.0)
        rows.append(["Total w/o objects", f"{wo:.2f}", ""])
        rows.append(["Total w/ objects", f"{mapper_total:.2f}", "100.0"])
        md += table(["Stage", "Time (s)", "Share (%)"], rows)
        md += ["", f"{frames} frames: **{frames / wo:.2f} FPS** without object segmentation, "
               f"**{frames / mapper_total:.2f} FPS** with (simulated front end, this CPU)."]
        if missing:
            md += ["", "Mapper hooks not found (their time is in Other): " + ", ".join(sorted(missing))]
    else:
        md += ["No LEXI-SG run finished; no runtime table."]
    md += ["", "Run times of every mapper run (s, includes the simulated front end):", ""]
    keys = [k for k in RUN_LABELS if any(k in per[s]["runs"] for s in seeds)]
    md += table(["seed"] + [RUN_LABELS[k] for k in keys],
                [[str(s)] + [f"{per[s]['runs'][k].seconds:.1f}" if k in per[s]["runs"] else "-" for k in keys]
                 for s in seeds])
    return md


if __name__ == "__main__":
    sys.exit(main())
