"""Front ends by name for ``run`` and ``demo``: models from entry points (built lazily,
with their ``--<role>-opt`` options), the image-only front end and the simulated one."""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from .. import plugins
from ..errors import LexisgError
from .common import IMAGE, SIMULATED, UserError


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
    found = plugins.front_end_entry_points()
    models = sorted(n for n in found if n != SIMULATED)
    if name not in found or name == SIMULATED:
        raise UserError(f"--{role} {name}: unknown front end; choose from {SIMULATED}, {', '.join(models)}")
    try:
        factory = plugins.load_front_end_entry(name)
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
        return plugins.load_front_end_entry(SIMULATED)
    except (LexisgError, ImportError) as err:
        raise UserError(f"the simulated front end is not available ({err})") from None


def _image_front_end(intrinsics: Any = None, fov: Optional[float] = None) -> Any:
    """The image-only front end (entry point ``image``): reconstructor, cue encoder,
    ``segmenter_note``. ``intrinsics`` ``(fx, fy, cx, cy)`` or None (then ``fov``)."""
    if IMAGE not in plugins.front_end_entry_points():
        raise UserError("the image front end is not installed (its 'image' entry point is missing): "
                        "pip install -e '.[image]' in the project folder")
    try:
        module = plugins.load_front_end_entry(IMAGE)
        return module.make_image_frontend(intrinsics=intrinsics, fov_deg=fov)
    except ImportError as err:
        raise UserError(f"the image front end needs pycolmap ({err}): pip install 'lexisg_jax[image]'") from None


def _image_intrinsics(args: argparse.Namespace, stream: Any) -> Tuple[Any, str]:
    """Intrinsics for the image front end and a line saying where they came from."""
    if args.intrinsics is not None:
        from ..io.intrinsics_file import read_intrinsics

        k = read_intrinsics(args.intrinsics)
        return k, f"intrinsics from {args.intrinsics}: fx {k[0]:g}, fy {k[1]:g}, cx {k[2]:g}, cy {k[3]:g}"
    cam = getattr(stream, "camera", None)
    if cam is not None:
        return (cam.fx, cam.fy, cam.cx, cam.cy), "intrinsics from the dataset's intrinsics.json"
    fov = 60.0 if args.fov is None else args.fov
    return None, (f"intrinsics unknown: focal length from a {fov:g} degree horizontal field of view "
                  f"({'--fov' if args.fov is not None else 'default; set --fov or --intrinsics'}), refined by bundle adjustment")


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
