"""World-frame views of a scene graph: room-object edges, object poses, room and object clouds."""

from __future__ import annotations


import jax
from jax import numpy as jnp

from ..sim3 import Sim3
from .pytree import SceneGraph


@jax.jit
def room_object_edges(sg: SceneGraph) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The edges ``E_RO``: ``(room (M,), object (M,), valid (M,))``; jittable.

    The relative pose of edge ``k`` is ``sg.objects.pose[k]``.
    """
    m = sg.objects.mask.shape[-1]
    obj = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), sg.objects.mask.shape)
    return sg.objects.room, obj, sg.objects.mask


@jax.jit
def object_poses_world(sg: SceneGraph) -> Sim3:
    """``T_ri @ T_ri_oi`` for every object slot (identity for dead slots); jittable."""
    ob = sg.objects
    n = sg.rooms.node_mask.shape[0]
    parent = Sim3(sg.rooms.poses.wxyz_xyz_logs[jnp.clip(ob.room, 0, n - 1)])
    world = (parent @ ob.pose).wxyz_xyz_logs
    ident = jnp.asarray([1.0, 0, 0, 0, 0, 0, 0, 0], world.dtype)
    return Sim3(jnp.where(ob.mask[:, None], world, ident))


@jax.jit
def room_points_world(sg: SceneGraph) -> tuple[jax.Array, jax.Array]:
    """Room clouds in the world frame: ``(points (P, 3), room (P,))``; jittable.

    ``room`` is -1 for rows that are free, stale or of a removed room; those points are 0.
    """
    n = sg.rooms.node_mask.shape[0]
    owner = sg.room_point_owner
    live = (owner >= 0) & sg.rooms.node_mask[jnp.clip(owner, 0, n - 1)]
    t = Sim3(sg.rooms.poses.wxyz_xyz_logs[jnp.clip(owner, 0, n - 1)])
    pts = t.apply(sg.room_points)
    return jnp.where(live[:, None], pts, 0.0), jnp.where(live, owner, -1)


@jax.jit
def object_points_world(sg: SceneGraph) -> tuple[jax.Array, jax.Array]:
    """Object clouds in the world frame: ``(points (Q, 3), object (Q,))``; jittable.

    Each point is stored in its object's parent-room frame, so this applies the
    *current* room pose: objects follow their room when room poses change. ``object``
    is -1 (point 0) for free or stale rows and for objects whose room is gone.
    """
    ob = sg.objects
    m = ob.mask.shape[0]
    n = sg.rooms.node_mask.shape[0]
    owner = sg.object_point_owner
    oc = jnp.clip(owner, 0, m - 1)
    room = jnp.clip(ob.room[oc], 0, n - 1)
    live = (owner >= 0) & ob.mask[oc] & sg.rooms.node_mask[room]
    t = Sim3(sg.rooms.poses.wxyz_xyz_logs[room])
    pts = t.apply(sg.object_points)
    return jnp.where(live[:, None], pts, 0.0), jnp.where(live, owner, -1)
