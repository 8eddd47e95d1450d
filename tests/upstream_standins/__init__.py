"""Stand-ins for the upstream model packages, faithful where the adapters depend on them.

``site/`` holds importable stand-ins named as upstream (``mapanything``, ``sam2``,
``groundingdino``, ``ram``) with upstream's function signatures, output keys, shapes
and tuples, and its global state: both the MapAnything and the SAM2 stand-ins use
the real Hydra (``hydra-core``) exactly as upstream does, so the global Hydra instance
behaves as in a real process. ``map_anything_clone/``, ``dinov2_clone/`` and ``dinov3_clone/`` stand in
for the source checkouts a user passes (a Hydra config tree, a ``hubconf.py``).

:func:`installed` puts ``site/`` first on ``sys.path`` for the duration of a block
and removes the stand-ins from ``sys.modules`` afterwards.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Iterator

HERE = Path(__file__).resolve().parent
SITE = HERE / "site"
MAP_ANYTHING_CLONE = HERE / "map_anything_clone"
MAP_ANYTHING_CONFIG = MAP_ANYTHING_CLONE / "configs" / "train.yaml"
DINOV3_CLONE = HERE / "dinov3_clone"
DINOV2_CLONE = HERE / "dinov2_clone"
PACKAGES = ("mapanything", "sam2", "groundingdino", "ram")


def _drop_modules() -> dict:
    gone = {}
    for name in list(sys.modules):
        if name.split(".")[0] in PACKAGES or name == "hubconf":
            gone[name] = sys.modules.pop(name)
    return gone


def clear_hydra() -> None:
    """Forget any global Hydra initialisation (a fresh process's state)."""
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()


@contextlib.contextmanager
def installed() -> Iterator[Path]:
    """Import the upstream names from ``site/`` inside the block, as in a fresh process."""
    saved = _drop_modules()
    clear_hydra()
    sys.path.insert(0, str(SITE))
    try:
        yield SITE
    finally:
        sys.path.remove(str(SITE))
        _drop_modules()
        sys.modules.update(saved)
        clear_hydra()


@contextlib.contextmanager
def local_dinov2_hub() -> Iterator[None]:
    """``torch.hub.load("facebookresearch/dinov2", name, ...)`` from ``dinov2_clone/``
    (``pretrained=False``), as a user with a local checkout would arrange it."""
    import torch

    original = torch.hub.load

    def load(repo, name, *args, **kwargs):
        return original(str(DINOV2_CLONE), name, source="local", pretrained=False)

    torch.hub.load = load
    try:
        yield
    finally:
        torch.hub.load = original


def mapanything_model(scenes=None, scale: float = 1.7, dtype=None):
    """A stand-in ``MapAnything`` (needs :func:`installed`) reporting ``scenes`` at ``scale``."""
    import torch
    from mapanything.models import MapAnything

    with local_dinov2_hub():
        model = MapAnything(name="mapanything", encoder_config={"uses_torch_hub": False})
    with torch.no_grad():
        model.scale_head.weight.fill_(scale)
    model.scenes = scenes
    model.out_dtype = dtype or torch.float64
    return model


def write_mapanything_checkpoint(path: Path, scale: float = 1.7, extra_key: bool = False) -> Path:
    """A ``.pth`` checkpoint of the stand-in network (``{"model": state_dict}``)."""
    import torch

    state = mapanything_model(scale=scale).state_dict()
    if extra_key:
        state["encoder.proj.renamed_weight"] = state.pop("encoder.proj.weight")
    torch.save({"model": state}, path)
    return path
