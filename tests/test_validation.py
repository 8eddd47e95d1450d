"""Every bad room-graph input raises LexisgError naming the field and the index."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax_dataclasses as jdc
import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.graph import make_room_graph, remove_rooms
from lexisg_jax.sim3 import Sim3
from lexisg_jax.validation import check_positive, validate_room_graph

IDENT = np.array([1.0, 0, 0, 0, 0, 0, 0, 0])


def _inputs(n=4):
    poses = np.tile(IDENT, (n, 1))
    poses[:, 4] = np.arange(n)
    meas = np.tile(IDENT, (n - 1, 1))
    meas[:, 4] = 1.0
    return dict(
        poses=poses,
        edges_i=np.arange(n - 1),
        edges_j=np.arange(1, n),
        measured=meas,
        sqrt_info=np.tile(np.eye(7), (n - 1, 1, 1)),
    )


def _build(**changes):
    kw = _inputs()
    kw.update(changes)
    return make_room_graph(
        Sim3(jnp.asarray(kw.pop("poses"))),
        kw.pop("edges_i"),
        kw.pop("edges_j"),
        Sim3(jnp.asarray(kw.pop("measured"))),
        kw.pop("sqrt_info"),
        **kw,
    )


def _with(array, index, value):
    out = np.array(array, copy=True)
    out[index] = value
    return out


def test_valid_input_passes_unchanged():
    g = _build()
    assert validate_room_graph(g) is g


@pytest.mark.parametrize(
    "changes, pattern",
    [
        # non-finite numbers
        (dict(poses=_with(_inputs()["poses"], (2, 5), np.nan)), r"^poses\[2, 5\]: not finite"),
        (dict(poses=_with(_inputs()["poses"], (1, 7), np.inf)), r"^poses\[1, 7\]: not finite"),
        (dict(measured=_with(_inputs()["measured"], (1, 4), np.nan)),
         r"^edges.measured\[1, 4\]: not finite"),
        (dict(sqrt_info=_with(_inputs()["sqrt_info"], (2, 0, 3), np.inf)),
         r"^edges.sqrt_info\[2, 0, 3\]: not finite"),
        # non-unit quaternions
        (dict(poses=_with(_inputs()["poses"], (3, 0), 1.1)), r"^poses\[3\]: quaternion not unit"),
        (dict(poses=_with(_inputs()["poses"], (3, 0), 1 + 1e-5)), r"^poses\[3\]: quaternion not unit"),
        (dict(measured=_with(_inputs()["measured"], (0, slice(0, 4)), 0.0)),
         r"^edges.measured\[0\]: quaternion not unit"),
        # edges pointing at missing or identical nodes
        (dict(edges_j=np.array([1, 2, 4])), r"^edges.j\[2\]: node 4 out of range \[0, 4\)"),
        (dict(edges_i=np.array([0, -1, 2])), r"^edges.i\[1\]: node -1 out of range"),
        (dict(edges_j=np.array([1, 1, 3])), r"^edges.j\[1\]: edge joins node 1 to itself"),
        # singular square-root information
        (dict(sqrt_info=_with(_inputs()["sqrt_info"], (1, 6, 6), 0.0)),
         r"^edges.sqrt_info\[1\]: singular"),
        # wrong shapes and dtypes
        (dict(sqrt_info=np.tile(np.eye(6), (3, 1, 1))), r"^edges.sqrt_info: wrong shape \(3, 6, 6\)"),
        (dict(poses=np.tile(IDENT[:7], (4, 1))), r"^poses: wrong shape \(4, 7\)"),
        (dict(measured=np.tile(IDENT, (2, 1))), r"^edges.measured: wrong shape \(2, 8\)"),
        (dict(edges_j=np.array([1, 2])), r"^edges.j: wrong shape \(2,\)"),
        (dict(edges_i=np.array([0.0, 1.0, 2.0])), r"^edges.i: wrong dtype float64"),
        (dict(edges_i=np.array([True, False, True])), r"^edges.i: wrong dtype bool"),
        (dict(poses=np.tile(IDENT, (4, 1)).astype(np.int64)), r"^poses: wrong dtype"),
        (dict(kind=np.array([0, 1, 7])), r"^edges.kind\[2\]: unknown edge kind 7"),
        (dict(kind=np.array([0, 1])), r"^edges.kind: wrong shape"),
        # anchor
        (dict(anchor=9), r"^anchor: node 9 is not a live node"),
        (dict(anchor=1.0), r"^anchor: expected an integer"),
    ],
)
def test_builder_rejects(changes, pattern):
    with pytest.raises(LexisgError, match=pattern):
        _build(**changes)


def test_hand_built_graph_problems():
    g = _build()
    # An edge pointing at a padded slot (the builder pads 4 nodes to 8).
    bad = jdc.replace(g, edges=jdc.replace(g.edges, j=g.edges.j.at[0].set(6)))
    with pytest.raises(LexisgError, match=r"^edges.j\[0\]: points at padded or removed node 6"):
        validate_room_graph(bad)
    # An edge pointing at a removed node (removal invalidated it, re-validating it is wrong).
    r = remove_rooms(g, [3])
    bad = jdc.replace(r, edges=jdc.replace(r.edges, valid=r.edges.valid.at[2].set(True)))
    with pytest.raises(LexisgError, match=r"^edges.i\[2\]|^edges.j\[2\]: points at padded or removed node 3"):
        validate_room_graph(bad)
    # Invalid edges may point anywhere (padding uses i = j = 0).
    ok = jdc.replace(g, edges=jdc.replace(g.edges, j=g.edges.j.at[5].set(0)))
    validate_room_graph(ok)
    # Anchor on a removed node.
    bad = jdc.replace(r, anchor=jnp.asarray(3, jnp.int32))
    with pytest.raises(LexisgError, match=r"^anchor: node 3 is not a live node"):
        validate_room_graph(bad)
    # Masks must be bool; measured dtype must match poses.
    bad = jdc.replace(g, node_mask=g.node_mask.astype(jnp.int32))
    with pytest.raises(LexisgError, match=r"^node_mask: wrong dtype int32"):
        validate_room_graph(bad)
    bad = jdc.replace(g, edges=jdc.replace(g.edges, valid=g.edges.valid[:4]))
    with pytest.raises(LexisgError, match=r"^edges.valid: wrong shape \(4,\)"):
        validate_room_graph(bad)
    bad = jdc.replace(
        g, edges=jdc.replace(g.edges, measured=Sim3(g.edges.measured.wxyz_xyz_logs.astype(jnp.float32)))
    )
    with pytest.raises(LexisgError, match=r"^edges.measured: dtype float32"):
        validate_room_graph(bad)
    # Padding with non-finite values is refused too.
    bad = jdc.replace(g, poses=Sim3(g.poses.wxyz_xyz_logs.at[7, 4].set(jnp.nan)))
    with pytest.raises(LexisgError, match=r"^poses\[7, 4\]: not finite"):
        validate_room_graph(bad)
    with pytest.raises(LexisgError, match="^graph: expected RoomPoseGraph"):
        validate_room_graph(g.edges)  # type: ignore[arg-type]


def test_validation_refuses_inside_jit():
    g = _build()
    with pytest.raises(LexisgError, match="inside jit"):
        jax.jit(validate_room_graph)(g)


def test_non_positive_scale_check():
    with pytest.raises(LexisgError, match=r"^scale\[1\]: not positive"):
        check_positive([1.0, 0.0, 2.0], "scale")
    with pytest.raises(LexisgError, match=r"^scale\[0\]: not finite"):
        check_positive([np.nan], "scale")
    np.testing.assert_array_equal(check_positive([1.0, 3.0], "scale"), [1.0, 3.0])
