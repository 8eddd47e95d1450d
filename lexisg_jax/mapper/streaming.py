"""The streaming LEXI-SG mapper (paper Fig. 2): a thin driver over the map's pure transitions.

The map is one pytree, :class:`~lexisg_jax.mapper.transitions.MapState` (the
:class:`~lexisg_jax.scene_graph.SceneGraph`, the hysteresis state, the loop-closure
database, counters); every event below is one transition ``state = step(state, event)``
of :mod:`lexisg_jax.mapper.transitions`. The driver holds the state, the host-side frame
store beside it (:mod:`lexisg_jax.mapper.store`) and the front end, whose calls (the
reconstruction, pair poses, masks) are the impure steps at the boundary.

Per frame (:meth:`StreamingMapper.add_frame`): the cue encoder embeds the image, the
frame is scored against the transition / interior prompts
(:func:`lexisg_jax.rooms.cues.cue_scores`) and the hysteresis detector advances by one step
(:func:`lexisg_jax.rooms.hysteresis.hysteresis_step`, the streaming form of the scan; one
jitted call does both: :func:`~lexisg_jax.mapper.transitions.frame_cue`). On a trigger the open segment is finalised:

1. **Batch** (III.C): the segment's frames are subsampled to ``max_batch`` with
   :func:`lexisg_jax.rooms.batches.subsample_segment` (overlap frames at both ends kept);
   the last ``overlap`` frames are carried into the next segment.
2. **Reconstruct once** through the :class:`~lexisg_jax.protocols.Reconstructor`.
   An exception or a non-finite result marks the room *failed* with the reason; the
   run goes on: the next room is bridged to the last good one by an edge whose
   uncertainty is what the failure leaves known (:mod:`lexisg_jax.mapper.bridge`).
3. **Transition edge** (III.D, eq. 2) from boundary frame pairs, with the rooms' unit
   ratio from the depth of shared frames (:mod:`lexisg_jax.mapper.edge_estimation`);
   the new node's initial pose is the previous room's pose composed with the edge.
4. **Loop closure** (III.E, rooms mode): the room's image features go into the padded
   :class:`~lexisg_jax.rooms.loop_closure.RoomDatabase` and one jitted
   :func:`~lexisg_jax.rooms.loop_closure.detect_loop_closure` finds the stored room with more
   than ``tau_r`` image pairs above cosine ``tau_s`` (the room itself and the last
   ``loop_exclude_recent`` rooms excluded). :func:`lexisg_jax.rooms.loop_merge.merge_loop_closure`
   reconstructs the union of both image sets again, verifies it geometrically
   (:mod:`lexisg_jax.rooms.merge_check`) and re-estimates every edge of either room against
   it from the edges' stored pairs; only if all that holds are both nodes replaced by
   the merged one and their edges by loop-closure edges. Rejections (with the reason)
   are listed in ``StreamingMapper.merge_rejections`` and ``MapResult.merge_rejections``.
5. **Objects** (III.F) for the finalised room (:mod:`lexisg_jax.mapper.objects`).
6. **Global optimisation** (III.G) of the room pose graph after each room and at the
   end (:mod:`lexisg_jax.mapper.solve`).
7. **Object fusion** at the end, after the final optimisation: same-label objects that
   overlap in 3D, seen from several rooms or visits, become one object in the room
   that contains it (:mod:`lexisg_jax.mapper.object_fusion`).

Memory: the open segment keeps at most ``buffer_factor * max_batch`` images (older
middle frames are thinned by half when that is exceeded); finalised rooms keep their
batch images and features (they are part of the map: merges need them). Everything
else per frame is a few numbers in the :class:`~lexisg_jax.mapper.records.FrameLog`.
The frame store holds numpy copies of model and kernel outputs (:func:`~lexisg_jax.mapper.store.host`), never views of
``jax.Array`` buffers, so no device buffer outlives the call that produced it, and
every array reaching a jitted function has a fixed (padded) shape, so once every path
has run (rooms, edges, merges, objects) more rooms compile nothing
(``tests/test_mapper_streaming.py``, ``benchmarks/mapper.py``).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Any, Iterator, List, Optional, Sequence, Tuple

import jax
import numpy as onp
from jax import numpy as jnp

from ..errors import LexisgError, field_error
from ..graph import EdgeKind, RoomPoseGraph
from ..optim import OptimizerConfig
from ..protocols import CueEncoder, ObjectSegmenter, Reconstructor, RoomReconstruction
from ..rooms.batches import subsample_segment
from ..rooms.cues import encode_cue_prompts
from ..rooms.edges import IDENTITY_PARAMS as _IDENTITY
from ..rooms.hysteresis import hysteresis_params, initial_hysteresis_state
from ..rooms.loop_closure import LoopClosureParams, detect_loop_closure
from ..rooms.loop_merge import MergeResult, merge_loop_closure
from ..rooms.transition_edges import EdgeFusionParams
from ..scene_graph import LabelTable
from .config import MapperConfig
from .edge_estimation import EdgeEstimator
from .object_fusion import fuse_map_objects
from .objects import RoomObjects, empty_room_objects, lift_objects
from .records import FrameLog, Timing, compose_params
from .loop_step import loop_candidate, merge_applied
from .map_state import output_scene
from .room_batch import failure_host, reconstruct_batch, room_data
from .solve import optimise_map
from .state import MapResult
from .store import EdgePairs, RoomFrames, Segment, as_uint8, host
from .transitions import (
    CueParams, MapState, edge_added, failed_room_attached, features_stored, frame_cue, initial_map_state, length_cut,
    labels_compacted,
    live_graph, room_added, room_failed, room_objects_set, segment_closed,
)

__all__ = ["StreamingMapper"]

_subsample = jax.jit(subsample_segment, static_argnames=("max_size",))


class StreamingMapper:
    """LEXI-SG, one frame at a time: the driver that holds the map's state.

    Parameters
    ----------
    reconstructor
        A :class:`~lexisg_jax.protocols.Reconstructor`.
    cue_encoder
        A :class:`~lexisg_jax.protocols.CueEncoder`; required in ``"rooms"`` mode
        (also used for loop-closure features), optional for the sliding window.
    segmenter
        An :class:`~lexisg_jax.protocols.ObjectSegmenter`, or None (no objects).
    config
        :class:`MapperConfig`.
    optimizer
        :class:`~lexisg_jax.optim.OptimizerConfig` of the global optimisation.
    """

    def __init__(
        self,
        reconstructor: Reconstructor,
        cue_encoder: Optional[CueEncoder] = None,
        segmenter: Optional[ObjectSegmenter] = None,
        config: MapperConfig = MapperConfig(),
        optimizer: Optional[OptimizerConfig] = None,
    ) -> None:
        if not isinstance(reconstructor, Reconstructor):
            raise LexisgError("reconstructor: does not implement the Reconstructor protocol "
                              "(reconstruct, relative_pose)")
        if cue_encoder is not None and not isinstance(cue_encoder, CueEncoder):
            raise LexisgError("cue_encoder: does not implement the CueEncoder protocol "
                              "(encode_images, encode_text)")
        if segmenter is not None and not isinstance(segmenter, ObjectSegmenter):
            raise LexisgError("segmenter: does not implement the ObjectSegmenter protocol (segment)")
        if config.mode == "rooms" and cue_encoder is None:
            raise LexisgError("cue_encoder: required in 'rooms' mode (transition cues)")
        self.config = config
        # Dense solves up to 512 unknowns (the mapper's 64-slot graphs): its graph
        # changes structure with every room, and a sparse plan per structure would
        # mean host planning and new compiled shapes on the stream.
        self.optimizer = optimizer or OptimizerConfig(
            robust_loss="huber", robust_scale=3.0, dense_max_dof=512
        )
        self.reconstructor = reconstructor
        self.cue_encoder = cue_encoder
        self.segmenter = segmenter
        self.timing = Timing()
        hparams = hysteresis_params(threshold=config.threshold, persistence=config.persistence,
                                    min_room_length=config.min_room_length, decay=config.decay,
                                    release=config.release)
        self._cue: Optional[CueParams] = None
        if cue_encoder is not None:
            with self._front_end():
                prompts = encode_cue_prompts(cue_encoder, config.transition_prompts, config.interior_prompts)
            self._cue = CueParams(
                prompts=prompts, hysteresis=hparams, temperature=jnp.asarray(config.temperature),
                exit_persistence=jnp.asarray(
                    float(config.exit_persistence) if config.exit_trigger else float("inf")))
        self.state: MapState = initial_map_state(initial_hysteresis_state(hparams), config.node_capacity)
        """The map (:mod:`lexisg_jax.mapper.transitions`)."""
        self.store: List[RoomFrames] = []
        """The frame store beside the state, one entry per room (:mod:`lexisg_jax.mapper.store`)."""
        self.pairs: List[EdgePairs] = []
        self.labels = LabelTable()
        self.log = FrameLog()
        self.optimizer_log: List[dict] = []
        self.merge_rejections: List[Tuple[int, int, str]] = []
        """(old room, new room, reason) of every proposed merge that verification rejected."""
        fusion = EdgeFusionParams(min_inliers=2)
        self._edges = EdgeEstimator(reconstructor, config, fusion, self._front_end)
        self._segment = Segment()
        self._prev_live: Optional[int] = None  # room the next room attaches to
        self._gap = False  # a failed room lies between _prev_live and the next room
        self._pending_failed: List[int] = []  # rooms that failed before any room was live
        self._last_id = -1
        self._finished = False
        self._detect = jax.jit(detect_loop_closure)
        self._loop_params = LoopClosureParams(
            tau_s=config.tau_s, tau_r=config.tau_r, max_batch=2 * config.max_batch,
            keep_boundary=max(config.overlap, config.pair_frames), max_pairs=self._edges.max_pairs(),
            max_rotation=config.merge_max_rotation, max_scale_spread=config.merge_max_scale_spread,
            min_overlap=config.merge_min_overlap, fusion=fusion)

    # --- timing ------------------------------------------------------------------
    @contextmanager
    def _front_end(self) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timing.front_end += time.perf_counter() - t0

    @contextmanager
    def _clock(self) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timing.total += time.perf_counter() - t0

    # --- views of the state ---------------------------------------------------------
    @property
    def graph(self) -> RoomPoseGraph:
        """The live rooms' pose graph (:func:`~lexisg_jax.mapper.transitions.live_graph`)."""
        return live_graph(self.state.scene)

    @property
    def rooms(self):
        """Room records read off the state (:attr:`MapResult.rooms`)."""
        return self.result().rooms

    @property
    def edges(self):
        """Edge records read off the state (:attr:`MapResult.edges`)."""
        return self.result().edges

    def live_room_count(self) -> int:
        sg = self.state.scene
        return int((onp.asarray(sg.rooms.node_mask) & ~onp.asarray(sg.room_attrs.failed)).sum())

    def _live(self, frames: RoomFrames) -> bool:
        sg = self.state.scene
        n = frames.node
        return (frames.merged_into < 0 and n >= 0 and bool(onp.asarray(sg.rooms.node_mask)[n])
                and not bool(onp.asarray(sg.room_attrs.failed)[n]))

    def _live_store(self) -> List[RoomFrames]:
        return [f for f in self.store if self._live(f)]

    def room_pose(self, frames: Any) -> onp.ndarray:
        return onp.asarray(self.state.scene.rooms.poses.wxyz_xyz_logs)[frames.node]

    # --- streaming API ------------------------------------------------------------------
    def add_frame(
        self,
        image: Any,
        frame_id: Optional[int] = None,
        timestamp: Optional[float] = None,
        features: Optional[Any] = None,
    ) -> bool:
        """Add one RGB frame ``(H, W, 3)``; returns True if it closed a room.

        ``frame_id`` defaults to the previous id + 1 and must increase; ``timestamp``
        defaults to the id. ``features`` (``(D,)``) may be passed when the caller has
        already run the cue encoder on this image (e.g. in chunks).
        """
        if self._finished:
            raise LexisgError("add_frame: the mapper was finished; start a new one")
        with self._clock():
            fid = self._last_id + 1 if frame_id is None else int(frame_id)
            if fid <= self._last_id:
                raise field_error("frame_id", None, f"{fid} does not increase (last {self._last_id})")
            img = as_uint8(image, "image")
            feat = None
            if features is not None:
                feat = host(features, onp.float64).reshape(-1)
            elif self.cue_encoder is not None:
                with self._front_end():
                    feat = host(self.cue_encoder.encode_images(img[None]), onp.float64).reshape(-1)
            self._last_id = fid
            return self._step(fid, img, feat, float(fid) if timestamp is None else float(timestamp))

    def _step(self, fid: int, img: onp.ndarray, feat: Optional[onp.ndarray], ts: float) -> bool:
        cfg = self.config
        seg = self._segment
        score, conf, trig = onp.nan, 0.0, False
        if feat is not None and self._cue is not None:
            if feat.shape[0] != self._cue.prompts.dim:
                raise field_error("features", None, f"dimension {feat.shape[0]}, prompts have {self._cue.prompts.dim}")
            self.state, trig, score, conf = frame_cue(self.state, feat, self._cue)
        seg.append(fid, img, feat)
        if cfg.mode == "sliding_window":
            trig = len(seg) >= cfg.window_size
        cut = False
        if cfg.mode == "rooms" and not trig and cfg.max_room_frames and len(seg) >= cfg.max_room_frames:
            trig = cut = True  # a length cut: the next segment's room length starts from zero
            self.state = length_cut(self.state)
        self.log.append(frame_id=fid, timestamp=ts, score=score, confidence=conf, trigger=trig,
                        segment=self.state.segments)
        if not trig and len(seg) > cfg.buffer_factor * cfg.max_batch:
            seg.thin(keep_tail=max(cfg.overlap, cfg.pair_frames) + 1)
        self.timing.frames += 1
        if trig:
            self._close_segment(closed=True, length_cut=cut)
        return trig

    def add_frames(self, images: Any, frame_ids: Optional[Sequence[int]] = None,
                   timestamps: Optional[Sequence[float]] = None, chunk: int = 16) -> int:
        """Add many frames, running the cue encoder on chunks of ``chunk`` images.

        Returns the number of rooms closed.
        """
        images = onp.asarray(images)
        n = images.shape[0]
        closed = 0
        for s in range(0, n, chunk):
            block = images[s : s + chunk]
            feats = None
            if self.cue_encoder is not None:
                with self._clock(), self._front_end():
                    feats = onp.asarray(self.cue_encoder.encode_images(block), onp.float64)
            for k in range(block.shape[0]):
                i = s + k
                closed += self.add_frame(
                    block[k],
                    None if frame_ids is None else frame_ids[i],
                    None if timestamps is None else timestamps[i],
                    None if feats is None else feats[k],
                )
        return closed

    def finish(self) -> MapResult:
        """Finalise the open segment, optimise once more and return the map."""
        if not self._finished:
            with self._clock():
                if self._segment.new > 0:
                    self._close_segment(closed=False)
                self._optimize(final=True)
                self._fuse_objects()
                self.state, self.labels = labels_compacted(self.state, self.labels)
                self._finished = True
        return self.result()

    def result(self) -> MapResult:
        """The map as it stands (rooms finalised so far)."""
        return MapResult(
            config=self.config, scene_graph=output_scene(self.state.scene, self.store, self.config.gap_sigma), labels=self.labels, frames=list(self.store),
            pairs=list(self.pairs), log=self.log.as_dict(), timing=self.timing, optimizer_log=self.optimizer_log,
            merge_rejections=list(self.merge_rejections),
        )

    # --- room finalisation ------------------------------------------------------------
    def _close_segment(self, closed: bool, length_cut: bool = False) -> None:
        cfg = self.config
        seg = self._segment
        n = len(seg)
        out = min(cfg.overlap, seg.new) if closed else 0
        head = min(seg.head, n)
        if n <= cfg.max_batch:
            pos = onp.arange(n)
        else:
            frames, mask = _subsample(0, n - 1, head, max(out, 1), max_size=cfg.max_batch)
            pos = onp.asarray(frames)[onp.asarray(mask)]
        feats = None
        if seg.features and seg.features[0] is not None:
            feats = onp.stack([seg.features[k] for k in pos])
        room = RoomFrames(id=len(self.store), frame_ids=onp.asarray([seg.ids[k] for k in pos], onp.int64),
                          segment=(int(seg.ids[0]), int(seg.ids[-1])), features=feats,
                          images=onp.stack([seg.images[k] for k in pos]), closed=closed,
                          length_cut=length_cut)
        self._segment = seg.carry(out)  # the next segment inherits the last `out` frames
        self.state = segment_closed(self.state)
        self._finalise_room(room)

    def _reconstruct(self, images: onp.ndarray, ids: onp.ndarray, partial: bool = False
                     ) -> Tuple[Optional[RoomReconstruction], str]:
        """:func:`~lexisg_jax.mapper.room_batch.reconstruct_batch` with this mapper's front end."""
        return reconstruct_batch(self.reconstructor, images, ids, self.config.min_registered_frames,
                                 self._front_end, partial)

    def _finalise_room(self, room: RoomFrames) -> None:
        self.store.append(room)
        recon, reason = self._reconstruct(room.images, room.frame_ids, partial=True)
        if recon is not None and recon.num_frames < room.frame_ids.size:
            # Unregistered frames: no keyframe pose, no points, no pairs, no loop-closure features.
            keep = onp.isin(room.frame_ids, onp.asarray(recon.frame_ids))
            room.unregistered = room.frame_ids[~keep].copy()
            if keep.any():  # the unregistered runs at both ends, for the turns across them
                reg = onp.flatnonzero(keep)
                ends = ~keep & ((onp.arange(keep.size) < reg[0]) | (onp.arange(keep.size) > reg[-1]))
                room.gap_ids, room.gap_images = room.frame_ids[ends].copy(), room.images[ends].copy()
            room.frame_ids = room.frame_ids[keep].copy()
            room.images = room.images[keep].copy()
            if room.features is not None:
                room.features = room.features[keep].copy()
        if recon is None:
            room.reason, room.images, room.features = reason, None, None
            self._room_failed(room)
            if self._prev_live is not None:
                self._gap = True
            return
        points = room_data(self.config, room, recon)
        frame_range = (int(room.segment[0]), int(room.segment[1]) + 1)
        prev = self.store[self._prev_live] if self._prev_live is not None else None
        if prev is None:
            self.state, room.node = room_added(self.state, _IDENTITY, frame_range, points)
            for k in self._pending_failed:  # rooms that failed before this one hang on it
                self._room_failed(self.store[k])
            self._pending_failed = []
        else:
            measured, sqrt_info, pairs = self._edges.estimate(prev, room, self._gap, self._unit_ratios())
            pose = compose_params(self.room_pose(prev), measured)
            self.state, room.node = room_added(self.state, pose, frame_range, points)
            self.state, pairs.slot = edge_added(self.state, prev.node, room.node, measured, sqrt_info,
                                                EdgeKind.TRANSITION)
            self.pairs.append(pairs)
        self._gap = False
        self._prev_live = room.id
        target = room
        if self.config.loop_closure and self.config.mode == "rooms" and self._store_features(room):
            merged = self._try_loop_closure(room)
            if merged is not None:
                target, recon = merged  # objects are lifted from the merged reconstruction
        self._lift(target, recon)
        if self.config.optimize_every_room:
            self._optimize(final=False)

    # --- failed rooms -------------------------------------------------------------------
    def _room_failed(self, room: RoomFrames) -> None:
        found = failure_host(self._live_store(), int(room.segment[0]))
        if found is None:
            self._pending_failed.append(room.id)
            return
        frame_range = (int(room.segment[0]), int(room.segment[1]) + 1)
        self.state, room.node = room_failed(self.state, frame_range, found[0].node, found[1],
                                            self.config.gap_sigma)

    def _reattach_failed(self) -> None:
        """Failed nodes whose host a merge replaced hang on the room now nearest them."""
        sg = self.state.scene
        e = sg.rooms.edges
        touched = set(onp.asarray(e.j)[onp.asarray(e.valid)].tolist())
        for room in self.store:
            if room.merged_into < 0 and room.node >= 0 and bool(onp.asarray(sg.room_attrs.failed)[room.node]) \
                    and room.node not in touched:
                host_room, local = failure_host(self._live_store(), int(room.segment[0]))
                self.state = failed_room_attached(self.state, room.node, host_room.node, local,
                                                  self.config.gap_sigma)

    # --- edges ---------------------------------------------------------------------------
    def _unit_ratios(self) -> List[float]:
        """Log unit ratios of the live transition edges measured on shared frames."""
        e = self.state.scene.rooms.edges
        kind, z = onp.asarray(e.kind), onp.asarray(e.measured.wxyz_xyz_logs)
        return [float(z[p.slot, 7]) for p in self.pairs
                if p.slot >= 0 and kind[p.slot] == EdgeKind.TRANSITION and p.inliers > 0 and not p.note]

    # --- loop closure (lexisg_jax.rooms.loop_closure, lexisg_jax.rooms.loop_merge) ---------------
    def _store_features(self, room: RoomFrames) -> bool:
        """Add a live room to the loop-closure database; False if its features are unusable."""
        if room.features is None:
            return False
        try:
            self.state = features_stored(self.state, room.node, room.features, room.frame_ids,
                                         2 * self.config.max_batch)
        except LexisgError as err:
            self.merge_rejections.append((room.id, room.id, f"no loop closure: {err}"))
            return False
        return True

    def _try_loop_closure(self, new: RoomFrames) -> Optional[Tuple[RoomFrames, RoomReconstruction]]:
        """Merge ``new`` with the room it revisits, if verification holds
        (:func:`~lexisg_jax.rooms.loop_merge.merge_loop_closure`): the merged room and its
        reconstruction, or None."""
        live = self._live_store()
        old = loop_candidate(self.state.database, live, new, self.config, self._detect)
        if old is None:
            return None
        res: MergeResult = merge_loop_closure(
            self.state.scene.rooms, self.state.database, old, new, {r.id: r for r in live},
            [p for p in self.pairs if p.slot >= 0], lambda im, ids: self._reconstruct(im, ids, partial=True),
            self._loop_params)
        if not res.accepted:
            self.merge_rejections.append((old.id, new.id, res.reason))
            return None  # verification failed: the state is unchanged
        self.state, merged = merge_applied(self.state, self.store, self.pairs, old, new, res, self.config)
        self._reattach_failed()
        self._prev_live = merged.id
        return merged, res.reconstruction

    # --- objects and optimisation -----------------------------------------------------------
    def _set_objects(self, room: RoomFrames, objects: RoomObjects) -> None:
        self.state, slots = room_objects_set(self.state, room.node, objects, self.labels)
        room.object_slots = slots
        room.object_extents = onp.asarray(objects.extents, onp.float64)
        room.object_num_frames = onp.asarray(objects.num_frames, onp.int64)
        room.object_track_ids = tuple(tuple(int(v) for v in t) for t in objects.track_ids)

    def _lift(self, room: RoomFrames, recon: Optional[RoomReconstruction]) -> None:
        if self.segmenter is None or not self.config.lift_objects:
            return
        if recon is None:
            recon, _ = self._reconstruct(room.images, room.frame_ids)
            if recon is None:
                return
        try:
            with self._front_end():
                masks = self.segmenter.segment(jnp.asarray(room.images), jnp.asarray(room.frame_ids, jnp.int32))
            objects = lift_objects(recon, masks, self.config.objects)
        except Exception as err:
            objects = empty_room_objects()
            room.reason = f"objects skipped: segmenter/lifting raised {type(err).__name__}: {err}"
        self._set_objects(room, objects)

    def _fuse_objects(self) -> None:
        """One object per object across rooms and revisits, at the final poses."""
        cfg = self.config.objects
        if self.segmenter is None or not self.config.lift_objects or not cfg.fuse_across_rooms:
            return
        fused = fuse_map_objects(self.result(), cfg)
        for room in self.store:
            if room.id in fused:
                self._set_objects(room, fused[room.id])

    def _optimize(self, final: bool) -> None:
        """Global optimisation of the room pose graph (III.G, :func:`~lexisg_jax.mapper.solve.optimise_map`)."""
        t0 = time.perf_counter()
        try:
            new = [p.slot for p in self.pairs[self.state.edges_solved:]]
            self.state, entry = optimise_map(self.state, new, len(self.pairs), self.optimizer, final)
            if entry is not None:
                self.optimizer_log.append(entry)
        finally:
            self.timing.optimizer += time.perf_counter() - t0
