"""The three front-end roles as runtime-checkable protocols: reconstructor, cue encoder,
object segmenter; and one optional capability of a reconstructor, :class:`TurnEstimator`."""

from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

import jax

from .masks import InstanceMasks
from .reconstruction import PairEstimate, RoomReconstruction


@runtime_checkable
class Reconstructor(Protocol):
    """A feed-forward multi-view reconstruction model (MapAnything, VGGT, simulated)."""

    def reconstruct(self, images: jax.Array, frame_ids: jax.Array) -> RoomReconstruction:
        """Reconstruct one room batch.

        Parameters
        ----------
        images
            ``(F, H, W, 3)`` RGB, ``uint8`` or float in ``[0, 1]`` (see
            :func:`check_images`); ``F >= 1``.
        frame_ids
            ``(F,)`` stream indices of the images (non-negative, unique).

        Returns
        -------
        RoomReconstruction
            Poses in the camera frame of ``images[0]`` (``poses[0]`` = identity),
            depth and confidence at the model's output resolution (``H, W`` of the
            result may differ from the input's), intrinsics for that resolution, and
            the room point cloud. A failed call returns non-finite values rather than
            raising, so the mapper can handle it.
        """
        ...

    def relative_pose(self, images_p: jax.Array, images_q: jax.Array) -> PairEstimate:
        """Relative pose of ``M`` image pairs, one model call per pair (or batched).

        Parameters
        ----------
        images_p, images_q
            ``(M, H, W, 3)`` each (same dtype rules as ``reconstruct``), ``M >= 1``;
            pair ``m`` is ``(images_p[m], images_q[m])``.

        Returns
        -------
        PairEstimate
            ``T_pq[m]``: pose of camera ``q`` in camera ``p``'s frame, with a
            confidence and a validity flag per pair.
        """
        ...


@runtime_checkable
class TurnEstimator(Protocol):
    """Optional: a reconstructor that can also measure how far a camera turned between
    two frames it could not place (frames its reconstruction left unregistered).

    The mapper uses it where two consecutive rooms have no valid transition pair: the
    turns of the consecutive stream frames between the last registered camera of one
    room and the first of the next, chained, give that link its rotation (the motion
    prior keeps its position and scale)."""

    def relative_rotation(self, images_p: jax.Array, images_q: jax.Array) -> PairEstimate:
        """Rotation of ``M`` image pairs, as for ``relative_pose``: ``T_pq[m]`` has the
        rotation of camera ``q`` in camera ``p``'s frame, zero translation and log-scale;
        ``confidence[m]`` in ``(0, 1]`` weighs it (the mapper's sigma of the turn is
        ``MapperConfig.turn_sigma / confidence``); ``valid[m]`` is False where the pair
        does not show it (too few matches)."""
        ...


@runtime_checkable
class CueEncoder(Protocol):
    """Embeds images and text prompts into one space (compared by cosine similarity)."""

    def encode_images(self, images: jax.Array) -> jax.Array:
        """``(F, H, W, 3)`` images -> ``(F, D)`` float features (need not be unit norm)."""
        ...

    def encode_text(self, prompts: Sequence[str]) -> jax.Array:
        """``P`` prompts -> ``(P, D)`` float features in the images' space."""
        ...


@runtime_checkable
class ObjectSegmenter(Protocol):
    """Open-vocabulary detection, segmentation and tracking over a room batch."""

    def segment(self, images: jax.Array, frame_ids: jax.Array) -> InstanceMasks:
        """``(F, H, W, 3)`` images and ``(F,)`` stream ids -> :class:`InstanceMasks`.

        Masks are at the resolution of ``images``.
        """
        ...
