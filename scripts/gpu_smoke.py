#!/usr/bin/env python
"""Smoke-run the real front-end models on a CUDA machine with local weights.

Each model runs once on a few images (``--images`` folder, or a synthetic textured
sequence) and prints one line: output shapes, finiteness, time and peak GPU memory.
Where there is no CUDA device, or a model's weights are not at the expected path,
that is said in one line starting ``skipped:`` and the script exits 0; a model that
was run and failed makes it exit 1.

Weights layout under ``--weights`` (default ``$LEXISG_WEIGHTS`` or
``~/.cache/lexisg/weights``), file names as in ``models/weights_manifest.json``::

    mapanything/model.safetensors, mapanything/config.json
    vggt/model.pt
    dinotxt/<head .pth>, dinotxt/<backbone .pth>, dinotxt/bpe_simple_vocab_16e6.txt.gz
    openclip/open_clip_pytorch_model.bin
    ram/ram_plus_swin_large_14m.pth
    groundingdino/groundingdino_swint_ogc.pth, groundingdino/GroundingDINO_SwinT_OGC.py
    sam2/sam2.1_hiera_large.pt

Code checkouts the models need: ``--mapanything-repo`` (for ``configs/train.yaml``),
``--dinov2-repo`` and ``--dinov3-repo``.

Example::

    python scripts/gpu_smoke.py --weights /data/weights --mapanything-repo ~/map-anything \\
        --dinov2-repo ~/dinov2 --models mapanything,vggt
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, List, Optional, Tuple

import numpy as onp

ALL = ("mapanything", "vggt", "dinotxt", "openclip", "segmenter", "bridge")


def synthetic_images(n: int = 4, h: int = 480, w: int = 640) -> onp.ndarray:
    """A textured scene seen from a camera sliding sideways (uint8, (n, h, w, 3))."""
    rng = onp.random.default_rng(0)
    texture = rng.uniform(0, 255, (h // 8, (w + 16 * n) // 8, 3))
    texture = onp.kron(texture, onp.ones((8, 8, 1)))
    return onp.stack([texture[:h, 16 * i : 16 * i + w] for i in range(n)]).astype(onp.uint8)


def load_images(folder: Optional[str], n: int) -> onp.ndarray:
    if folder is None:
        return synthetic_images(n)
    import cv2

    paths = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[:n]
    if not paths:
        raise SystemExit(f"--images: no .jpg/.png in {folder}")
    imgs = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    h, w = imgs[0].shape[:2]
    return onp.stack([cv2.resize(i, (w, h)) for i in imgs])


def _timed(torch: Any, fn: Callable[[], Any]) -> Tuple[Any, float, float]:
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    out = fn()
    torch.cuda.synchronize()
    return out, time.perf_counter() - t0, torch.cuda.max_memory_allocated() / 2**30


def _need(paths: List[Path]) -> Optional[str]:
    for p in paths:
        if not p.exists():
            return f"no weights at {p}"
    return None


def run(args: argparse.Namespace) -> int:
    try:
        import torch
    except ImportError:
        print("skipped: torch is not installed (pip install torch==2.13.0)")
        return 0
    if not torch.cuda.is_available():
        print("skipped: no CUDA device (torch.cuda.is_available() is False)")
        return 0
    import jax
    from jax import numpy as jnp

    jax.config.update("jax_enable_x64", True)
    wdir = Path(args.weights).expanduser()
    images = jnp.asarray(load_images(args.images, args.frames))
    ids = jnp.arange(images.shape[0])
    dev = "cuda"
    failures = 0
    wanted = args.models.split(",") if args.models else list(ALL)

    def report(name: str, fn: Callable[[], str]) -> None:
        nonlocal failures
        try:
            print(f"{name}: {fn()}")
        except Exception as exc:  # noqa: BLE001 - a smoke test reports every failure
            failures += 1
            print(f"{name}: FAILED {type(exc).__name__}: {exc}")

    for name in wanted:
        if name == "bridge":
            from models.bridge import data_pointer, torch_to_jax

            def bridge() -> str:
                t = torch.arange(1 << 20, dtype=torch.float32, device=dev)
                a, info = torch_to_jax(t, return_info=True)
                shared = (not info.copied) and data_pointer(a) == t.data_ptr()
                return f"ok, CUDA tensor -> JAX {'zero-copy' if shared else 'copied: ' + str(info.reason)}"

            report(name, bridge)
        elif name == "mapanything":
            ckpt = wdir / "mapanything" / "model.safetensors"
            cfg = Path(args.mapanything_repo or "") / "configs" / "train.yaml"
            why = _need([ckpt]) or (None if args.mapanything_repo and cfg.exists() else f"no Hydra config at {cfg} (--mapanything-repo)")
            if why:
                print(f"skipped: {name}: {why}")
                continue
            from models.adapters.mapanything import MapAnythingReconstructor

            def ma() -> str:
                model = MapAnythingReconstructor.from_local(
                    cfg, ckpt, weights=args.mapanything_weights, dinov2_repo=args.dinov2_repo, device=dev
                )
                rec, t, mem = _timed(torch, lambda: model.reconstruct(images, ids))
                est = model.relative_pose(images[:1], images[1:2])
                return (
                    f"ok, depth {tuple(rec.depth.shape)}, finite {rec.is_finite()}, "
                    f"{rec.points.shape[0]} points, median depth {float(jnp.nanmedian(rec.depth)):.2f} m, "
                    f"pair |t| {float(jnp.linalg.norm(est.T_pq.translation()[0])):.3f} m, {t:.2f} s, peak {mem:.1f} GiB"
                )

            report(name, ma)
        elif name == "vggt":
            ckpt = wdir / "vggt" / "model.pt"
            if why := _need([ckpt]):
                print(f"skipped: {name}: {why}")
                continue
            from models.adapters.vggt import VGGTReconstructor

            def vg() -> str:
                model = VGGTReconstructor.from_local(ckpt, device=dev)
                rec, t, mem = _timed(torch, lambda: model.reconstruct(images, ids))
                return f"ok, depth {tuple(rec.depth.shape)}, finite {rec.is_finite()}, {t:.2f} s, peak {mem:.1f} GiB"

            report(name, vg)
        elif name == "dinotxt":
            from models.weights import entry

            d = wdir / "dinotxt"
            head, bb = d / entry("dinotxt-vitl16").file, d / entry("dinov3-vitl16-backbone").file
            bpe = d / "bpe_simple_vocab_16e6.txt.gz"
            why = _need([head, bb, bpe]) or (None if args.dinov3_repo else "no dinov3 code (--dinov3-repo)")
            if why:
                print(f"skipped: {name}: {why}")
                continue
            from models.adapters.dinotxt import DinoTxtEncoder

            def dt() -> str:
                enc = DinoTxtEncoder.from_local(args.dinov3_repo, head, bb, bpe, device=dev)
                feats, t, mem = _timed(torch, lambda: enc.encode_images(images))
                text = enc.encode_text(["a kitchen", "a bedroom"])
                return f"ok, image {tuple(feats.shape)}, text {tuple(text.shape)}, {t:.2f} s, peak {mem:.1f} GiB"

            report(name, dt)
        elif name == "openclip":
            ckpt = wdir / "openclip" / "open_clip_pytorch_model.bin"
            if why := _need([ckpt]):
                print(f"skipped: {name}: {why}")
                continue
            from models.adapters.openclip import OpenClipEncoder

            def oc() -> str:
                enc = OpenClipEncoder.from_local(ckpt, device=dev)
                feats, t, mem = _timed(torch, lambda: enc.encode_images(images))
                text = enc.encode_text(["a chair"])
                return f"ok, image {tuple(feats.shape)}, text {tuple(text.shape)}, {t:.2f} s, peak {mem:.1f} GiB"

            report(name, oc)
        elif name == "segmenter":
            ram = wdir / "ram" / "ram_plus_swin_large_14m.pth"
            gd = wdir / "groundingdino" / "groundingdino_swint_ogc.pth"
            gd_cfg = wdir / "groundingdino" / "GroundingDINO_SwinT_OGC.py"
            sam = wdir / "sam2" / "sam2.1_hiera_large.pt"
            if why := _need([ram, gd, gd_cfg, sam]):
                print(f"skipped: {name}: {why}")
                continue
            from models.adapters.segmenter import GroundedSam2Segmenter

            def sg() -> str:
                seg = GroundedSam2Segmenter.from_local(
                    ram_checkpoint=ram, groundingdino_config=gd_cfg, groundingdino_checkpoint=gd,
                    sam2_config="configs/sam2.1/sam2.1_hiera_l.yaml", sam2_checkpoint=sam, device=dev,
                )
                out, t, mem = _timed(torch, lambda: seg.segment(images, ids))
                return f"ok, {out.num_instances} instances {list(out.labels)[:5]}, {t:.2f} s, peak {mem:.1f} GiB"

            report(name, sg)
        else:
            print(f"unknown model {name!r}; choose from {', '.join(ALL)}")
            return 2
    return 1 if failures else 0


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=os.environ.get("LEXISG_WEIGHTS", "~/.cache/lexisg/weights"))
    p.add_argument("--models", default=None, help=f"comma-separated subset of {','.join(ALL)}")
    p.add_argument("--images", default=None, help="folder of .jpg/.png (default: synthetic)")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--mapanything-repo", default=None)
    p.add_argument("--mapanything-weights", default="mapanything", choices=["mapanything", "mapanything-apache"])
    p.add_argument("--dinov2-repo", default=None)
    p.add_argument("--dinov3-repo", default=None)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
