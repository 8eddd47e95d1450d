#!/usr/bin/env python
"""Smoke-run every front-end model in one process and write a JSON report.

The models are built one after the other in one process, in the mapper's order
(reconstructors, cue encoders, segmenter), because that is where real runs break:
global Hydra state, GPU memory held by JAX, ``torch.load`` defaults. On a few frames
each runs what the mapper asks of it (reconstruction and a pair estimate, image and
text cues, segmentation); then a short ``lexisg run`` maps the frames with the
models that loaded. The report (``--report``, default ``smoke_report.json``) has per
model: ``status`` (``ok``, ``skipped`` with the reason, ``failed`` with the error),
load and run seconds, peak GPU memory, output shapes; plus the torch -> JAX
zero-copy check and the run's exit code. Exit code 1 if a model that was tried failed.
``--budget-s`` (default 360) skips what is left once that much time is spent, so one
call stays within about 8 minutes.

Two modes:

- real models (default): CUDA and the local weights under ``--weights`` (default
  ``$LEXISG_WEIGHTS`` or ``~/.cache/lexisg/weights``), file names as in
  ``models/weights_manifest.json``::

      mapanything/model.safetensors (+ config.json)   vggt/model.pt
      dinotxt/<head .pth>, dinotxt/<backbone .pth>, dinotxt/bpe_simple_vocab_16e6.txt.gz
      openclip/open_clip_pytorch_model.bin            ram/ram_plus_swin_large_14m.pth
      groundingdino/groundingdino_swint_ogc.pth, groundingdino/GroundingDINO_SwinT_OGC.py
      sam2/sam2.1_hiera_large.pt

  with code checkouts ``--mapanything-repo`` (its ``configs/train.yaml``),
  ``--dinov2-repo`` and ``--dinov3-repo``; a model whose files are absent is skipped;
- ``--standins``: on the CPU, with the upstream stand-ins of the test suite
  (``tests/upstream_standins``: same signatures, shapes and global Hydra behaviour as
  upstream, no network weights) and stand-in checkpoint files; this checks the
  loading and the one-process order, not the models.

Example::

    python scripts/gpu_smoke.py --weights /data/weights --mapanything-repo ~/map-anything \\
        --dinov2-repo ~/dinov2 --dinov3-repo ~/dinov3 --report smoke.json
    python scripts/gpu_smoke.py --standins --report smoke_cpu.json
"""

from __future__ import annotations

import os

