"""The LEXI-SG mapper: the map's state as a pytree and its pure transitions
(:mod:`~lexisg_jax.mapper.transitions`), the streaming driver that holds them
(:class:`StreamingMapper`, the one place with state), its batch entry point, the
sliding-window baseline, objects and evaluation."""

from .batch import map_sequence
from .config import MapperConfig
from .evaluation import MapScores, score_map
from .sliding_window import map_sliding_window, sliding_window_config
from .state import MapResult
from .streaming import StreamingMapper

__all__ = ["MapResult", "MapScores", "MapperConfig", "StreamingMapper", "map_sequence",
           "map_sliding_window", "score_map", "sliding_window_config"]
