"""Room logic: everything between the frame stream and the room pose graph.

- :mod:`~lexisg_jax.rooms.cues`: per-frame transition cues from image features (paper III.C);
- :mod:`~lexisg_jax.rooms.hysteresis`: the running confidence that turns cues into room cuts;
- :mod:`~lexisg_jax.rooms.batches`: cutting the stream into curated room batches;
- :mod:`~lexisg_jax.rooms.transition_edges`: Sim(3) edges fused from frame pairs (III.D);
- :mod:`~lexisg_jax.rooms.edges`: room-room edges from stored boundary pairs;
- :mod:`~lexisg_jax.rooms.loop_closure`: revisit detection over the room database (III.E);
- :mod:`~lexisg_jax.rooms.loop_merge` and :mod:`~lexisg_jax.rooms.merge_check`: the verified merge;
- :mod:`~lexisg_jax.rooms.open_plan`: splitting a room batch that spans two functional areas;
- :mod:`~lexisg_jax.rooms.gravity`: which way is up, per room and for the map.

The submodules load on import of their own name (``from lexisg_jax.rooms.cues import
cue_scores``); this package imports none of them, so importing it loads no JAX.
"""
