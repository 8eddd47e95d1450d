"""Adapters from upstream torch models to the protocols of :mod:`lexisg_jax.protocols`.

Each submodule imports torch and its upstream package lazily (inside functions), so
importing ``models.adapters`` needs neither.

- :mod:`models.adapters.mapanything` -- MapAnything ``Reconstructor``.
- :mod:`models.adapters.vggt` -- VGGT ``Reconstructor``.
- :mod:`models.adapters.dinotxt` -- dino.txt ``CueEncoder``.
- :mod:`models.adapters.openclip` -- OpenCLIP ``CueEncoder`` (and object features).
- :mod:`models.adapters.segmenter` -- RAM++ -> GroundingDINO -> SAM2 ``ObjectSegmenter``.

:data:`FRONT_ENDS` names them for a command line (``lexisg run --reconstructor
mapanything ...``); :func:`load_front_end` builds one from local files.
"""

from __future__ import annotations

import importlib
from typing import Any, Dict, Tuple

from models.errors import ModelSetupError

__all__ = ["FRONT_ENDS", "load_front_end"]

#: name -> (protocol role, "module:Class"); the class's ``from_local`` builds it.
FRONT_ENDS: Dict[str, Tuple[str, str]] = {
    "mapanything": ("Reconstructor", "models.adapters.mapanything:MapAnythingReconstructor"),
    "vggt": ("Reconstructor", "models.adapters.vggt:VGGTReconstructor"),
    "dinotxt": ("CueEncoder", "models.adapters.dinotxt:DinoTxtEncoder"),
    "openclip": ("CueEncoder", "models.adapters.openclip:OpenClipEncoder"),
    "grounded-sam2": ("ObjectSegmenter", "models.adapters.segmenter:GroundedSam2Segmenter"),
}


def load_front_end(name: str, *args: Any, **kwargs: Any) -> Any:
    """``FRONT_ENDS[name]``'s class ``.from_local(*args, **kwargs)``."""
    if name not in FRONT_ENDS:
        raise ModelSetupError(f"front end: unknown name {name!r}; choose from {', '.join(FRONT_ENDS)}")
    module, cls = FRONT_ENDS[name][1].split(":")
    return getattr(importlib.import_module(module), cls).from_local(*args, **kwargs)
