"""The hierarchical 3D scene graph as pure pytrees (paper section III.B).

Layers and frames
-----------------
* **Rooms** ``v_ri``: the :class:`~lexisg_jax.graph.RoomPoseGraph` (poses ``T_ri``,
  world-from-room, and the room-room edges ``E_RR``) plus :class:`RoomAttributes`: the
  frame range ``[frame_start, frame_end)`` of the batch the room was reconstructed from
  (``-1, -1`` when unknown), a failure flag with a :class:`FailureReason` code, and the
  room's point cloud ``P_ri``, **in the room frame**, as ``(offset, count)`` into the
  flat buffer ``SceneGraph.room_points``. A node can be an open-plan area of another
  room (``area_of``: that room's slot; :mod:`~lexisg_jax.scene_graph.areas`).
* **Objects** ``v_oi`` (:class:`ObjectNodes`): parent room index, pose ``T_ri_oi``
  (object-to-room, Sim3) **relative to the parent room**, feature vector ``f_oi``
  ``(D,)``, integer label id, axis-aligned bounding box ``aabb = [min, max]`` in the
  room frame, the object's points **in its room's frame** as ``(offset, count)`` into
  ``SceneGraph.object_points``, and a mask.
* **Room-object edges** ``E_RO`` are implied by ``ObjectNodes.room``;
  :func:`room_object_edges` lists them explicitly for export. They are not optimised.

Because objects and points are stored room-relative, optimising the room poses moves
them implicitly: :func:`object_points_world`, :func:`room_points_world` and
:func:`object_poses_world` apply the current room poses.

Buffers
-------
Every array has a capacity along its leading axis (powers of two by default, see
:func:`~lexisg_jax.graph.capacity_bucket`), so a growing scene compiles a bounded
number of times and scenes stack for ``vmap``. Point buffers are append-only: writing
a cloud takes the next ``count`` rows after ``*_points_used`` and marks each row with
its owner in ``*_point_owner``; replaced or removed clouds leave rows with owner -1
until :func:`compact_points` repacks the buffers (eagerly).

Labels
------
Label *strings* are not pytree data (a growing vocabulary would change the tree
structure and force recompiles); ``ObjectNodes.label`` holds ids into a
:class:`LabelTable` kept beside the scene graph.

Updates
-------
``try_*`` functions are pure and jittable and report failure with an ``ok`` flag (and
an index of -1) instead of raising, leaving the scene unchanged. The plain functions
run the same code; called eagerly they first validate their inputs and raise
:class:`~lexisg_jax.errors.LexisgError` (naming field and index) when an input is bad
or a capacity is exhausted (grow with :func:`reserve_scene_graph`); under ``jit`` they
behave like the ``try_*`` version.

Modules
-------
:mod:`~lexisg_jax.scene_graph.pytree` (the types), :mod:`~lexisg_jax.scene_graph.build`
(building, padding, reserving, stacking), :mod:`~lexisg_jax.scene_graph.points` (point
buffers), :mod:`~lexisg_jax.scene_graph.rooms` and :mod:`~lexisg_jax.scene_graph.objects`
(updates), :mod:`~lexisg_jax.scene_graph.merge` (merging two rooms),
:mod:`~lexisg_jax.scene_graph.areas` (open-plan areas as room nodes),
:mod:`~lexisg_jax.scene_graph.world` (world-frame views) and
:mod:`~lexisg_jax.scene_graph.validate` (the eager whole-scene check).
"""

from .build import (
    empty_scene_graph,
    num_objects,
    pad_scene_graph,
    reserve_scene_graph,
    scene_graph_from_rooms,
    stack_scene_graphs,
    unstack_scene_graphs,
    with_object_feature_dim,
)
from .merge import merge_rooms
from .objects import add_object, add_room_objects, remove_objects, try_add_object
from .points import compact_points, set_room_points, try_set_room_points
from .pytree import FailureReason, LabelTable, ObjectNodes, RoomAttributes, SceneGraph
from .rooms import add_room, remove_rooms, set_room_failure, try_add_room
from .validate import validate_scene_graph
from .world import object_points_world, object_poses_world, room_object_edges, room_points_world

__all__ = [
    "FailureReason",
    "LabelTable",
    "ObjectNodes",
    "RoomAttributes",
    "SceneGraph",
    "add_object",
    "add_room",
    "add_room_objects",
    "compact_points",
    "empty_scene_graph",
    "merge_rooms",
    "num_objects",
    "object_points_world",
    "object_poses_world",
    "pad_scene_graph",
    "remove_objects",
    "remove_rooms",
    "reserve_scene_graph",
    "room_object_edges",
    "room_points_world",
    "scene_graph_from_rooms",
    "set_room_failure",
    "set_room_points",
    "stack_scene_graphs",
    "try_add_object",
    "try_add_room",
    "try_set_room_points",
    "unstack_scene_graphs",
    "validate_scene_graph",
    "with_object_feature_dim",
]
