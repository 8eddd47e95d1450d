"""The scene graph's pytree types: rooms' attributes, object nodes, the scene, label ids.

See :mod:`lexisg_jax.scene_graph` for the layers, frames and buffers.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax_dataclasses as jdc
import numpy as onp

from ..errors import field_error
from ..graph import RoomPoseGraph
from ..graph import pytree as rg
from ..sim3 import Sim3


class FailureReason:
    """Integer codes stored in ``RoomAttributes.failure_reason``."""

    NONE = 0
    """The room is fine."""
    RECONSTRUCTION = 1
    """The feed-forward reconstruction gave no usable geometry (paper III.C)."""
    NO_TRANSITION_EDGE = 2
    """No transition edge to the previous room could be estimated (paper III.D)."""
    TOO_FEW_FRAMES = 3
    """The batch had too few frames to reconstruct."""
    OTHER = 4
    """Anything else."""

    ALL = (NONE, RECONSTRUCTION, NO_TRANSITION_EDGE, TOO_FEW_FRAMES, OTHER)


class LabelTable:
    """Label strings <-> integer ids (host-side, outside the pytree).

    Ids are assigned in first-seen order and never change.
    """

    def __init__(self, names: Sequence[str] = ()) -> None:
        self._names: list[str] = []
        self._ids: dict[str, int] = {}
        for name in names:
            self.id_of(name)

    def id_of(self, name: str, add: bool = True) -> int:
        """Id of ``name``; a new name gets the next id (or raises if ``add`` is False)."""
        if not isinstance(name, str):
            raise field_error("label", None, f"expected a string, got {name!r}")
        if name not in self._ids:
            if not add:
                raise field_error("label", None, f"unknown label {name!r}")
            self._ids[name] = len(self._names)
            self._names.append(name)
        return self._ids[name]

    def name_of(self, label_id: int) -> str:
        if not 0 <= int(label_id) < len(self._names):
            raise field_error("label", None, f"unknown label id {int(label_id)}")
        return self._names[int(label_id)]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, LabelTable) and self._names == other._names

    __hash__ = None  # mutable


@jdc.pytree_dataclass
class RoomAttributes:
    """Per-room data beside the room pose graph, capacity ``N`` (same slots)."""

    frame_start: jax.Array
    """``(N,)`` int32, first frame of the room's batch (-1: unknown)."""
    frame_end: jax.Array
    """``(N,)`` int32, one past the last frame (-1: unknown)."""
    failed: jax.Array
    """``(N,)`` bool, the room could not be mapped properly."""
    failure_reason: jax.Array
    """``(N,)`` int32, a :class:`FailureReason` code (``NONE`` iff not failed)."""
    point_offset: jax.Array
    """``(N,)`` int32, first row of the room's cloud in ``SceneGraph.room_points``."""
    point_count: jax.Array
    """``(N,)`` int32, rows of the room's cloud (0: none)."""
    area_of: jax.Array
    """``(N,)`` int32, -1 for a room; else the slot of the room this node is an open-plan
    area of (:mod:`lexisg_jax.scene_graph.areas`: it shares that room's frame and pose)."""


@jdc.pytree_dataclass
class ObjectNodes:
    """Object nodes, capacity ``M``."""

    room: jax.Array
    """``(M,)`` int32, parent room slot."""
    pose: Sim3
    """``(M,)`` ``T_ri_oi``: object-to-room, relative to the parent room."""
    feature: jax.Array
    """``(M, D)`` semantic feature ``f_oi``."""
    label: jax.Array
    """``(M,)`` int32, id into a :class:`LabelTable` (-1: none)."""
    point_offset: jax.Array
    """``(M,)`` int32, first row in ``SceneGraph.object_points``."""
    point_count: jax.Array
    """``(M,)`` int32, rows of the object's cloud."""
    aabb: jax.Array
    """``(M, 2, 3)`` axis-aligned box ``[min, max]`` in the parent room's frame."""
    mask: jax.Array
    """``(M,)`` bool; padded or removed objects are False."""


@jdc.pytree_dataclass
class SceneGraph:
    """Rooms, objects and their point buffers (see the module docstring)."""

    rooms: RoomPoseGraph
    """Room poses and room-room edges."""
    room_attrs: RoomAttributes
    """Per-room attributes, aligned with ``rooms`` slots."""
    objects: ObjectNodes
    """Object nodes."""
    room_points: jax.Array
    """``(P, 3)`` room clouds, each in its room's frame."""
    room_point_owner: jax.Array
    """``(P,)`` int32, room slot owning each row (-1: free or stale)."""
    room_points_used: jax.Array
    """``()`` int32, rows ``[0, used)`` have been written."""
    object_points: jax.Array
    """``(Q, 3)`` object clouds, each in its parent room's frame."""
    object_point_owner: jax.Array
    """``(Q,)`` int32, object slot owning each row (-1: free or stale)."""
    object_points_used: jax.Array
    """``()`` int32, rows ``[0, used)`` have been written."""


def _dtype(sg_or_graph: SceneGraph | RoomPoseGraph) -> Any:
    g = sg_or_graph.rooms if isinstance(sg_or_graph, SceneGraph) else sg_or_graph
    return g.poses.wxyz_xyz_logs.dtype


def _host(x: Any) -> jax.Array:
    return rg.to_device(x)


def _empty_room_attrs(n: int) -> RoomAttributes:
    return RoomAttributes(
        frame_start=_host(onp.full((n,), -1, onp.int32)),
        frame_end=_host(onp.full((n,), -1, onp.int32)),
        failed=_host(onp.zeros((n,), bool)),
        failure_reason=_host(onp.zeros((n,), onp.int32)),
        point_offset=_host(onp.zeros((n,), onp.int32)),
        point_count=_host(onp.zeros((n,), onp.int32)),
        area_of=_host(onp.full((n,), -1, onp.int32)),
    )


def _empty_objects(m: int, feature_dim: int, dtype: Any) -> ObjectNodes:
    pose = onp.zeros((m, 8), dtype)
    pose[:, 0] = 1.0
    return ObjectNodes(
        room=_host(onp.zeros((m,), onp.int32)),
        pose=Sim3(_host(pose)),
        feature=_host(onp.zeros((m, feature_dim), dtype)),
        label=_host(onp.full((m,), -1, onp.int32)),
        point_offset=_host(onp.zeros((m,), onp.int32)),
        point_count=_host(onp.zeros((m,), onp.int32)),
        aabb=_host(onp.zeros((m, 2, 3), dtype)),
        mask=_host(onp.zeros((m,), bool)),
    )
