"""Input checks at the edges of the library (eager numpy, never inside ``jit``).

Every check raises :class:`~lexisg_jax.errors.LexisgError` whose message names the
field and the index of the first bad entry (``"edges.i[3]: points at padded node 7"``).
Nothing is repaired: an input either passes unchanged or is refused.

This module gathers them in one place for users: the field-level checks live in
:mod:`lexisg_jax.field_checks`, the room-graph check beside the room graph
(:mod:`lexisg_jax.graph`) and the scene-graph check beside the scene graph
(:mod:`lexisg_jax.scene_graph`). The builders and file readers call them; call
:func:`validate_room_graph` yourself on a graph you assembled by hand before handing it
to an optimiser.
"""

from __future__ import annotations

from .field_checks import (
    QUATERNION_NORM_TOL,
    check_finite,
    check_index_array,
    check_positive,
    check_shape,
    check_sim3_params,
    check_sqrt_info,
    is_traced,
)
from .graph import validate_room_graph
from .scene_graph import validate_scene_graph

__all__ = [
    "QUATERNION_NORM_TOL",
    "check_finite",
    "check_index_array",
    "check_positive",
    "check_shape",
    "check_sim3_params",
    "check_sqrt_info",
    "is_traced",
    "validate_room_graph",
    "validate_scene_graph",
]
