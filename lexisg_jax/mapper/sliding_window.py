"""The sliding-window baseline (paper Tables VI/VII): fixed windows chained by Sim(3).

The same streaming machinery with the room cut replaced by a fixed rule: a window
closes every time it holds ``window_size`` frames (the ``overlap`` frames it
inherited included), so consecutive windows share ``overlap`` frames; each window is
reconstructed once and chained to the previous one by the transition-edge estimate
over the shared frames (Sim(3), scale from the shared frames' depth). No loop
closure. This is how feed-forward SLAM systems such as VGGT-SLAM use a batch model.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

from ..optim import OptimizerConfig
from .batch import map_sequence
from .config import MapperConfig
from .state import MapResult

__all__ = ["sliding_window_config", "map_sliding_window"]


def sliding_window_config(config: MapperConfig = MapperConfig(), window_size: Optional[int] = None) -> MapperConfig:
    """``config`` switched to the sliding-window baseline (loop closure off)."""
    return dataclasses.replace(
        config, mode="sliding_window", loop_closure=False,
        window_size=config.window_size if window_size is None else int(window_size),
    )


def map_sliding_window(frames: Any, reconstructor: Any, cue_encoder: Any = None, segmenter: Any = None,
                       config: MapperConfig = MapperConfig(), window_size: Optional[int] = None,
                       optimizer: Optional[OptimizerConfig] = None, **kwargs: Any) -> MapResult:
    """:func:`~lexisg_jax.mapper.batch.map_sequence` with :func:`sliding_window_config`."""
    return map_sequence(frames, reconstructor, cue_encoder, segmenter,
                        sliding_window_config(config, window_size), optimizer, **kwargs)
