"""The ``lexisg`` command: ``demo``, ``run``, ``eval``, ``optimize`` and ``weights verify``.

Exit codes
----------
0  success.
2  a user mistake: bad option, missing file or folder, missing weights or package,
   unreadable input (one line on stderr, no traceback).
3  the run finished but produced no usable map (every room failed).
1  an unexpected internal error (traceback shown: please report it).
130  interrupted.

Front ends for ``run`` are named (``--reconstructor``, ``--cues``, ``--segmenter``) and
built lazily by name, so a missing torch or upstream package is a one-line error only
when that front end is asked for. ``simulated`` works on a ``lexisg-rgbd`` dataset
folder (it needs the ground truth), or on an image folder / video of a dataset's frames
with ``--simulated-source DATASET`` (the map then has no ground truth); injected
failures are off unless ``--inject-failures``. The model names are those of the
``lexisg_jax.front_ends`` entry points (:mod:`lexisg_jax.plugins`) and take
``--<role>-opt KEY=VALUE`` options passed to their ``from_local`` (for example
``checkpoint=/path/model.pth``).

Responsiveness: this module imports no JAX or numpy at import time. ``demo``, ``run``
and ``eval`` check their arguments, the output folder and the input files (every
frame file's header and end, :mod:`lexisg_jax.io.frame_scan`) before loading JAX, so a
mistake is reported in well under a second. A non-empty ``--out`` is refused unless
``--overwrite`` is given, which removes the previous run's outputs first (and refuses
a folder holding files lexisg does not write). ``run`` on a dataset with ground truth
writes ``metrics.json``; the demo saves its dataset in ``OUT/dataset/`` and ``lexisg
eval OUT`` scores against it with the very same ground truth (the dataset's
``gt_cloud.ply``, poses and room boxes), so it prints the demo's numbers.

XLA runs single-threaded (``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1`` unless ``XLA_FLAGS`` is already set): the mapper's
kernels are small, and on a busy CPU a multi-threaded XLA loses far more to thread
hand-offs than it gains (the pose-graph solve ran 10-50x slower on the shared 2-core
box). JAX compiles the mapper's kernels once per process; the compiled code is cached on
disk in ``$LEXISG_JAX_CACHE`` (default ``~/.cache/lexisg_jax/jax``; ``off`` disables)
so later runs start faster.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from .errors import LexisgError
from .plugins import front_end_entry_points, load_front_end_entry

__all__ = ["main", "build_parser", "enable_compilation_cache"]

EXIT_OK, EXIT_INTERNAL, EXIT_USER, EXIT_NO_MAP, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

#: Front-end name -> "module:factory" (imported only when asked for).
SIMULATED = "simulated"
#: The image-only front end (entry point of that name): the default of run and demo.
IMAGE = "image"
FRONT_ENDS = (IMAGE, SIMULATED)
#: Frames per room batch with the image front end (COLMAP's cost grows with the batch).
IMAGE_BATCH = 24


class UserError(LexisgError):
    """A mistake in how the command was called (exit code 2)."""


def enable_compilation_cache() -> Optional[str]:
    """Point JAX's persistent compilation cache at ``$LEXISG_JAX_CACHE``; returns the folder."""
    import jax

    where = os.environ.get("LEXISG_JAX_CACHE", str(Path.home() / ".cache" / "lexisg_jax" / "jax"))
    if where.lower() in ("off", "none", "0", ""):
        return None
    try:
        Path(where).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except (OSError, AttributeError):
        return None
    return where


def _heavy_start() -> None:
    """Load JAX (float64, the compilation cache): called by a command once its cheap
    checks of the arguments and input files have passed."""
    import jax

    jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()


# --- argument parsing -----------------------------------------------------------------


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

    d = sub.add_parser("demo", help="synthetic apartment -> dataset -> map (image-only front end by default) -> outputs + metrics")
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


# --- helpers ---------------------------------------------------------------------------


def _mapper_config(args: argparse.Namespace, fps: Optional[float] = None, image: bool = False) -> Any:
    """The MapperConfig of the options; with ``fps`` (the demo) the frame counts of the
    room cut default to fixed walking times instead of fixed frame counts. ``image``:
    the image front end's default batch size."""
    from .mapper.config import MapperConfig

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
    )


