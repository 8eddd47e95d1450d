"""The ``lexisg`` argument parser, and the mapper settings its options stand for."""

from __future__ import annotations

import argparse
import sys
from typing import Any, Optional

from .common import (EXIT_USER, FRONT_ENDS, IMAGE, IMAGE_BATCH, IMAGE_BOUNDARY_WINDOW, IMAGE_WEAK_EDGE_PRIOR,
                     SIMULATED, UserError)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.print_usage(sys.stderr)
        sys.stderr.write(f"lexisg: error: {message}\n")
        raise SystemExit(EXIT_USER)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} must be >= 1")
    return v


def _add_mapper_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("mapper")
    g.add_argument("--mode", choices=("rooms", "sliding_window"), default="rooms",
                   help="LEXI-SG rooms (default) or the sliding-window baseline")
    g.add_argument("--batch-size", type=_positive_int, default=None,
                   help=f"frames per reconstruction (paper: 60; default 60, the image front end {IMAGE_BATCH})")
    g.add_argument("--window", type=_positive_int, default=30, help="sliding-window size (baseline only)")
    g.add_argument("--no-loop-closure", action="store_true", help="disable loop closure")
    g.add_argument("--min-room-length", type=_positive_int, default=None,
                   help="frames before a room may end (default 25; demo: about 4 s of walking)")
    g.add_argument("--persistence", type=_positive_int, default=None,
                   help="hysteresis persistence, frames (default 8; demo: about 1.3 s of walking)")
    g.add_argument("--no-exit-trigger", action="store_true",
                   help="end rooms only on entering a cue (paper rule); default also cuts when a sustained cue ends")
    g.add_argument("--no-objects", action="store_true", help="skip object lifting")


