"""Whole-sequence entry point: map every frame of a source in one call."""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import numpy as onp

from ..optim import OptimizerConfig
from .config import MapperConfig
from .state import MapResult
from .streaming import StreamingMapper

__all__ = ["map_sequence"]


def map_sequence(
    frames: Any,
    reconstructor: Any,
    cue_encoder: Any = None,
    segmenter: Any = None,
    config: MapperConfig = MapperConfig(),
    optimizer: Optional[OptimizerConfig] = None,
    frame_ids: Optional[Sequence[int]] = None,
    timestamps: Optional[Sequence[float]] = None,
    chunk: int = 16,
    progress: bool | Callable[..., Any] = False,
) -> MapResult:
    """Run the streaming mapper over ``frames`` and return the finished map.

    ``frames`` is an ``(N, H, W, 3)`` array, or anything with ``num_frames`` and
    ``rgb(i)`` (a dataset / image folder / synthetic sequence), or an iterable of
    images (a video). The cue encoder is called on chunks of ``chunk`` images.
    ``progress``: True for a tqdm bar (or a tqdm-like callable).
    """
    mapper = StreamingMapper(reconstructor, cue_encoder, segmenter, config, optimizer)
    if hasattr(frames, "rgb") and hasattr(frames, "num_frames"):
        n = int(frames.num_frames)
        images = (frames.rgb(i) for i in range(n))
    elif hasattr(frames, "shape"):
        n = int(frames.shape[0])
        images = iter(frames)
    else:
        n = len(frames) if hasattr(frames, "__len__") else None
        images = iter(frames)
    if timestamps is None and hasattr(frames, "timestamps"):
        timestamps = onp.asarray(frames.timestamps)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        make = tqdm if progress is True else progress
        bar = make(total=n, desc="mapping", unit="frame")
    k = 0
    block = []
    def flush() -> None:
        nonlocal k
        if not block:
            return
        ids = None if frame_ids is None else list(frame_ids[k : k + len(block)])
        ts = None if timestamps is None else list(timestamps[k : k + len(block)])
        mapper.add_frames(onp.stack(block), ids, ts, chunk=chunk)
        k += len(block)
        if bar is not None:
            bar.update(len(block))
            bar.set_postfix(rooms=mapper.live_room_count())
        block.clear()

    for img in images:
        block.append(onp.asarray(img))
        if len(block) == chunk:
            flush()
    flush()
    if bar is not None:  # the bar stays up (and says so) through the last room, the final solve and fusion
        bar.set_postfix_str("closing the last room, final optimisation, object fusion")
    result = mapper.finish()
    if bar is not None:
        bar.set_postfix(rooms=sum(r.live for r in result.rooms))
        bar.close()
    return result