def _opts(pairs: Sequence[str], flag: str) -> Dict[str, Any]:
    out: Dict[str, Any] = {}
    for item in pairs:
        if "=" not in item:
            raise UserError(f"{flag} {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        if not k.isidentifier():
            raise UserError(f"{flag} {item!r}: {k!r} is not an option name")
        low = v.lower()
        if low.endswith((".pth", ".pt", ".safetensors", ".bin", ".ckpt")) and not Path(v).is_file():
            raise UserError(f"{flag} {k}={v}: weights file not found")
        out[k] = v
    return out


def _model_front_end(name: str, role: str, options: Dict[str, Any]) -> Any:
    found = front_end_entry_points()
    models = sorted(n for n in found if n != SIMULATED)
    if name not in found or name == SIMULATED:
        raise UserError(f"--{role} {name}: unknown front end; choose from {SIMULATED}, {', '.join(models)}")
    try:
        factory = load_front_end_entry(name)
        return factory.from_local(**options)
    except LexisgError:
        raise
    except ImportError as err:
        raise UserError(f"--{role} {name}: missing package ({err}); install the model extras (pip install 'lexisg_jax[models]')") from None
    except TypeError as err:
        missing = re.findall(r"'(\w+)'", str(err)) if "missing" in str(err) else []
        if missing:
            need = " ".join(f"--{role}-opt {m}=PATH" for m in missing)
            raise UserError(f"--{role} {name}: model files not given; pass {need} "
                            "(weights: see models/weights_manifest.json)") from None
        raise UserError(f"--{role} {name}: bad options ({err})") from None


def _simulated() -> Any:
    try:
        return load_front_end_entry(SIMULATED)
    except (LexisgError, ImportError) as err:
        raise UserError(f"the simulated front end is not available ({err})") from None


def _image_front_end(intrinsics: Any = None, fov: Optional[float] = None) -> Any:
    """The image-only front end (entry point ``image``): reconstructor, cue encoder,
    ``segmenter_note``. ``intrinsics`` ``(fx, fy, cx, cy)`` or None (then ``fov``)."""
    if IMAGE not in front_end_entry_points():
        raise UserError("the image front end is not installed (its 'image' entry point is missing): "
                        "pip install -e '.[image]' in the project folder")
    try:
        module = load_front_end_entry(IMAGE)
        return module.make_image_frontend(intrinsics=intrinsics, fov_deg=fov)
    except ImportError as err:
        raise UserError(f"the image front end needs pycolmap ({err}): pip install 'lexisg_jax[image]'") from None


def _image_intrinsics(args: argparse.Namespace, stream: Any) -> Tuple[Any, str]:
    """Intrinsics for the image front end and a line saying where they came from."""
    if args.intrinsics is not None:
        from .io.intrinsics_file import read_intrinsics

        k = read_intrinsics(args.intrinsics)
        return k, f"intrinsics from {args.intrinsics}: fx {k[0]:g}, fy {k[1]:g}, cx {k[2]:g}, cy {k[3]:g}"
    cam = getattr(stream, "camera", None)
    if cam is not None:
        return (cam.fx, cam.fy, cam.cx, cam.cy), "intrinsics from the dataset's intrinsics.json"
    fov = 60.0 if args.fov is None else args.fov
    return None, (f"intrinsics unknown: focal length from a {fov:g} degree horizontal field of view "
                  f"({'--fov' if args.fov is not None else 'default; set --fov or --intrinsics'}), refined by bundle adjustment")


def _failure_reason(result: Any) -> str:
    """The first failed room's reason, for the one-line error when no room was mapped."""
    failed = result.failed_rooms()
    return f": {failed[0].reason}" if failed else ""


def _print(msg: str = "") -> None:
    print(msg, flush=True)


#: Everything a run or demo writes into --out (what --overwrite may remove).
OUTPUT_NAMES = ("scene_graph", "ply", "openlex3d", "keyframes.tum", "dsg.json", "metrics.json",
                "map_top_down.png", "room_timeline.png", "map.rrd", "dataset")


def _prepare_out(out: Path, overwrite: bool, inputs: Sequence[Path] = ()) -> None:
    """Refuse a non-empty ``out`` unless ``overwrite``; then clear the previous outputs
    (only names lexisg writes: a folder holding anything else is refused)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: is a file, expected a folder")
    for src in inputs:
        if src.resolve() == out.resolve() or out.resolve() in src.resolve().parents:
            raise UserError(f"--out {out}: holds the input {src}; write the outputs to another folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"--out {out}: folder exists and is not empty; pass --overwrite to replace "
                            "its previous outputs, or choose another folder")
        foreign = sorted(p.name for p in out.iterdir() if p.name not in OUTPUT_NAMES)
        if foreign:
            raise UserError(f"--out {out}: --overwrite clears only lexisg outputs, but the folder also holds "
                            f"{foreign[0]!r}" + (f" and {len(foreign) - 1} more" if len(foreign) > 1 else "")
                            + "; choose another folder")
        import shutil

        for p in out.iterdir():
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


class _InjectionLog:
    """Wraps a simulated reconstructor and notes the batches whose failure it injected."""

    def __init__(self, reconstructor: Any) -> None:
        self._inner = reconstructor
        self.injected: List[frozenset] = []

    def reconstruct(self, images: Any, frame_ids: Any) -> Any:
        with_record = getattr(self._inner, "reconstruct_with_record", None)
        if with_record is None:
            return self._inner.reconstruct(images, frame_ids)
        recon, record = with_record(images, frame_ids)
        if getattr(record, "failed", False):
            self.injected.append(frozenset(int(i) for i in record.frame_ids))
        return recon

    def relative_pose(self, images_p: Any, images_q: Any) -> Any:
        return self._inner.relative_pose(images_p, images_q)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def _simulated_front_end(source: Any, args: argparse.Namespace) -> Any:
    """The simulated front end over ``source`` with the options' noise; injected failures
    only with ``--inject-failures``. Returns ``(front end, reconstructor, note)``."""
    sim = _simulated()
    if args.noise == "zero":
        noise = sim.SimulatedNoise.zero(seed=getattr(args, "seed", 0))
        if args.inject_failures:
            noise = dataclasses.replace(noise, failure_prob=sim.SimulatedNoise().failure_prob)
    else:
        noise = sim.SimulatedNoise(seed=getattr(args, "seed", 0))
        if not args.inject_failures:
            noise = dataclasses.replace(noise, failure_prob=0.0)
    fe = sim.make_simulated_frontend(source, noise)
    note = ""
    if args.inject_failures:
        note = (f"injected failures ON (--inject-failures): the simulated reconstructor fails a batch on purpose "
                f"with probability {noise.failure_prob:g}; rooms marked 'injected' below failed that way")
    return fe, _InjectionLog(fe.reconstructor), note


def _summary(result: Any, scores: Any = None, label: str = "", injected: Sequence[frozenset] = ()) -> List[str]:
    rooms = result.live_rooms()
    failed = result.failed_rooms()
    lines = [
        f"rooms: {len(rooms)} in the map ({len(result.rooms)} batches reconstructed, "
        f"{sum(1 for r in result.rooms if r.merged_from)} loop-closure merges, {len(failed)} failed)",
        f"objects: {sum(r.objects.count for r in rooms)}",
        f"edges: {len(result.live_edges())} ({sum(1 for e in result.live_edges() if e.kind == 1)} loop closure)",
        f"mapper time: {result.timing.mapper:.1f} s for {result.timing.frames} frames "
        f"(front end {result.timing.front_end:.1f} s excluded; optimiser {result.timing.optimizer:.1f} s)",
    ]
    for r in failed:
        why = r.reason
        if frozenset(int(i) for i in r.frame_ids.tolist()) in set(injected):
            why += " [injected on purpose by the simulated front end: --inject-failures]"
        lines.append(f"  failed room {r.id} (frames {r.segment[0]}..{r.segment[1]}): {why}")
    if scores is not None:
        lines.append(f"ATE RMSE{label}: {scores.ate_rmse:.4f} m over {scores.keyframes} keyframes (Sim(3)-aligned, evo's method)")
        if scores.chamfer is not None:
            lines.append(f"chamfer distance: {scores.chamfer:.4f} m (accuracy {scores.accuracy:.4f}, completion {scores.completion:.4f})")
        if scores.room_precision is not None:
            lines.append(f"room precision / recall (Hydra): {scores.room_precision:.3f} / {scores.room_recall:.3f}")
    return lines


def _finish(result: Any, out: Path, dataset: Any, progress: bool, title: str) -> Tuple[Any, Dict[str, Any], List[Path]]:
    """Score (when ``dataset`` has ground truth), export and draw, with a step bar.
    Returns ``(scores or None, written, pictures)``."""
    from tqdm.auto import tqdm

    from .export import export_all
    from .mapper.evaluation import score_dataset
    from .viz import plot_timeline, plot_top_down

    steps = (["scoring against the ground truth"] if dataset is not None else []) + ["writing outputs", "drawing pictures"]
    bar = tqdm(total=len(steps), desc="finishing", unit="step", disable=not progress,
               bar_format="{desc}: {n}/{total} steps [{elapsed}]")
    scores = None
    if dataset is not None:
        bar.set_description_str(f"finishing: {steps[0]}")
        try:
            scores = score_dataset(result, dataset)
        except LexisgError as err:  # the map is still written; the reason is printed whole
            sys.stderr.write(f"lexisg: scoring skipped: {err}\n")
        bar.update(1)
    bar.set_description_str("finishing: writing outputs")
    written = export_all(result, out)
    bar.update(1)
    bar.set_description_str("finishing: drawing pictures")
    align = None if scores is None else scores.alignment
    gt_positions = None if dataset is None else dataset.poses_c2w[:, :3, 3]
    if scores is not None:
        title += f", ATE {scores.ate_rmse:.3f} m"
    figs = [
        plot_top_down(result, out / "map_top_down.png", gt_positions=gt_positions, align=align,
                      title=f"LEXI-SG map, top-down ({title})"),
        plot_timeline(result, out / "room_timeline.png",
                      gt_room_ids=None if dataset is None else dataset.room_ids,
                      title="Room segmentation timeline"),
    ]
    bar.update(1)
    bar.set_description_str("finishing")
    bar.close()
    return scores, written, figs


def _outputs_line(out: Path, written: Dict[str, Any], figs: Sequence[Path], extra: Sequence[str] = ()) -> str:
    return (f"outputs in {out}/: " + ", ".join(
        [*extra, "scene_graph/", f"ply/ ({len(written['ply']['rooms'])} rooms, {len(written['ply']['objects'])} "
         "objects, map.ply)", "keyframes.tum", "openlex3d/", *(["dsg.json"] if "spark_dsg" in written else []),
         *(["metrics.json"] if (out / "metrics.json").is_file() else []), *(f.name for f in figs)]))


def _write_metrics(out: Path, metrics: Dict[str, Any]) -> None:
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1), encoding="utf-8")


# --- commands ----------------------------------------------------------------------------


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
    from .io.dataset import load_dataset, save_dataset
    from .mapper.batch import map_sequence
    from .mapper.evaluation import score_map
    from .mapper.sliding_window import sliding_window_config
    from .synthetic.camera import PinholeCamera
    from .synthetic.floorplan import FloorPlanConfig
    from .synthetic.sequence import CueThresholds, SyntheticSequence
    from .synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
    from .synthetic.world import WorldConfig, make_world
    from .viz import log_rerun

    cfg = _mapper_config(args, fps=args.fps, image=image)
    t_start = time.perf_counter()
    progress = not args.no_progress
    if image:
        _print("LEXI-SG demo on the IMAGE-ONLY front end: a procedural apartment rendered by ray casting (SIMULATED")
        _print("world); rooms and geometry come from its pixels alone (COLMAP structure from motion per room,")
        _print("plane-sweep depth, pixel-novelty room cues, nothing downloaded). Objects come from the SIMULATED")
        _print("segmenter (ground-truth instance masks with noise, models/simulated.py): no weight-free")
        _print("open-vocabulary segmenter exists. Scores are against the simulated world's ground truth.")
    else:
        _print("LEXI-SG demo on a SIMULATED front end: a procedural apartment rendered by ray casting; the")
        _print("reconstructor, cue encoder and segmenter are simulations derived from ground truth with")
        _print("model-like noise (models/simulated.py), NOT learned models. Numbers below are simulated results.")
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


def cmd_run(args: argparse.Namespace) -> int:
    from .io.frame_scan import scan_input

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
    known = front_end_entry_points()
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
        from .io.intrinsics_file import read_intrinsics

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

    from .io.dataset import Dataset, VideoFile, load_dataset, open_rgb_stream
    from .mapper.batch import map_sequence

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


def cmd_eval(args: argparse.Namespace) -> int:
    from .io.frame_scan import scan_input

    out = Path(args.output)
    if not (out / "scene_graph").is_dir():
        raise UserError(f"{out}: no scene_graph/ folder (not an output of 'lexisg run' or 'lexisg demo')")
    if args.gt is None:
        gt = out / "dataset"
        if not gt.is_dir():
            raise UserError(f"--gt: required ({out} holds no dataset/ folder; the demo writes one there)")
    else:
        gt = Path(args.gt)
        if not gt.is_dir():
            raise UserError(f"--gt {gt}: ground-truth dataset folder does not exist")
    if scan_input(gt)["kind"] != "dataset":
        raise UserError(f"--gt {gt}: not a lexisg-rgbd dataset folder (no meta.json)")
    _heavy_start()
    from .export import load_map
    from .io.dataset import load_dataset
    from .mapper.evaluation import score_dataset

    result = load_map(out / "scene_graph")
    scores = score_dataset(result, load_dataset(gt))
    if args.json:
        _print(json.dumps(scores.as_dict(), indent=1))
    else:
        for line in _summary(result, scores):
            _print(line)
    return EXIT_OK


def cmd_optimize(args: argparse.Namespace) -> int:
    import jax

    from .optim import OptimizerConfig, cost, optimize

    src = Path(args.input)
    if not src.is_file():
        raise UserError(f"{src}: no such file")
    if args.output is not None and args.out is not None and args.output != args.out:
        raise UserError("give the output file once (positional or --out)")
    args.output = args.output or args.out
    if args.output is None:
        raise UserError("no output file: pass --out FILE")
    if Path(args.output).is_dir():
        raise UserError(f"--out {args.output}: is a folder, expected a file name")
    first = ""
    with open(src, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.strip() and not line.lstrip().startswith("#"):
                first = line.split()[0]
                break
    robust = None if args.robust == "none" else args.robust
    if not args.robust_scale > 0:
        raise UserError(f"--robust-scale {args.robust_scale}: must be positive")
    if first == "LEXISG_SIM3_GRAPH":
        from .io import sim3_text as fmt

        read, write, mode = fmt.read_sim3_graph, fmt.write_sim3_graph, "sim3"
    else:
        from .io import g2o as fmt

        read, write, mode = fmt.read_g2o, fmt.write_g2o, "se3"
    if args.certify and mode != "se3":
        raise UserError("--certify: only for SE(3) graphs (g2o files)")
    parsed = read(src)
    graph, ids = (parsed[0], parsed[1]) if isinstance(parsed, tuple) else (parsed.graph, getattr(parsed, "ids", None))
    config = OptimizerConfig(mode=mode, robust_loss=robust, robust_scale=args.robust_scale,
                             max_iterations=args.max_iterations, init=args.init)
    before = float(cost(graph, config))
    t0 = time.perf_counter()
    solved, info = jax.block_until_ready(optimize(graph, config))  # time to the answer
    seconds = time.perf_counter() - t0
    after = float(cost(solved, config))
    write(args.output, solved, ids) if ids is not None else write(args.output, solved)
    _print(f"{src.name}: {mode.upper()} graph, cost before {before:.6g}, after {after:.10g} "
           f"({int(info.iterations)} iterations, {'converged' if bool(info.converged) else 'not converged'}, {seconds:.2f} s)")
    if args.certify:
        from .optim import certify

        t0 = time.perf_counter()
        cert = jax.block_until_ready(certify(graph, solved))
        _print(f"certificate: {'certified global optimum' if bool(cert.certified) else 'NOT certified'}"
               f" (min eigenvalue {float(cert.min_eigenvalue):.3e}, off the null space "
               f"{float(cert.eigengap):.3e}, tolerance {float(cert.eta):.1e}); SE-Sync objective "
               f"{float(cert.objective):.10g} (at the solution {float(cert.objective_at_solution):.10g}), "
               f"{time.perf_counter() - t0:.2f} s")
    _print(f"wrote {args.output}")
    return EXIT_OK


def _command_entry(name: str) -> Any:
    """A command a front-end package registers (entry point group ``lexisg_jax.commands``)."""
    from importlib.metadata import entry_points

    found = {ep.name: ep for ep in entry_points(group="lexisg_jax.commands")}
    if name not in found:
        raise UserError(f"{name}: comes with the model extras; install them (pip install 'lexisg_jax[models]')")
    return found[name].load()


def cmd_weights(args: argparse.Namespace) -> int:
    return int(_command_entry("weights")(args.action, args.path, args.name))


COMMANDS = {"demo": cmd_demo, "run": cmd_run, "eval": cmd_eval, "optimize": cmd_optimize, "weights": cmd_weights}
#: Commands that check their arguments and inputs before loading JAX (``_heavy_start``);
#: ``weights`` never needs JAX.
CHECK_FIRST = ("demo", "run", "eval", "weights")


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``lexisg`` console script; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
    try:
        if args.command not in CHECK_FIRST:
            _heavy_start()
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        sys.stderr.write("lexisg: interrupted\n")
        return EXIT_INTERRUPTED
    except (LexisgError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as err:
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        sys.stderr.write(f"lexisg {args.command}: error: {msg}\n")
        return EXIT_USER


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