# Before anything imports JAX or a Hugging Face library (both read these once).
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
for _key in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE"):
    os.environ.setdefault(_key, "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable, Dict, List, Optional, Tuple  # noqa: E402

import numpy as onp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: Model names (those of ``lexisg run``) and roles, in the mapper's order.
ORDER: Tuple[Tuple[str, str], ...] = (
    ("mapanything", "reconstructor"),
    ("vggt", "reconstructor"),
    ("dinotxt", "cues"),
    ("openclip", "cues"),
    ("grounded-sam2", "segmenter"),
)
SAM2_CONFIG = "configs/sam2.1/sam2.1_hiera_l.yaml"


def synthetic_images(n: int = 4, h: int = 480, w: int = 640) -> onp.ndarray:
    """A textured scene seen from a camera sliding sideways (uint8, (n, h, w, 3))."""
    rng = onp.random.default_rng(0)
    texture = rng.uniform(0, 255, (h // 8, (w + 16 * n) // 8, 3))
    texture = onp.kron(texture, onp.ones((8, 8, 1)))
    return onp.stack([texture[:h, 16 * i : 16 * i + w] for i in range(n)]).astype(onp.uint8)


def load_images(folder: Optional[str], n: int, hw: Tuple[int, int]) -> onp.ndarray:
    if folder is None:
        return synthetic_images(n, *hw)
    import cv2

    paths = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[:n]
    if not paths:
        raise SystemExit(f"--images: no .jpg/.png in {folder}")
    imgs = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    h, w = imgs[0].shape[:2]
    return onp.stack([cv2.resize(i, (w, h)) for i in imgs])


# --- where each model's files are --------------------------------------------------


def _missing(paths: List[Path]) -> Optional[str]:
    for p in paths:
        if not p.exists():
            return f"no file at {p}"
    return None


def real_options(args: argparse.Namespace, device: str) -> Dict[str, Any]:
    """name -> ``from_local`` keyword arguments, or a string saying why it is skipped."""
    from models.weights import entry

    w = Path(args.weights).expanduser()
    out: Dict[str, Any] = {}
    ma_cfg = Path(args.mapanything_repo or "-").expanduser() / "configs" / "train.yaml"
    ma = w / "mapanything" / "model.safetensors"
    out["mapanything"] = _missing([ma, ma_cfg]) or dict(
        hydra_config=ma_cfg, checkpoint=ma, weights=args.mapanything_weights, device=device,
        **({"dinov2_repo": args.dinov2_repo} if args.dinov2_repo else {}))
    out["vggt"] = _missing([w / "vggt" / "model.pt"]) or dict(checkpoint=w / "vggt" / "model.pt", device=device)
    d = w / "dinotxt"
    head, bb, bpe = d / entry("dinotxt-vitl16").file, d / entry("dinov3-vitl16-backbone").file, d / "bpe_simple_vocab_16e6.txt.gz"
    repo = Path(args.dinov3_repo or "-").expanduser()
    out["dinotxt"] = _missing([head, bb, bpe, repo / "hubconf.py"]) or dict(
        dinov3_repo=repo, weights=head, backbone_weights=bb, bpe_vocab=bpe, device=device)
    oc = w / "openclip" / "open_clip_pytorch_model.bin"
    out["openclip"] = _missing([oc]) or dict(checkpoint=oc, device=device)
    files = dict(
        ram_checkpoint=w / "ram" / "ram_plus_swin_large_14m.pth",
        groundingdino_config=w / "groundingdino" / "GroundingDINO_SwinT_OGC.py",
        groundingdino_checkpoint=w / "groundingdino" / "groundingdino_swint_ogc.pth",
        sam2_checkpoint=w / "sam2" / "sam2.1_hiera_large.pt",
    )
    out["grounded-sam2"] = _missing(list(files.values())) or dict(files, sam2_config=SAM2_CONFIG, device=device)
    return out


def standin_options(folder: Path) -> Dict[str, Any]:
    """Stand-in checkpoints and checkouts in ``folder``; the same keyword arguments."""
    import torch
    import upstream_standins as standins
    from ram.models import RAMPlus
    from sam2.sam2_video_predictor import SAM2VideoPredictor

    ma = standins.write_mapanything_checkpoint(folder / "model.pth", scale=1.7)
    for name in ("dinotxt_head.pth", "dinotxt_backbone.pth", "bpe_simple_vocab_16e6.txt.gz"):
        (folder / name).write_bytes(b"stand-in")
    torch.save({"model": RAMPlus().state_dict()}, folder / "ram.pth")
    torch.save({"model": {}}, folder / "groundingdino.pth")
    (folder / "GroundingDINO_SwinT_OGC.py").write_text("batch_size = 1\n")
    torch.save({"model": SAM2VideoPredictor().state_dict()}, folder / "sam2.pt")
    why = "no stand-in of this package in the test suite"
    return {
        "mapanything": dict(hydra_config=standins.MAP_ANYTHING_CONFIG, checkpoint=ma, dinov2_repo=standins.DINOV2_CLONE,
                            device="cpu", point_stride=8,
                            config_overrides="model.encoder.uses_torch_hub=false,machine=aws"),
        "vggt": why,
        "dinotxt": dict(dinov3_repo=standins.DINOV3_CLONE, weights=folder / "dinotxt_head.pth",
                        backbone_weights=folder / "dinotxt_backbone.pth", bpe_vocab=folder / "bpe_simple_vocab_16e6.txt.gz",
                        device="cpu", verify_checksum=False),
        "openclip": why,
        "grounded-sam2": dict(ram_checkpoint=folder / "ram.pth", groundingdino_config=folder / "GroundingDINO_SwinT_OGC.py",
                              groundingdino_checkpoint=folder / "groundingdino.pth", sam2_config=SAM2_CONFIG,
                              sam2_checkpoint=folder / "sam2.pt", device="cpu"),
    }


# --- running ----------------------------------------------------------------------


def _timed(torch: Any, fn: Callable[[], Any]) -> Tuple[Any, float, Optional[float]]:
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    out = fn()
    if cuda:
        torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated() / 2**30 if cuda else None
    return out, time.perf_counter() - t0, peak


def _shape(x: Any) -> List[int]:
    return [int(s) for s in x.shape]


def exercise(role: str, model: Any, images: Any, ids: Any) -> Dict[str, Any]:
    """What the mapper asks of a model of ``role``; output shapes and finiteness."""
    from jax import numpy as jnp

    if role == "reconstructor":
        rec = model.reconstruct(images, ids)
        est = model.relative_pose(images[:1], images[1:2])
        return {"depth": _shape(rec.depth), "poses": _shape(rec.poses.wxyz_xyz_logs), "points": _shape(rec.points),
                "intrinsics": _shape(rec.intrinsics), "finite": bool(rec.is_finite()),
                "median_depth_m": float(jnp.nanmedian(rec.depth)), "pair_T_pq": _shape(est.T_pq.wxyz_xyz_logs),
                "pair_valid": bool(est.valid.all())}
    if role == "cues":
        feats = model.encode_images(images)
        text = model.encode_text(["a kitchen", "a bedroom"])
        return {"image_features": _shape(feats), "text_features": _shape(text),
                "finite": bool(jnp.isfinite(feats).all() & jnp.isfinite(text).all())}
    out = model.segment(images, ids)
    return {"masks": _shape(out.masks), "features": _shape(out.features), "instances": int(out.num_instances),
            "labels": list(out.labels)[:8]}


def bridge_check(torch: Any) -> Dict[str, Any]:
    """torch -> JAX without a copy: on CUDA when there is one, and on the CPU."""
    from models.bridge import data_pointer, torch_to_jax

    out: Dict[str, Any] = {}
    for dev in ("cuda", "cpu"):
        if dev == "cuda" and not torch.cuda.is_available():
            out[dev] = {"zero_copy": None, "reason": "no CUDA device"}
            continue
        t = torch.arange(1 << 20, dtype=torch.float32, device=dev)
        a, info = torch_to_jax(t, return_info=True)
        out[dev] = {"zero_copy": (not info.copied) and data_pointer(a) == t.data_ptr(), "reason": info.reason}
    return out


def short_run(options: Dict[str, Dict[str, Any]], loaded: Dict[str, str], frames: onp.ndarray, folder: Path) -> Dict[str, Any]:
    """``lexisg run`` on ``frames`` with the first loaded model of each role."""
    import cv2

    from lexisg_jax import cli

    pick = {}
    for name, role in ORDER:
        if loaded.get(name) == "ok" and role not in pick:
            pick[role] = name
    if "reconstructor" not in pick:
        return {"status": "skipped", "reason": "no reconstructor loaded"}
    images = folder / "frames"
    images.mkdir(exist_ok=True)
    for i, img in enumerate(frames):
        cv2.imwrite(str(images / f"{i:05d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    batch = max(8, len(frames) // 2)
    argv = ["run", str(images), "--out", str(folder / "run"), "--no-progress", "--batch-size", str(batch),
            "--min-room-length", str(batch // 2), "--persistence", "2"]
    if "cues" not in pick:
        argv += ["--mode", "sliding_window", "--window", str(batch)]
    for role, name in pick.items():
        argv += [f"--{role}", name]
        for key, value in options[name].items():
            argv += [f"--{role}-opt", f"{key}={value}"]
    t0 = time.perf_counter()
    rc = cli.main(argv)
    out = {"status": "ok" if rc in (0, 3) else "failed", "exit_code": rc, "seconds": time.perf_counter() - t0,
           "front_ends": pick}
    if (folder / "run").is_dir():
        out["outputs"] = sorted(p.name for p in (folder / "run").iterdir())
    return out


def run(args: argparse.Namespace) -> int:
    report: Dict[str, Any] = {"mode": "standins" if args.standins else "real", "models": {}, "order": [n for n, _ in ORDER]}
    out_path = Path(args.report)

    def finish(code: int) -> int:
        out_path.write_text(json.dumps(report, indent=2) + "\n")
        print(f"report: {out_path}")
        return code

    try:
        import torch
    except ImportError:
        report["skipped"] = "torch is not installed (pip install torch==2.13.0)"
        return finish(0)
    cuda = torch.cuda.is_available()
    report["device"] = torch.cuda.get_device_name(0) if cuda else "cpu"
    report["torch"] = torch.__version__
    wanted = set(args.models.split(",")) if args.models else {n for n, _ in ORDER}
    with contextlib.ExitStack() as stack:
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="lexisg_smoke_")))
        if args.standins:
            sys.path.insert(0, str(ROOT / "tests"))
            import upstream_standins

            stack.enter_context(upstream_standins.installed())
            options = standin_options(folder)
        elif not cuda:
            options = {n: "no CUDA device (torch.cuda.is_available() is False); --standins runs the CPU stand-ins"
                       for n, _ in ORDER}
        else:
            options = real_options(args, "cuda")
        import jax
        from jax import numpy as jnp

        jax.config.update("jax_enable_x64", True)
        frames = load_images(args.images, args.frames, (120, 160) if args.standins else (480, 640))
        images = jnp.asarray(frames)
        ids = jnp.arange(images.shape[0])
        from models.adapters import load_front_end

        failures = 0
        start = time.perf_counter()
        for name, role in ORDER:
            entry = report["models"].setdefault(name, {"role": role})
            opts = options[name]
            if name not in wanted:
                entry.update(status="skipped", reason="not in --models")
                continue
            if time.perf_counter() - start > args.budget_s:
                entry.update(status="skipped", reason=f"time budget of {args.budget_s:.0f} s spent")
                continue
            if isinstance(opts, str):
                entry.update(status="skipped", reason=opts)
                print(f"{name}: skipped: {opts}")
                continue
            try:
                model, entry["load_s"], entry["load_peak_gpu_gib"] = _timed(torch, lambda: load_front_end(name, **opts))
                entry["outputs"], entry["run_s"], entry["peak_gpu_gib"] = _timed(
                    torch, lambda: exercise(role, model, images, ids))
                entry["status"] = "ok"
                print(f"{name}: ok, {entry['outputs']}, load {entry['load_s']:.1f} s, run {entry['run_s']:.1f} s")
            except Exception as exc:  # noqa: BLE001 - the report names every failure
                failures += 1
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                entry.update(status="failed", error=f"{type(exc).__name__}: {first}")
                print(f"{name}: FAILED {entry['error']}")
            model = None  # the next model loads with this one's memory free (one process, in turn)
            if cuda:
                torch.cuda.empty_cache()
        report["bridge"] = bridge_check(torch)
        loaded = {n: e.get("status") for n, e in report["models"].items()}
        if args.no_run or time.perf_counter() - start > args.budget_s:
            report["run"] = {"status": "skipped", "reason": "--no-run" if args.no_run else "time budget spent"}
        else:
            try:
                run_frames = load_images(args.images, args.run_frames, frames.shape[1:3])
                report["run"] = short_run(options, loaded, run_frames, folder)
            except Exception as exc:  # noqa: BLE001
                report["run"] = {"status": "failed", "error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
            failures += report["run"]["status"] == "failed"
            print(f"lexisg run: {report['run']}")
    return finish(1 if failures else 0)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--standins", action="store_true", help="CPU run with the test suite's upstream stand-ins")
    p.add_argument("--report", default="smoke_report.json", help="JSON report path")
    p.add_argument("--weights", default=os.environ.get("LEXISG_WEIGHTS", "~/.cache/lexisg/weights"))
    p.add_argument("--models", default=None, help=f"comma-separated subset of {','.join(n for n, _ in ORDER)}")
    p.add_argument("--images", default=None, help="folder of .jpg/.png (default: synthetic)")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--run-frames", type=int, default=16, help="frames of the short lexisg run")
    p.add_argument("--budget-s", type=float, default=360.0,
                   help="skip the models (and the run) still to come after this many seconds (default 360)")
    p.add_argument("--no-run", action="store_true", help="skip the short lexisg run")
    p.add_argument("--mapanything-repo", default=None)
    p.add_argument("--mapanything-weights", default="mapanything", choices=["mapanything", "mapanything-apache"])
    p.add_argument("--dinov2-repo", default=None)
    p.add_argument("--dinov3-repo", default=None)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
