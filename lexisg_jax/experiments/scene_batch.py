"""The stacked scenes of an experiment: one pytree with every scene on the leading axis."""

from __future__ import annotations

import jax
import jax_dataclasses as jdc

from ..graph import RoomPoseGraph

__all__ = ["OUTLIER_SIGMA", "SceneBatch"]

#: standard deviation of the outlier pair estimates (translation, rotation, log-scale)
OUTLIER_SIGMA = (1.0, 0.5, 0.3)


@jdc.pytree_dataclass
class SceneBatch:
    """``S`` scenes stacked on the leading axis (every array), padded to one bucket."""

    graph: RoomPoseGraph
    """The stacked graphs as generated or read (initial poses, edges, masks)."""
    ground_truth: jax.Array
    """``(S, N, 8)`` true world-from-room parameters (identity where unknown)."""
    has_ground_truth: jax.Array
    """``(S,)`` bool."""
    relative: jax.Array
    """``(S, E, 8)`` true relative poses (simulated), else the measurements."""
    unit_noise: jax.Array
    """``(S, E, 7)`` standard-normal noise of each measurement (zero for file scenes)."""
    sigma: jax.Array
    """``(S, 3)`` nominal noise standard deviations (translation, rotation, log-scale):
    the square-root information is built from them."""
    noise_factor: jax.Array
    """``(S, E)`` the true noise of each edge is ``noise_factor`` times the nominal."""
    pair_noise: jax.Array
    """``(S, E, P, 7)`` standard-normal noise of the per-frame pair estimates."""
    pair_outlier: jax.Array
    """``(S, E, P)`` bool, which pair estimates are outliers."""
    cue_scores: jax.Array
    """``(S, T)`` simulated transition score per frame (0 after the walk's end)."""
    num_frames: jax.Array
    """``(S,)`` int32, frames of the walk."""
    boundaries: jax.Array
    """``(S, N)`` int32, the first frame of room ``k + 1`` (``-1`` past the last room)."""
    num_rooms: jax.Array
    """``(S,)`` int32."""
    seeds: jax.Array
    """``(S,)`` int64 seed of each scene (``-1`` for file scenes)."""
    simulated: jdc.Static[bool] = True
    """Whether the measurements can be re-drawn (noise sweeps, fusion, cue replay)."""

    @property
    def num_scenes(self) -> int:
        return int(self.num_rooms.shape[0])
