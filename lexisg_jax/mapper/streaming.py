"""The streaming LEXI-SG mapper (paper Fig. 2): the one object that holds mapper state.

Per frame (:meth:`StreamingMapper.add_frame`): the cue encoder embeds the image, the
frame is scored against the transition / interior prompts
(:func:`lexisg_jax.rooms.cues.cue_scores`) and the hysteresis detector advances by one step
(:func:`lexisg_jax.rooms.hysteresis.hysteresis_step`, the streaming form of the scan; one
jitted call does both). On a trigger the open segment is finalised:

1. **Batch** (III.C): the segment's frames are subsampled to ``max_batch`` with
   :func:`lexisg_jax.rooms.batches.subsample_segment` (overlap frames at both ends kept);
   the last ``overlap`` frames are carried into the next segment.
2. **Reconstruct once** through the :class:`~lexisg_jax.protocols.Reconstructor`.
   An exception or a non-finite result marks the room *failed* with the reason; the
   run goes on: the next room is bridged to the last good one by an edge whose
   uncertainty is what the failure leaves known (:mod:`lexisg_jax.mapper.bridge`).
3. **Transition edge** (III.D, eq. 2): pairs ``(p, q)`` of the last ``pair_frames``
   batch frames of the previous room and the first ``pair_frames`` of this one;
   ``T_pq`` from ``relative_pose`` (a pair of one and the same stream frame, an
   overlap frame, is the identity without a model call), fused robustly
   (:func:`lexisg_jax.rooms.transition_edges.estimate_transition_edge`).
   *Scale*: a pair model carries no room scale (two images cannot say in which units
   each room was reconstructed), so the log-scale of every ``T_pq`` is set to the
   ratio of the two rooms' units, measured on the frames both batches share (the
   overlap frames): the median over pixels of ``depth_i / depth_j``. Without shared
   frames (a bridge over a failed room) the model's own scale is kept.
   The new node's initial pose is the previous room's pose composed with the edge.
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
   end (:func:`lexisg_jax.optim.optimize`).
7. **Object fusion** at the end, after the final optimisation: same-label objects that
   overlap in 3D, seen from several rooms or visits, become one object in the room
   that contains it (:mod:`lexisg_jax.mapper.object_fusion`).

Memory: the open segment keeps at most ``buffer_factor * max_batch`` images (older
middle frames are thinned by half when that is exceeded); finalised rooms keep their
batch images and features (they are part of the map: merges need them). Everything
else per frame is a few numbers in the :class:`~lexisg_jax.mapper.state.FrameLog`.
Records hold numpy copies of model and kernel outputs (:func:`_host`), never views of
``jax.Array`` buffers, so no device buffer outlives the call that produced it, and
every array reaching a jitted function has a fixed (padded) shape, so once every path
has run (rooms, edges, merges, objects) more rooms compile nothing
(``tests/test_mapper_streaming.py``, ``benchmarks/mapper.py``).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..rooms.cues import CuePrompts, cue_scores, encode_cue_prompts
from ..errors import LexisgError, field_error
from ..graph import EdgeKind, RoomPoseGraph, add_edge, add_room, capacity_bucket, empty_room_graph, reserve
from ..rooms.loop_closure import (
    LoopClosureParams,
    RoomDatabase,
    database_add,
    detect_loop_closure,
    empty_room_database,
)
from ..rooms.loop_merge import NEW_ROOM, MergeResult, merge_loop_closure
from ..rooms.hysteresis import HysteresisState, hysteresis_params, hysteresis_step, initial_hysteresis_state
from ..rooms.open_plan import split_open_plan
from ..optim import OptimizerConfig, optimize
from ..protocols import (
    CueEncoder,
    ObjectSegmenter,
    PairEstimate,
    Reconstructor,
    RoomReconstruction,
)
from ..rooms.batches import subsample_segment
from ..rooms.edges import IDENTITY_PARAMS as _IDENTITY
from ..rooms.edges import fuse_stored_pairs, scale_ratio
from ..sim3 import Sim3
from ..rooms.transition_edges import EdgeFusionParams
from .bridge import motion_prior, release_scale, unit_ratio_sigma
from .config import MapperConfig
from .object_fusion import fuse_map_objects
from .objects import empty_room_objects, lift_objects, voxel_downsample
from .registered import registered_frames, registered_subset
from .state import EdgeRecord, FrameLog, MapResult, RoomRecord, RoomStatus, Timing, compose_params

__all__ = ["StreamingMapper"]

@jax.jit
def _cue_step(
    state: HysteresisState, exit_state: Any, features: jax.Array, prompts: CuePrompts, params: Any,
    temperature: jax.Array, exit_persistence: jax.Array,
) -> Tuple[HysteresisState, Any, jax.Array, jax.Array, jax.Array, jax.Array]:
    """Score one frame, advance the entry hysteresis and the exit detector.

    Returns ``(state, exit_state, trigger, exit_trigger, score, confidence)``.

    *Entry* (the paper's rule, :func:`lexisg_jax.rooms.hysteresis.hysteresis_step`): a
    sustained transition cue ends the room. *Exit* (``exit_state = (confidence,
    armed)``): armed only by an entry trigger, it counts frames below the threshold
    and fires after ``exit_persistence`` of them, so the stretch of sustained cue
    itself (a corridor, a long doorway passage) becomes its own segment. If that
    stretch (the segment without the ``exit_persistence`` quiet frames) is shorter
    than ``min_room_length`` the exit is cancelled (the frames join the next room). Either trigger starts a new room (both counters reset).
    """
    s = cue_scores(features, prompts, temperature)
    score = s.score[0]
    new, trig = hysteresis_step(state, score, params)
    e_conf, e_armed = exit_state
    below = score <= params.threshold
    e_conf = jnp.where(e_armed, jnp.where(below, e_conf + 1.0, 0.0), 0.0)
    e_ready = e_armed & (e_conf >= exit_persistence)
    stretch = new.room_length - exit_persistence  # frames of the cue stretch itself
    e_trig = e_ready & (stretch >= params.min_room_length) & ~trig
    e_armed = (e_armed & ~e_ready) | trig
    e_conf = jnp.where(e_ready | trig, 0.0, e_conf)
    new = jdc.replace(
        new,
        room_length=jnp.where(e_trig, 0, new.room_length).astype(new.room_length.dtype),
        confidence=jnp.where(e_trig, jnp.zeros_like(new.confidence), new.confidence),
    )
    conf = jnp.where(trig, params.persistence, new.confidence)
    return new, (e_conf, e_armed), trig, e_trig, score, conf


_subsample = jax.jit(subsample_segment, static_argnames=("max_size",))


class _Segment:
    """The open segment: buffered frames with their images and features."""

    def __init__(self, start_id: Optional[int] = None) -> None:
        self.ids: List[int] = []
        self.images: List[onp.ndarray] = []
        self.features: List[Optional[onp.ndarray]] = []
        self.head = 0  # leading overlap frames inherited from the previous segment
        self.new = 0  # stream frames added since (not inherited)
        self.thinned = False

    def __len__(self) -> int:
        return len(self.ids)

    def append(self, fid: int, image: onp.ndarray, feature: Optional[onp.ndarray]) -> None:
        self.ids.append(fid)
        self.images.append(image)
        self.features.append(feature)
        self.new += 1

    def thin(self, keep_tail: int) -> None:
        """Drop every other middle frame (keep the head and the last ``keep_tail``)."""
        h = max(self.head, 1)
        n = len(self.ids)
        middle = list(range(h, n - keep_tail))
        keep = list(range(h)) + middle[::2] + list(range(n - keep_tail, n))
        for name in ("ids", "images", "features"):
            seq = getattr(self, name)
            setattr(self, name, [seq[k] for k in keep])
        self.thinned = True


def _as_uint8(image: Any, field: str) -> onp.ndarray:
    img = onp.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise field_error(field, None, f"shape {img.shape}, expected (H, W, 3)")
    if img.dtype == onp.uint8:
        return img
    if not onp.issubdtype(img.dtype, onp.floating):
        raise field_error(field, None, f"dtype {img.dtype}, expected uint8 or float in [0, 1]")
    if not onp.isfinite(img).all() or img.min() < 0 or img.max() > 1:
        raise field_error(field, None, "float image must be finite and in [0, 1]")
    return onp.rint(img * 255.0).astype(onp.uint8)


def _host(x: Any, dtype: Any = None) -> onp.ndarray:
    """A numpy copy that owns its memory.

    ``onp.asarray`` of a CPU ``jax.Array`` is a zero-copy view that keeps the whole
    device buffer (and its runtime bookkeeping) alive for as long as the view lives;
    records kept in the map must not pin buffers, or memory grows with every record.
    """
    return onp.array(x, dtype=dtype, copy=True)


class StreamingMapper:
    """LEXI-SG, one frame at a time. All mapper state lives in this object.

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
        self._prompts: Optional[CuePrompts] = None
        if cue_encoder is not None:
            with self._front_end():
                self._prompts = encode_cue_prompts(
                    cue_encoder, config.transition_prompts, config.interior_prompts
                )
        self._hparams = hysteresis_params(
            threshold=config.threshold,
            persistence=config.persistence,
            min_room_length=config.min_room_length,
            decay=config.decay,
            release=config.release,
        )
        self._hstate = initial_hysteresis_state(self._hparams)
        self._exit_state = (jnp.zeros(()), jnp.zeros((), bool))
        self._exit_persistence = jnp.asarray(
            float(config.exit_persistence) if config.exit_trigger else float("inf"))
        self._temperature = jnp.asarray(config.temperature)
        self._fusion = EdgeFusionParams(min_inliers=2)
        self.graph: RoomPoseGraph = empty_room_graph(config.node_capacity, 2 * config.node_capacity)
        self.rooms: List[RoomRecord] = []
        self.edges: List[EdgeRecord] = []
        self.log = FrameLog()
        self.optimizer_log: List[Dict[str, float]] = []
        self._segment = _Segment()
        self._segment_index = 0
        self._prev_live: Optional[int] = None  # room record the next room attaches to
        self._gap = False  # a failed room lies between _prev_live and the next room
        self._last_id = -1
        self._finished = False
        self._feature_dim = 0
        self._merge_recon: Optional[RoomReconstruction] = None
        self.merge_rejections: List[Tuple[int, int, str]] = []
        """(old room, new room, reason) of every proposed merge that verification rejected."""
        self._database: Optional[RoomDatabase] = None  # loop-closure features of the live rooms
        self._detect = jax.jit(detect_loop_closure)
        self._loop_params = LoopClosureParams(
            tau_s=config.tau_s, tau_r=config.tau_r, max_batch=2 * config.max_batch,
            keep_boundary=max(config.overlap, config.pair_frames), max_pairs=self._max_pairs(),
            max_rotation=config.merge_max_rotation, max_scale_spread=config.merge_max_scale_spread,
            min_overlap=config.merge_min_overlap, fusion=self._fusion)
        self._solved_edges = 0  # edges covered by the last optimisation

    # --- timing helpers ------------------------------------------------------------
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
            img = _as_uint8(image, "image")
            feat = None
            if features is not None:
                feat = _host(features, onp.float64).reshape(-1)
            elif self.cue_encoder is not None:
                with self._front_end():
                    feat = _host(self.cue_encoder.encode_images(img[None]), onp.float64).reshape(-1)
            self._last_id = fid
            return self._step(fid, img, feat, float(fid) if timestamp is None else float(timestamp))

    def _step(self, fid: int, img: onp.ndarray, feat: Optional[onp.ndarray], ts: float) -> bool:
        cfg = self.config
        seg = self._segment
        score = onp.nan
        conf = 0.0
        trig = False
        if feat is not None and self._prompts is not None:
            if feat.shape[0] != self._prompts.dim:
                raise field_error("features", None, f"dimension {feat.shape[0]}, prompts have {self._prompts.dim}")
            self._feature_dim = feat.shape[0]
            self._hstate, self._exit_state, t, te, s, c = _cue_step(
                self._hstate, self._exit_state, jnp.asarray(feat[None]), self._prompts, self._hparams,
                self._temperature, self._exit_persistence,
            )
            trig, score, conf = bool(t) or bool(te), float(s), float(c)
        seg.append(fid, img, feat)
        if cfg.mode == "sliding_window":
            trig = len(seg) >= cfg.window_size
        self.log.append(frame_id=fid, timestamp=ts, score=score, confidence=conf, trigger=trig,
                        segment=self._segment_index)
        if not trig and len(seg) > cfg.buffer_factor * cfg.max_batch:
            seg.thin(keep_tail=max(cfg.overlap, cfg.pair_frames) + 1)
        if trig:
            self._close_segment(closed=True)
            self.timing.frames += 1
            return True
        self.timing.frames += 1
        return False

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
                self._finished = True
        return self.result()

    def result(self) -> MapResult:
        """The map as it stands (rooms finalised so far)."""
        return MapResult(
            config=self.config,
            graph=self.graph,
            rooms=self.rooms,
            edges=self.edges,
            log=self.log.as_dict(),
            timing=self.timing,
            optimizer_log=self.optimizer_log,
            object_feature_dim=self._object_dim(),
            merge_rejections=list(self.merge_rejections),
        )

    def _object_dim(self) -> int:
        for r in self.rooms:
            if r.live and r.objects.features.shape[1]:
                return int(r.objects.features.shape[1])
        return 0

    # --- room finalisation ------------------------------------------------------------
    def _close_segment(self, closed: bool) -> None:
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
        ids = onp.asarray([seg.ids[k] for k in pos], onp.int64)
        images = onp.stack([seg.images[k] for k in pos])
        feats = None
        if seg.features and seg.features[0] is not None:
            feats = onp.stack([seg.features[k] for k in pos])
        record = RoomRecord(
            id=len(self.rooms),
            frame_ids=ids,
            segment=(int(seg.ids[0]), int(seg.ids[-1])),
            features=feats,
            images=images,
            closed=closed,
        )
        # Next segment inherits the last `out` frames.
        nxt = _Segment()
        if out:
            nxt.ids = seg.ids[-out:]
            nxt.images = seg.images[-out:]
            nxt.features = seg.features[-out:]
            nxt.head = out
        self._segment = nxt
        self._segment_index += 1
        self._finalise_room(record)

    def _reconstruct(self, images: onp.ndarray, ids: onp.ndarray, partial: bool = False
                     ) -> Tuple[Optional[RoomReconstruction], str]:
        """The model's reconstruction of a batch, or ``(None, why)``. With ``partial``,
        frames it left unregistered (non-finite pose) are dropped
        (:mod:`lexisg_jax.mapper.registered`): the result then holds only the registered
        frames, at least ``min_registered_frames`` of them."""
        try:
            with self._front_end():
                recon = self.reconstructor.reconstruct(jnp.asarray(images), jnp.asarray(ids, jnp.int32))
        except Exception as err:  # a model error is data, not a crash
            return None, f"reconstructor raised {type(err).__name__}: {err}"
        if not isinstance(recon, RoomReconstruction):
            return None, f"reconstructor returned {type(recon).__name__}, not a RoomReconstruction"
        if not onp.array_equal(onp.asarray(recon.frame_ids), ids):
            return None, "reconstructor returned other frame_ids than it was given"
        if partial and not recon.is_finite():
            keep = registered_frames(recon)
            need = self.config.min_registered_frames
            if keep.sum() < need:
                return None, (f"non-finite reconstruction: {int(keep.sum())} of {keep.size} frames registered "
                              f"(finite pose), at least {need} needed")
            if not keep.all():
                recon = registered_subset(recon, keep)
        if not recon.is_finite():
            try:
                recon.check_finite()
            except LexisgError as err:
                return None, f"non-finite reconstruction ({err})"
        return recon, ""

    def _fill_record(self, record: RoomRecord, recon: RoomReconstruction) -> None:
        cfg = self.config
        record.local_poses = _host(recon.poses.wxyz_xyz_logs, onp.float64)
        pts = _host(recon.points, onp.float64)
        cols = _host(recon.point_colors, onp.float64)
        if pts.shape[0] > cfg.max_room_points:
            stride = int(onp.ceil(pts.shape[0] / cfg.max_room_points))
            pts, cols = pts[::stride], cols[::stride]
        if pts.shape[0]:
            cent, inv = voxel_downsample(pts, cfg.room_voxel)
            v = cent.shape[0]
            csum = onp.stack([onp.bincount(inv, weights=cols[:, k], minlength=v) for k in range(3)], axis=1)
            cols = csum / onp.bincount(inv, minlength=v)[:, None]
            pts = cent
        record.points, record.colors = pts, onp.clip(cols, 0.0, 1.0)
        depth = onp.asarray(recon.depth)
        nb = max(cfg.overlap, cfg.pair_frames)
        f = depth.shape[0]
        keep = set(range(min(nb, f))) | set(range(max(f - nb, 0), f))
        record.boundary_depth = {int(record.frame_ids[k]): depth[k].astype(onp.float32) for k in sorted(keep)}
        if cfg.open_plan_split and cfg.mode == "rooms":  # an open-plan batch spans two areas
            split = split_open_plan(record.points, record.local_poses)
            record.areas = split.labels if split.areas > 1 else None

    def _finalise_room(self, record: RoomRecord) -> None:
        self.rooms.append(record)
        recon, reason = self._reconstruct(record.images, record.frame_ids, partial=True)
        if recon is not None and recon.num_frames < record.frame_ids.size:
            # Unregistered frames: no keyframe pose, no points, no pairs, no loop-closure features.
            keep = onp.isin(record.frame_ids, onp.asarray(recon.frame_ids))
            record.unregistered = record.frame_ids[~keep].copy()
            record.frame_ids = record.frame_ids[keep].copy()
            record.images = record.images[keep].copy()
            if record.features is not None:
                record.features = record.features[keep].copy()
        if recon is None:
            record.status = RoomStatus.FAILED
            record.reason = reason
            record.images = None
            record.features = None
            if self._prev_live is not None:
                self._gap = True
            return
        self._fill_record(record, recon)
        self.graph = reserve(self.graph, extra_nodes=2, extra_edges=4)
        prev = self.rooms[self._prev_live] if self._prev_live is not None else None
        if prev is None:
            self.graph, node = add_room(self.graph, Sim3(jnp.asarray(_IDENTITY)))
            record.node = int(node)
        else:
            edge = self._estimate_edge(prev, record, recon_b=recon, kind=EdgeKind.TRANSITION,
                                       bridge=self._gap)
            pose = compose_params(self.room_pose(prev), edge.measured)
            self.graph, node = add_room(self.graph, Sim3(jnp.asarray(pose)))
            record.node = int(node)
            self._add_edge_record(edge)
        self._gap = False
        self._prev_live = record.id
        target = record
        if self.config.loop_closure and self.config.mode == "rooms" and self._store_features(record):
            merged = self._try_loop_closure(record)
            if merged is not None:
                target = merged
                recon = self._merge_recon  # objects are lifted from the merged reconstruction
                self._merge_recon = None
        self._lift(target, recon)
        if self.config.optimize_every_room:
            self._optimize(final=False)

    # --- edges -----------------------------------------------------------------------
    def room_pose(self, record: RoomRecord) -> onp.ndarray:
        return onp.asarray(self.graph.poses.wxyz_xyz_logs)[record.node]

    def _pairs(self, a: RoomRecord, b: RoomRecord) -> Tuple[onp.ndarray, onp.ndarray]:
        """Stream ids of the boundary pairs: last frames of ``a`` x first frames of ``b``."""
        k = self.config.pair_frames
        pa = a.frame_ids[-min(k, a.frame_ids.size):]
        qb = b.frame_ids[: min(k, b.frame_ids.size)]
        pp, qq = onp.meshgrid(pa, qb, indexing="ij")
        return pp.ravel(), qq.ravel()

    def _model_pairs(self, a: RoomRecord, b: RoomRecord, p_ids: onp.ndarray, q_ids: onp.ndarray
                     ) -> Tuple[onp.ndarray, onp.ndarray, str]:
        """``T_pq`` parameters (M, 8) and validity for pairs of stream ids."""
        m = p_ids.size
        t_pq = onp.tile(_IDENTITY, (m, 1))
        valid = onp.ones(m, bool)
        ask = onp.flatnonzero(p_ids != q_ids)  # same image: identity, no model call
        note = ""
        if ask.size:
            ia = {int(f): k for k, f in enumerate(a.frame_ids)}
            ib = {int(f): k for k, f in enumerate(b.frame_ids)}
            imgs_p = onp.stack([a.images[ia[int(p_ids[k])]] for k in ask])
            imgs_q = onp.stack([b.images[ib[int(q_ids[k])]] for k in ask])
            try:
                with self._front_end():
                    est = self.reconstructor.relative_pose(jnp.asarray(imgs_p), jnp.asarray(imgs_q))
                if not isinstance(est, PairEstimate) or est.valid.shape[0] != ask.size:
                    raise LexisgError("relative_pose returned a wrong result")
                par = onp.asarray(est.T_pq.wxyz_xyz_logs, onp.float64)
                ok = onp.asarray(est.valid, bool) & onp.isfinite(par).all(axis=1)
                t_pq[ask] = onp.where(ok[:, None], par, _IDENTITY)
                valid[ask] = ok
            except Exception as err:
                valid[ask] = False
                note = f"relative_pose raised {type(err).__name__}: {err}"
        return t_pq, valid, note

    def _max_pairs(self) -> int:
        """Most boundary pairs fused into one edge (four revisits' worth)."""
        return 4 * self.config.pair_frames ** 2

    def _scale_ratio(self, a: RoomRecord, b: RoomRecord) -> Optional[float]:
        """Units of room ``a`` per unit of room ``b``, from depth on shared frames."""
        return scale_ratio(a.boundary_depth, b.boundary_depth)

    def _fuse(self, a: RoomRecord, b: RoomRecord, p_ids: onp.ndarray, q_ids: onp.ndarray,
              t_pq: onp.ndarray, valid: onp.ndarray, ratio: Optional[float]):
        return fuse_stored_pairs(a.frame_ids, a.local_poses, b.frame_ids, b.local_poses, p_ids, q_ids, t_pq,
                                 valid, ratio, self._max_pairs(), 2 * self.config.max_batch, self._fusion)

    def _estimate_edge(self, a: RoomRecord, b: RoomRecord, recon_b: Any, kind: int,
                       bridge: bool) -> EdgeRecord:
        """Transition edge ``a -> b`` (eq. 2); a weak edge if no pair is usable."""
        p_ids, q_ids = self._pairs(a, b)
        t_pq, valid, note = self._model_pairs(a, b, p_ids, q_ids)
        ratio = self._scale_ratio(a, b)
        fused = self._fuse(a, b, p_ids, q_ids, t_pq, valid, ratio)
        if bridge and fused is None:
            measured, info, desc = motion_prior(a.frame_ids, a.local_poses, b.frame_ids, b.local_poses,
                                                self._bridge_scale_sigma(), self.config.gap_sigma)
            return EdgeRecord(a.id, b.id, kind, measured, info, p_ids, q_ids, t_pq, valid,
                              inliers=0, note=desc + (f" ({note})" if note else ""))
        if fused is None:
            sigma = self.config.gap_sigma
            measured = _IDENTITY.copy()
            if ratio is not None:
                measured[7] = onp.log(ratio)
            info = onp.eye(7) / sigma
            note = note or ("bridge over a failed room: no valid pair" if bridge else "no valid pair")
            return EdgeRecord(a.id, b.id, kind, measured, info, p_ids, q_ids, t_pq, valid,
                              inliers=0, note=f"weak edge ({note})")
        sqrt_info = _host(fused.sqrt_info, onp.float64)
        if bridge and ratio is None:  # no shared frame: the rooms' unit ratio is not observed
            sqrt_info = release_scale(sqrt_info, self._bridge_scale_sigma())
        return EdgeRecord(
            a.id, b.id, kind,
            _host(fused.measured.wxyz_xyz_logs, onp.float64),
            sqrt_info,
            p_ids, q_ids, t_pq, valid,
            inliers=int(fused.inlier_count),
            note="bridge over a failed room" if bridge else "",
        )

    def _bridge_scale_sigma(self) -> float:
        """Log-scale sigma of a bridge over a failed room, from the unit ratios measured on
        the live transition edges so far (:func:`~lexisg_jax.mapper.bridge.unit_ratio_sigma`)."""
        return unit_ratio_sigma([float(e.measured[7]) for e in self.edges
                                 if e.live and e.kind == EdgeKind.TRANSITION and e.inliers > 0 and not e.note])

    def _add_edge_record(self, edge: EdgeRecord) -> None:
        a, b = self.rooms[edge.a], self.rooms[edge.b]
        self.graph = reserve(self.graph, extra_edges=1)
        self.graph = add_edge(self.graph, a.node, b.node, Sim3(jnp.asarray(edge.measured)),
                              jnp.asarray(edge.sqrt_info), edge.kind)
        self.edges.append(edge)

    # --- loop closure (lexisg_jax.rooms.loop_closure, lexisg_jax.rooms.loop_merge) ------------------
    def _store_features(self, record: RoomRecord) -> bool:
        """Add a live room to the loop-closure database; False if its features are unusable."""
        if record.features is None:
            return False
        if self._database is None:
            self._database = empty_room_database(
                8, capacity_bucket(2 * self.config.max_batch), record.features.shape[1], onp.float64)
        try:
            self._database = database_add(self._database, record.node, record.features, record.frame_ids)
        except LexisgError as err:
            self.merge_rejections.append((record.id, record.id, f"no loop closure: {err}"))
            return False
        return True

    def _loop_candidate(self, record: RoomRecord) -> Optional[RoomRecord]:
        """The stored room ``record`` revisits (:func:`~lexisg_jax.rooms.loop_closure.detect_loop_closure`),
        or None. The room itself and the last ``loop_exclude_recent`` live rooms before it
        (they share its boundary) are excluded."""
        cfg = self.config
        db = self._database
        recent = [r for r in self.rooms if r.id < record.id and r.live]
        excluded = {record.node} | {r.node for r in (recent[-cfg.loop_exclude_recent:] if cfg.loop_exclude_recent else [])}
        n = db.image_mask.shape[1]
        query = onp.zeros((n, db.dim))
        query[: record.features.shape[0]] = record.features
        cand = self._detect(db, jnp.asarray(query), jnp.arange(n) < record.features.shape[0],
                            jnp.asarray(onp.isin(onp.asarray(db.node), list(excluded))),
                            cfg.tau_s, cfg.tau_r)
        if not bool(cand.found):
            return None
        node = int(cand.node)
        return next(r for r in self.rooms if r.live and r.node == node)

    def _try_loop_closure(self, new: RoomRecord) -> Optional[RoomRecord]:
        """Merge ``new`` with the room it revisits, if verification holds
        (:func:`~lexisg_jax.rooms.loop_merge.merge_loop_closure`); the merged record or None."""
        old = self._loop_candidate(new)
        if old is None:
            return None
        live_edges = [e for e in self.edges if e.live]
        res: MergeResult = merge_loop_closure(
            self.graph, self._database, old, new, {r.id: r for r in self.rooms if r.live}, live_edges,
            self._reconstruct, self._loop_params)
        if not res.accepted:
            self.merge_rejections.append((old.id, new.id, res.reason))
            return None  # verification failed: graph unchanged
        pos = res.positions
        cand = RoomRecord(
            id=len(self.rooms), frame_ids=onp.concatenate([old.frame_ids, new.frame_ids])[pos],
            segment=(min(old.segment[0], new.segment[0]), max(old.segment[1], new.segment[1])),
            features=onp.concatenate([old.features, new.features])[pos],
            images=onp.concatenate([old.images, new.images])[pos], merged_from=(old.id, new.id),
        )
        self._fill_record(cand, res.reconstruction)
        cand.boundary_depth = res.boundary_depth
        cand.node = res.node
        self.graph, self._database = res.graph, res.database
        self.rooms.append(cand)
        for e in live_edges:
            if e.a in (old.id, new.id) or e.b in (old.id, new.id):
                # Superseded: keep the fused measurement and its provenance, drop the pair data
                # (only live edges are ever re-estimated).
                e.live = False
                e.p_ids, e.q_ids = e.p_ids[:0].copy(), e.q_ids[:0].copy()
                e.T_pq, e.pair_valid = e.T_pq[:0].copy(), e.pair_valid[:0].copy()
        for rec in (old, new):
            rec.status = RoomStatus.MERGED
            rec.merged_into = cand.id
            rec.node = -1
            # Superseded by the merged room: keep only the small records (ids, poses).
            rec.images = None
            rec.features = None
            rec.points = onp.zeros((0, 3))
            rec.colors = onp.zeros((0, 3))
            rec.boundary_depth = {}
            rec.objects = empty_room_objects()
        for m in res.edges:
            src = ", ".join(f"{a}->{b}" for a, b in m.sources)
            self.edges.append(EdgeRecord(
                cand.id if m.a == NEW_ROOM else m.a, cand.id if m.b == NEW_ROOM else m.b, EdgeKind.LOOP_CLOSURE,
                m.measured, m.sqrt_info, m.p_ids, m.q_ids, m.T_pq, m.pair_valid, inliers=m.inliers,
                note=f"re-estimated from edge(s) {src} after merging rooms {old.id} and {new.id}"))
        self._merge_recon = res.reconstruction
        self._prev_live = cand.id
        return cand

    # --- objects and optimisation -----------------------------------------------------------
    def _lift(self, record: RoomRecord, recon: Optional[RoomReconstruction]) -> None:
        if self.segmenter is None or not self.config.lift_objects:
            return
        if recon is None:
            recon, reason = self._reconstruct(record.images, record.frame_ids)
            if recon is None:
                return
        try:
            with self._front_end():
                masks = self.segmenter.segment(jnp.asarray(record.images), jnp.asarray(record.frame_ids, jnp.int32))
            record.objects = lift_objects(recon, masks, self.config.objects)
        except Exception as err:
            record.objects = empty_room_objects()
            record.reason = f"objects skipped: segmenter/lifting raised {type(err).__name__}: {err}"

    def _fuse_objects(self) -> None:
        """One object per object across rooms and revisits, at the final poses."""
        cfg = self.config.objects
        if self.segmenter is None or not self.config.lift_objects or not cfg.fuse_across_rooms:
            return
        fused = fuse_map_objects(self.result(), cfg)
        for record in self.rooms:
            if record.id in fused:
                record.objects = fused[record.id]

    def _leaf_edge(self, edge: EdgeRecord) -> bool:
        """The edge's target room has no other live edge and sits at the composed pose."""
        if not edge.live:
            return False
        b = edge.b
        if any(e.live and e is not edge and b in (e.a, e.b) for e in self.edges):
            return False
        want = compose_params(self.room_pose(self.rooms[edge.a]), edge.measured)
        have = self.room_pose(self.rooms[b])
        return bool(onp.allclose(want, have, atol=1e-9) or onp.allclose(want[4:], have[4:], atol=1e-9)
                    and onp.allclose(onp.abs(want[:4] @ have[:4]), 1.0, atol=1e-12))

    def _propagate_tree(self) -> bool:
        """If the live graph is a spanning tree, set the poses exactly (zero cost).

        Returns True when it was a tree (then there is nothing to optimise)."""
        live_edges = [e for e in self.edges if e.live]
        live = [r for r in self.rooms if r.live]
        if len(live_edges) != len(live) - 1:
            return False
        adj: Dict[int, List[Tuple[int, onp.ndarray]]] = {r.id: [] for r in live}
        inv = lambda p: onp.asarray(Sim3(onp.asarray(p)).inverse().wxyz_xyz_logs)  # noqa: E731
        for e in live_edges:
            adj[e.a].append((e.b, e.measured))
            adj[e.b].append((e.a, inv(e.measured)))
        anchor = next(r for r in live if r.node == int(self.graph.anchor))
        poses = {anchor.id: self.room_pose(anchor)}
        todo = [anchor.id]
        while todo:
            a = todo.pop()
            for b, z in adj[a]:
                if b not in poses:
                    poses[b] = compose_params(poses[a], z)
                    todo.append(b)
        if len(poses) != len(live):
            return False
        params = onp.asarray(self.graph.poses.wxyz_xyz_logs).copy()
        for r in live:
            params[r.node] = poses[r.id]
        self.graph = jdc.replace(self.graph, poses=Sim3(jnp.asarray(params, params.dtype)))
        return True

    def _optimize(self, final: bool) -> None:
        """Global optimisation of the room pose graph (III.G).

        Exact shortcuts: a graph without a cycle is solved by composing its edges from
        the anchor; and when the only change since the last solve is a new room joined
        by one edge at the composed pose (a leaf), the previous optimum extended by
        that pose is still the optimum (the new edge's residual is zero and no other
        term changed), so LM is not rerun.
        """
        live_edges = [e for e in self.edges if e.live]
        if not live_edges:
            return
        t0 = time.perf_counter()
        if self._propagate_tree():
            self._solved_edges = len(self.edges)
            self.timing.optimizer += time.perf_counter() - t0
            return
        new = self.edges[self._solved_edges:]
        if self._solved_edges and len(new) <= 1 and all(e.kind == EdgeKind.TRANSITION for e in new) and (
                not new or self._leaf_edge(new[0])):
            self._solved_edges = len(self.edges)
            self.timing.optimizer += time.perf_counter() - t0
            return
        self._solved_edges = len(self.edges)
        try:
            solved, info = optimize(self.graph, self.optimizer)
            ok = bool(onp.isfinite(onp.asarray(solved.poses.wxyz_xyz_logs)).all())
            if ok:
                self.graph = solved
            self.optimizer_log.append({
                "rooms": int(onp.asarray(self.graph.node_mask).sum()),
                "edges": len(live_edges),
                "initial_cost": float(info.initial_cost),
                "final_cost": float(info.final_cost),
                "iterations": int(info.iterations),
                "status": int(info.status),
                "final": bool(final),
                "applied": ok,
            })
        except LexisgError as err:
            self.optimizer_log.append({"error": str(err), "final": bool(final)})
        finally:
            self.timing.optimizer += time.perf_counter() - t0
