"""``lexisg run``: map a dataset folder, an image folder or a video with named front ends."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Dict

from .. import plugins
from .common import EXIT_NO_MAP, EXIT_OK, IMAGE, SIMULATED, UserError, _heavy_start, _print
from .front_ends import _image_front_end, _image_intrinsics, _model_front_end, _opts, _simulated_front_end
from .outputs import _failure_reason, _finish, _outputs_line, _prepare_out, _summary, _write_metrics
from .parser import _mapper_config


def cmd_run(args: argparse.Namespace) -> int:
    from ..io.frame_scan import scan_input

    roles = ("reconstructor", "cues", "segmenter")
    if args.reconstructor is None:  # the front end's models, unless named per role
        args.reconstructor = args.front_end
        if args.cues is None and args.mode == "rooms":
            args.cues = args.front_end
        if args.segmenter is None and args.front_end == SIMULATED:
            args.segmenter = SIMULATED
    if args.mode == "rooms" and args.cues is None:
        raise UserError("--cues: required in rooms mode (transition cues); or use --mode sliding_window")
    if args.segmenter == IMAGE:
        raise UserError("--segmenter image: the image front end has no segmenter (no weight-free "
                        "open-vocabulary segmenter exists); name a segmenter model or leave it out")
    known = plugins.front_end_entry_points()
    for role in roles:
        name = getattr(args, role)
        if name is not None and name not in (SIMULATED, IMAGE) and name not in known:
            models = sorted(n for n in known if n not in (SIMULATED, IMAGE))
            raise UserError(f"--{role} {name}: unknown front end; choose from {IMAGE}, {SIMULATED}, {', '.join(models)}")
    uses_image = IMAGE in (args.reconstructor, args.cues)
    if args.fov is not None and not 1.0 <= args.fov <= 179.0:
        raise UserError(f"--fov {args.fov}: outside [1, 179] degrees")
    if (args.fov is not None or args.intrinsics is not None) and not uses_image:
        raise UserError("--fov/--intrinsics: only used by the image front end")
    if args.intrinsics is not None:
        from ..io.intrinsics_file import read_intrinsics

        read_intrinsics(args.intrinsics)  # a bad file is reported before anything loads
    src = Path(args.input)
    simulated = [role for role in roles if getattr(args, role) == SIMULATED]
    found = scan_input(src, ground_truth_frames=bool(simulated) and args.simulated_source is None)
    sim_source = None
    if args.simulated_source is not None:
        if not simulated:
            raise UserError("--simulated-source: only used with a simulated front end (--reconstructor simulated ...)")
        sim_source = Path(args.simulated_source)
        if scan_input(sim_source, ground_truth_frames=True)["kind"] != "dataset":
            raise UserError(f"--simulated-source {sim_source}: not a lexisg-rgbd dataset folder (no meta.json)")
    elif simulated and found["kind"] != "dataset":
        raise UserError(f"--{simulated[0]} simulated: needs a lexisg-rgbd dataset folder (ground truth), got {src}; "
                        "or pass --simulated-source DATASET")
    options = {role: _opts(getattr(args, f"{role}_opt"), f"--{role}-opt") for role in roles}
    out = Path(args.out)
    _prepare_out(out, args.overwrite, inputs=[src] + ([sim_source] if sim_source is not None else []))
    _heavy_start()
    import numpy as onp

    from ..io.dataset import Dataset, VideoFile, load_dataset, open_rgb_stream
    from ..mapper.batch import map_sequence

    cfg = _mapper_config(args, image=uses_image)
    stream = open_rgb_stream(src)
    if isinstance(stream, VideoFile):
        stream = VideoFile(src, stride=args.stride, max_frames=args.max_frames)
    fronts: Dict[str, Any] = {}
    sim_fe = recon_log = image_fe = None
    if uses_image:
        intrinsics, where = _image_intrinsics(args, stream)
        image_fe = _image_front_end(intrinsics, args.fov)
        _print(f"front end: image-only (COLMAP structure from motion per room, plane-sweep depth, pixel-novelty "
               f"room cues; nothing downloaded); {where}")
        if args.segmenter is None and not args.no_objects:
            _print(image_fe.segmenter_note)
    for role in roles:
        name = getattr(args, role)
        if name is None:
            fronts[role] = None
            continue
        if name == IMAGE:
            fronts[role] = {"reconstructor": image_fe.reconstructor, "cues": image_fe.cue_encoder}[role]
            continue
        if name == SIMULATED:
            if sim_fe is None:
                sim_fe, recon_log, note = _simulated_front_end(
                    load_dataset(sim_source) if sim_source is not None else stream, args)
                if note:
                    _print(note)
            fronts[role] = {"reconstructor": recon_log, "cues": sim_fe.cue_encoder, "segmenter": sim_fe.segmenter}[role]
        else:
            fronts[role] = _model_front_end(name, role, options[role])
    if isinstance(stream, VideoFile):
        frames: Any = stream.read_all()
    else:
        frames = stream
        if args.max_frames is not None:
            frames = onp.stack([stream.rgb(i) for i in range(min(args.max_frames, stream.num_frames))])
    result = map_sequence(frames, fronts["reconstructor"], fronts["cues"], fronts["segmenter"], cfg,
                          timestamps=getattr(stream, "timestamps", None), progress=not args.no_progress)
    injected = recon_log.injected if recon_log is not None else ()
    if not result.live_rooms():
        _print("\n".join(_summary(result, injected=injected)))
        sys.stderr.write(f"lexisg run: error: no room could be reconstructed{_failure_reason(result)}\n")
        return EXIT_NO_MAP
    gt = stream if isinstance(stream, Dataset) else None
    label = "SIMULATED front end" if simulated else "no ground truth" if gt is None else src.name
    scores, written, figs = _finish(result, out, gt, not args.no_progress, label)
    if scores is not None:
        _write_metrics(out, {"simulated": bool(simulated) or bool(gt.simulated), "frames": int(result.timing.frames),
                             "lexisg": scores.as_dict()})
    for line in _summary(result, scores, injected=injected):
        _print(line)
    _print(_outputs_line(out, written, figs))
    return EXIT_OK
