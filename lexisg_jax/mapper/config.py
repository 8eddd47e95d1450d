"""Settings of the LEXI-SG mapper (paper Fig. 2) and its baselines."""

from __future__ import annotations

import dataclasses
from typing import Tuple

from ..rooms.cues import DEFAULT_INTERIOR_PROMPTS, DEFAULT_TEMPERATURE, DEFAULT_TRANSITION_PROMPTS
from ..errors import field_error
from ..rooms.batches import DEFAULT_MAX_BATCH, DEFAULT_OVERLAP
from .objects import ObjectConfig

__all__ = ["MapperConfig", "MODES"]

MODES = ("rooms", "sliding_window")
"""``"rooms"``: LEXI-SG (cue hysteresis cuts rooms). ``"sliding_window"``: the
baseline of Table VI: fixed windows of ``window_size`` frames overlapping by
``overlap`` frames, chained with Sim(3) exactly like rooms (no loop closure)."""


@dataclasses.dataclass(frozen=True)
class MapperConfig:
    """Every knob of the mapper; defaults follow the paper where it gives one.

    Room cutting (III.C)
        ``transition_prompts`` / ``interior_prompts`` / ``temperature`` feed
        :func:`lexisg_jax.rooms.cues.cue_scores`; ``threshold``, ``release``,
        ``persistence``, ``decay`` and ``min_room_length`` feed
        :func:`lexisg_jax.rooms.hysteresis.hysteresis_params` (the entry trigger: a
        sustained cue ends the room). ``exit_trigger`` (our addition, not in the
        paper) also ends a segment once the cue has been absent for
        ``exit_persistence`` frames after an entry trigger, so a corridor, itself a
        transition cue, becomes its own room instead of being merged into the next.
    Batches
        ``max_batch`` (paper: 60) frames per reconstruction, ``overlap`` frames
        carried into the next room, ``buffer_factor``: the open room keeps at most
        ``buffer_factor * max_batch`` images in memory (older middle frames are
        thinned by half when that is exceeded, so memory stays bounded on any
        stream). ``max_room_frames`` (0: off, the paper's rule): in rooms mode a
        segment that reaches this many frames is closed there (a *length cut*; the
        hysteresis' room length restarts), so its batch holds consecutive frames
        instead of a subsample; for front ends whose reconstruction needs small
        baselines between batch frames (classical SfM).
    Transition edges (III.D)
        ``pair_frames``: the last ``pair_frames`` batch frames of room ``i`` are
        paired with the first ``pair_frames`` of room ``j``.
    Loop closure (III.E)
        ``loop_closure`` on/off, ``tau_s`` (cosine similarity of an image pair),
        ``tau_r`` (pairs above ``tau_s`` needed), ``loop_exclude_recent`` (the last
        rooms, which share a boundary with the new one, are never candidates).
        Verification (:mod:`lexisg_jax.rooms.merge_check`): the merged
        reconstruction must agree with each room (``merge_max_rotation`` degrees
        between relative rotations, ``merge_max_scale_spread`` of the distance
        ratios) and the new room's points must overlap the old room's frames
        (``merge_min_overlap``).
    Objects (III.F)
        ``objects`` (an :class:`ObjectConfig`) and ``lift_objects`` on/off.
    Optimisation (III.G)
        ``optimize_every_room`` (after each finalised room) and always at the end.
    Failures
        ``min_registered_frames``: frames the reconstruction leaves unregistered
        (non-finite pose; a front-end marks them so, with zero depth and confidence)
        are dropped from the room; the room fails only when fewer than this many
        frames are registered. When a room fails, its neighbours are bridged
        (:mod:`lexisg_jax.mapper.bridge`): by pairs across the gap, the unit ratio
        left unobserved; else by a motion prior whose sigmas come from the camera's
        motion per frame times the frames the failed room spans. ``gap_sigma``: the
        prior's translation and rotation sigma when no room shows any motion, and the
        standard deviation (metres, radians, log-scale alike) of the weak identity edge
        that keeps the graph connected when two adjacent rooms have no valid pair.
        ``weak_edge_prior`` (off: that identity edge): two consecutive rooms without a
        valid pair are linked by a motion prior instead (the next room's first camera
        where the last one of the previous room was, in the unit ratio of their shared
        frames when known; :func:`lexisg_jax.mapper.bridge.weak_motion_prior`). When the
        front end is a :class:`~lexisg_jax.protocols.TurnEstimator`, that prior's rotation
        is measured: the turns of the consecutive batch frames between the two
        registered cameras (the unregistered ones included), chained, with sigma
        ``turn_sigma`` (radians) over each turn's weight, added in quadrature.
        ``boundary_window`` (off by default): before falling back to that prior, the
        front end reconstructs the boundary window (the two rooms' boundary frames and
        the unregistered frames between them) and, where it registers frames of both
        rooms, the edge is fused from the pairs its poses give
        (:meth:`lexisg_jax.mapper.edge_estimation.EdgeEstimator.window_pairs`); it is
        refused where it turns the next room's first camera more than
        ``boundary_window_turn_tolerance`` (radians) away from the chained turns.
    Graph
        ``node_capacity`` room slots (edges: twice that) allocated up front, so the
        optimiser compiles once for maps up to that size (it grows by doubling).
        A graph without a cycle (a chain of rooms, always the case for the sliding
        window) is solved exactly by composing its edges from the anchor; LM runs
        only once loop closures have made cycles.
    Open plan
        ``open_plan_split`` (off by default): after reconstruction, a room whose floor
        footprint is longer than one functional room is split in two areas
        (:func:`lexisg_jax.rooms.open_plan.split_open_plan`; ``RoomRecord.areas``). On
        simulated apartments it raises room precision and lowers recall slightly, also
        on worlds without open plan (``benchmarks/results/open_plan.md``).
    Maps
        ``room_voxel`` (room clouds are voxel-downsampled at this size, room
        units) and ``max_room_points`` (a stride cap before downsampling).
    """

    mode: str = "rooms"
    max_batch: int = DEFAULT_MAX_BATCH
    overlap: int = DEFAULT_OVERLAP
    window_size: int = 30
    buffer_factor: int = 4
    max_room_frames: int = 0
    transition_prompts: Tuple[str, ...] = DEFAULT_TRANSITION_PROMPTS
    interior_prompts: Tuple[str, ...] = DEFAULT_INTERIOR_PROMPTS
    temperature: float = DEFAULT_TEMPERATURE
    threshold: float = 0.5
    release: float | None = None
    persistence: int = 8
    decay: float = 1.0
    min_room_length: int = 25
    exit_trigger: bool = True
    exit_persistence: int = 5
    pair_frames: int = 3
    loop_closure: bool = True
    tau_s: float = 0.9
    tau_r: int = 10
    loop_exclude_recent: int = 1
    merge_max_rotation: float = 10.0
    merge_max_scale_spread: float = 0.15
    merge_min_overlap: float = 0.25
    lift_objects: bool = True
    objects: ObjectConfig = ObjectConfig()
    optimize_every_room: bool = True
    min_registered_frames: int = 3
    gap_sigma: float = 10.0
    weak_edge_prior: bool = False
    turn_sigma: float = 0.035
    boundary_window: bool = False
    boundary_window_turn_tolerance: float = 0.26
    room_voxel: float = 0.05
    max_room_points: int = 200_000
    node_capacity: int = 64
    open_plan_split: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise field_error("mode", None, f"{self.mode!r}, expected one of {MODES}")
        if int(self.max_batch) < 2:
            raise field_error("max_batch", None, f"{self.max_batch} must be >= 2")
        if int(self.overlap) < 0:
            raise field_error("overlap", None, f"{self.overlap} is negative")
        if int(self.max_batch) < 2 * max(int(self.overlap), 1):
            raise field_error(
                "max_batch", None, f"{self.max_batch} cannot hold {self.overlap} overlap frames at both ends"
            )
        if self.mode == "sliding_window" and not int(self.overlap) < int(self.window_size) <= int(self.max_batch):
            raise field_error(
                "window_size",
                None,
                f"{self.window_size} must be above overlap ({self.overlap}) and at most max_batch ({self.max_batch})",
            )
        if int(self.max_room_frames) != 0 and int(self.max_room_frames) <= 2 * max(int(self.overlap), 1):
            raise field_error("max_room_frames", None,
                              f"{self.max_room_frames} must be 0 (off) or above twice the overlap ({self.overlap})")
        if int(self.buffer_factor) < 2:
            raise field_error("buffer_factor", None, f"{self.buffer_factor} must be >= 2")
        if int(self.pair_frames) < 1:
            raise field_error("pair_frames", None, f"{self.pair_frames} must be >= 1")
        if not -1.0 <= self.tau_s <= 1.0:
            raise field_error("tau_s", None, f"{self.tau_s} not in [-1, 1]")
        if not (self.merge_max_rotation > 0 and self.merge_max_scale_spread > 0 and 0 <= self.merge_min_overlap <= 1):
            raise field_error("merge_max_rotation", None, "merge thresholds: rotation and spread > 0, overlap in [0, 1]")
        if int(self.tau_r) < 1:
            raise field_error("tau_r", None, f"{self.tau_r} must be >= 1")
        for name in ("gap_sigma", "room_voxel", "temperature", "turn_sigma", "boundary_window_turn_tolerance"):
            if not getattr(self, name) > 0:
                raise field_error(name, None, f"{getattr(self, name)} must be positive")
        if int(self.exit_persistence) < 1:
            raise field_error("exit_persistence", None, f"{self.exit_persistence} must be >= 1")
        if int(self.min_registered_frames) < 1:
            raise field_error("min_registered_frames", None, f"{self.min_registered_frames} must be >= 1")
        if int(self.min_room_length) < 1:
            raise field_error("min_room_length", None, "must be >= 1")
