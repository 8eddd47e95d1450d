"""``lexisg demo``: a procedural apartment rendered, saved as a dataset, mapped and scored."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Dict

from .common import EXIT_NO_MAP, EXIT_OK, IMAGE, UserError, _heavy_start, _print
from .front_ends import _image_front_end, _simulated, _simulated_front_end
from .outputs import _failure_reason, _finish, _outputs_line, _prepare_out, _summary, _write_metrics
from .parser import _mapper_config


def cmd_demo(args: argparse.Namespace) -> int:
    import importlib.util

    needed = (("matplotlib", "matplotlib"), ("embreex", "embreex"))
    if args.front_end == IMAGE:
        needed += (("pycolmap", "pycolmap"),)
    missing = [pkg for mod, pkg in needed if importlib.util.find_spec(mod) is None]
    if missing:
        raise UserError(f"missing package(s) {', '.join(missing)} for the demo's renderer and pictures: "
                        f"pip install {' '.join(missing)}")
    if not 3 <= args.rooms <= 12:
        raise UserError(f"--rooms {args.rooms}: must be between 3 and 12")
    image = args.front_end == IMAGE
    # The image front end needs pixels enough for SIFT; fewer frames keep the demo short.
    args.width = args.width or (320 if image else 160)
    args.height = args.height or (240 if image else 120)
    args.fps = (3.0 if image else 6.0) if args.fps is None else args.fps
    if args.width < 16 or args.height < 12:
        raise UserError("--width/--height: images must be at least 16 x 12 pixels")
    if not args.fps > 0:
        raise UserError(f"--fps {args.fps}: must be positive")
    out = Path(args.out)
    _prepare_out(out, args.overwrite)
    _heavy_start()
    from ..io.dataset import load_dataset, save_dataset
    from ..mapper.batch import map_sequence
    from ..mapper.evaluation import score_map
    from ..mapper.sliding_window import sliding_window_config
    from ..synthetic.camera import PinholeCamera
    from ..synthetic.floorplan import FloorPlanConfig
    from ..synthetic.sequence import CueThresholds, SyntheticSequence
    from ..synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
    from ..synthetic.world import WorldConfig, make_world
    from ..viz import log_rerun

    cfg = _mapper_config(args, fps=args.fps, image=image)
    t_start = time.perf_counter()
    progress = not args.no_progress
    if image:
        _print("LEXI-SG demo on the IMAGE-ONLY front end: a procedural apartment rendered by ray casting (SIMULATED")
        _print("world); rooms and geometry come from its pixels alone (COLMAP structure from motion per room,")
        _print("plane-sweep depth, pixel-novelty room cues, nothing downloaded). Objects come from the SIMULATED")
        _print("segmenter (ground-truth instance masks with noise, models/simulated/): no weight-free")
        _print("open-vocabulary segmenter exists. Scores are against the simulated world's ground truth.")
    else:
        _print("LEXI-SG demo on a SIMULATED front end: a procedural apartment rendered by ray casting; the")
        _print("reconstructor, cue encoder and segmenter are simulations derived from ground truth with")
        _print("model-like noise (models/simulated/), NOT learned models. Numbers below are simulated results.")
    ground_truth_use = getattr(_simulated(), "GROUND_TRUTH_USE", None)
    if ground_truth_use:
        _print(("What the simulated segmenter takes from ground truth: " if image else "What it takes from ground truth: ")
               + ground_truth_use)
    world = make_world(WorldConfig(seed=args.seed, plan=FloorPlanConfig(n_rooms=args.rooms)))
    walk = plan_walkthrough(world, WalkthroughConfig(seed=args.seed, revisits=1, fps=args.fps))
    camera = PinholeCamera.from_fov(args.width, args.height, 90.0)
    # Door cue: a door frame (or another room seen through it) fills >= 35 % of the
    # view, i.e. the camera is at a doorway, not merely seeing a door across the room.
    seq = SyntheticSequence(world, walk, camera, thresholds=CueThresholds(door=0.35),
                            cache_size=walk.num_frames + 1)
    n = walk.num_frames
    _print(f"world: {len(world.plan.rooms)} rooms (seed {args.seed}), {n} frames at {args.width}x{args.height}; "
           f"dataset in {out / 'dataset'}/")
    # The rendered frames are kept: the simulated front end reads them (exact depth) and
    # the mapper gets the very pixels the dataset stores; scores use the saved dataset.
    ds = load_dataset(save_dataset(out / "dataset", seq, progress=progress))
    fe, recon, note = _simulated_front_end(seq, args)
    if note:
        _print(note)
    cues, injected = fe.cue_encoder, recon.injected
    if image:
        image_fe = _image_front_end((camera.fx, camera.fy, camera.cx, camera.cy))
        recon, cues, injected = image_fe.reconstructor, image_fe.cue_encoder, ()
    label = "IMAGE-ONLY front end, simulated world" if image else "SIMULATED front end"
    result = map_sequence(seq, recon, cues, fe.segmenter, cfg, timestamps=ds.timestamps, progress=progress)
    if not result.live_rooms():
        _print("\n".join(_summary(result, injected=injected)))
        sys.stderr.write(f"lexisg demo: error: no room could be reconstructed{_failure_reason(result)}\n")
        return EXIT_NO_MAP
    scores, written, figs = _finish(result, out, ds, progress, label)
    metrics: Dict[str, Any] = {"simulated": True, "front_end": args.front_end, "frames": n,
                               "lexisg": None if scores is None else scores.as_dict()}
    lines = _summary(result, scores, injected=injected)
    if image:
        lines.insert(1, "  (objects from the SIMULATED segmenter: the image-only front end has no segmenter)")
    if args.baseline:
        if image:
            cues.reset()
        base = map_sequence(seq, recon, cues, None, sliding_window_config(cfg), timestamps=ds.timestamps,
                            progress=progress)
        bs = score_map(base, ds.timestamps, ds.poses_c2w)
        metrics["sliding_window"] = bs.as_dict()
        lines.append(f"sliding-window baseline ATE RMSE: {bs.ate_rmse:.4f} m ({len(base.live_rooms())} windows)")
    if args.rerun:
        ok = log_rerun(result, save_path=str(out / "map.rrd"))
        lines.append("rerun recording: " + (str(out / "map.rrd") if ok else "skipped (pip install rerun-sdk)"))
    _write_metrics(out, metrics)
    _print("")
    _print(f"== LEXI-SG demo summary ({label}) ==")
    for line in lines:
        _print(line)
    _print(_outputs_line(out, written, figs, extra=["dataset/"]))
    _print(f"score again: lexisg eval {out}")
    _print(f"total time: {time.perf_counter() - t_start:.1f} s")
    return EXIT_OK