def _add_output_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="replace the outputs of a previous run in --out (without it a non-empty --out is refused)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_simulation_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("simulated front end")
    g.add_argument("--noise", choices=("default", "zero"), default="default",
                   help="simulated front-end noise (zero: the ground truth itself)")
    g.add_argument("--inject-failures", action="store_true",
                   help="let the simulated reconstructor fail batches on purpose (off by default)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lexisg", description="LEXI-SG: room-based monocular 3D scene-graph mapping (JAX back end)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    d = sub.add_parser("demo", help="synthetic apartment -> dataset -> map (simulated front end by default) -> outputs + metrics")
    d.add_argument("--out", default="lexisg_demo", help="output folder (default ./lexisg_demo); the rendered "
                   "dataset goes to OUT/dataset/ ('lexisg eval OUT' scores against it)")
    d.add_argument("--rooms", type=_positive_int, default=4, help="rooms besides the corridor (3..12, default 4)")
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--width", type=_positive_int, default=None, help="default 320 (image front end), 160 (simulated)")
    d.add_argument("--height", type=_positive_int, default=None, help="default 240 (image front end), 120 (simulated)")
    d.add_argument("--fps", type=float, default=None,
                   help="walkthrough frame rate (frames per second of walking; default 3 image, 6 simulated)")
    d.add_argument("--front-end", choices=FRONT_ENDS, default=SIMULATED,
                   help="simulated (default): the simulated reconstructor, cues and segmenter; image: map the "
                        "rendered pixels with the image-only front end (objects from the simulated segmenter; "
                        "needs the 'image' extra, and takes far longer on a CPU)")
    d.add_argument("--baseline", action="store_true", help="also run the sliding-window baseline and compare ATE")
    d.add_argument("--rerun", action="store_true", help="also write a rerun recording (needs rerun-sdk)")
    _add_simulation_options(d)
    _add_output_options(d)
    _add_mapper_options(d)

    r = sub.add_parser("run", help="map a dataset folder, an image folder or a video")
    r.add_argument("input", help="lexisg-rgbd dataset folder, image folder or video file")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--front-end", choices=FRONT_ENDS, default=IMAGE,
                   help="image (default): classical multi-view geometry, nothing downloaded; simulated: needs a "
                        "dataset's ground truth. --reconstructor/--cues/--segmenter override it per role")
    r.add_argument("--fov", type=float, default=None,
                   help="horizontal field of view in degrees when the intrinsics are unknown (image front end; default 60)")
    r.add_argument("--intrinsics", default=None, metavar="FILE",
                   help="camera intrinsics: JSON with fx, fy, cx, cy, or text with 4 numbers or a 3x3 matrix "
                        "(image front end; a dataset folder's own intrinsics.json is used otherwise)")
    for role, default in (("reconstructor", None), ("cues", None), ("segmenter", None)):
        r.add_argument(f"--{role}", default=default,
                       help=f"{role} front end by name ('{IMAGE}', '{SIMULATED}' or a model name)")
        r.add_argument(f"--{role}-opt", action="append", default=[], metavar="KEY=VALUE",
                       help=f"option for the {role}'s from_local (repeatable), e.g. checkpoint=PATH")
    r.add_argument("--simulated-source", default=None, metavar="DATASET",
                   help="dataset whose ground truth the simulated front ends read when INPUT is an image "
                        "folder or video of its frames (the map itself then has no ground truth)")
    r.add_argument("--stride", type=_positive_int, default=1, help="keep every n-th video frame")
    r.add_argument("--max-frames", type=_positive_int, default=None)
    _add_simulation_options(r)
    _add_output_options(r)
    _add_mapper_options(r)

    e = sub.add_parser("eval", help="score a saved output folder against a dataset's ground truth")
    e.add_argument("output", help="output folder of 'lexisg run' or 'lexisg demo' (holds scene_graph/)")
    e.add_argument("--gt", default=None,
                   help="lexisg-rgbd dataset folder with the ground truth (default: OUTPUT/dataset, the demo's)")
    e.add_argument("--json", action="store_true", help="print the scores as JSON")

    w = sub.add_parser("weights", help="check a downloaded checkpoint against the weights manifest (model extras)")
    w.add_argument("action", choices=("verify",), help="verify: print the file's sha256 and pin it where unrecorded")
    w.add_argument("path", help="checkpoint file")
    w.add_argument("--name", default=None, help="manifest entry (default: the entry whose file name it has)")

    o = sub.add_parser("optimize", help="optimise a pose-graph file (g2o SE(3) or LEXISG Sim(3) text)")
    o.add_argument("input", help="graph file (.g2o, or a LEXISG_SIM3_GRAPH text file)")
    o.add_argument("output", nargs="?", default=None, help="optimised graph file (same format); or --out")
    o.add_argument("--out", dest="out", default=None, help="optimised graph file (same format as the input)")
    o.add_argument("--robust", choices=("none", "huber", "cauchy"), default="none")
    o.add_argument("--robust-scale", type=float, default=1.0)
    o.add_argument("--max-iterations", type=_positive_int, default=100)
    o.add_argument("--init", choices=("odometry", "chordal", "spanning_tree"), default="odometry",
                   help="start of the solve: the file's poses, chordal relaxation, or spanning tree")
    o.add_argument("--certify", action="store_true",
                   help="SE(3) only: check global optimality (SE-Sync's certificate) and print it")
    return p


def _mapper_config(args: argparse.Namespace, fps: Optional[float] = None, image: bool = False) -> Any:
    """The MapperConfig of the options; with ``fps`` (the demo) the frame counts of the
    room cut default to fixed walking times instead of fixed frame counts. ``image``:
    the image front end's default batch size and weak-edge prior."""
    from ..mapper.config import MapperConfig

    if args.batch_size is None:
        args.batch_size = IMAGE_BATCH if image else 60

    persistence = args.persistence or (max(3, round(1.3 * fps)) if fps else 8)
    min_room = args.min_room_length or (max(10, round(4.2 * fps)) if fps else 25)
    exit_persistence = max(2, round(0.8 * fps)) if fps else 5

    overlap = 3
    if args.mode == "sliding_window" and not overlap < args.window <= args.batch_size:
        raise UserError(f"--window {args.window} must be above the overlap ({overlap}) and at most --batch-size ({args.batch_size})")
    return MapperConfig(
        mode=args.mode, max_batch=args.batch_size, window_size=args.window,
        loop_closure=not args.no_loop_closure and args.mode == "rooms",
        min_room_length=min_room, persistence=persistence, exit_persistence=exit_persistence,
        exit_trigger=not args.no_exit_trigger, lift_objects=not args.no_objects,
        weak_edge_prior=image and IMAGE_WEAK_EDGE_PRIOR, boundary_window=image and IMAGE_BOUNDARY_WINDOW,
    )
