"""g2o and Sim(3) text read/write: round trips on the public benchmark files, GTSAM parity, bad files."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import shared_file
from lexisg_jax.errors import LexisgError
from lexisg_jax.graph import (
    EdgeKind,
    add_edge,
    isotropic_sqrt_info,
    make_room_graph,
    merge_rooms,
    num_edges,
    num_rooms,
    remove_rooms,
)
from lexisg_jax.io.g2o import read_g2o, write_g2o
from lexisg_jax.io.sim3_text import HEADER, read_sim3_graph, write_sim3_graph
from lexisg_jax.sim3 import Sim3

G2O_FILES = [
    ("se_sync_3d", "parking-garage.g2o"),
    ("se_sync_3d", "smallGrid3D.g2o"),
    ("se_sync_3d", "sphere2500.g2o"),
    ("se_sync_3d", "tinyGrid3D.g2o"),
    ("gtsam_pose3", "pose3Localizationexample.txt"),
    ("gtsam_pose3", "pose3example-grid.txt"),
    ("gtsam_pose3", "pose3example-offdiagonal.txt"),
    ("gtsam_pose3", "pose3example.txt"),
    ("rtabmap_pose_graphs", "loop_3it_gps_gt.g2o"),
    ("rtabmap_pose_graphs", "robust_graph_optimization_stereo_gt.g2o"),
    ("rtabmap_pose_graphs", "stereo_20Hz_gt.g2o"),
    ("slambook2", "ch10", "sphere.g2o"),
]

# GTSAM's Pose3 tangent is (omega, rho); g2o's and ours is (rho, omega).
_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


def _count_records(path: Path) -> tuple[int, int]:
    tags = [line.split()[0] for line in path.read_text().splitlines() if line.strip()]
    return tags.count("VERTEX_SE3:QUAT"), tags.count("EDGE_SE3:QUAT")


def _assert_same_graph(a, b, tol=1e-12):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        if x.dtype == bool or np.issubdtype(x.dtype, np.integer):
            np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_allclose(x, y, rtol=tol, atol=tol)


@pytest.mark.parametrize("parts", G2O_FILES, ids=lambda p: p[-1])
def test_round_trip_public_files(parts, tmp_path):
    path = shared_file(*parts)
    graph, ids = read_g2o(path)
    n_vert, n_edge = _count_records(path)
    assert int(num_rooms(graph)) == n_vert == len(ids)
    assert int(num_edges(graph)) == n_edge
    assert graph.node_mask.shape[0] >= n_vert and graph.edges.valid.shape[0] >= n_edge
    assert np.all(np.asarray(graph.poses.log_scale()) == 0.0)
    assert np.all(np.asarray(graph.edges.kind)[:n_edge] == EdgeKind.ODOMETRY)
    out = tmp_path / "out.g2o"
    write_g2o(out, graph, ids)
    graph2, ids2 = read_g2o(out)
    np.testing.assert_array_equal(ids, ids2)
    _assert_same_graph(graph, graph2)
    # Information written back equals the file's information.
    if n_edge:
        si = np.asarray(graph2.edges.sqrt_info[:n_edge])
        si1 = np.asarray(graph.edges.sqrt_info[:n_edge])
        np.testing.assert_allclose(
            np.swapaxes(si, 1, 2) @ si, np.swapaxes(si1, 1, 2) @ si1, rtol=1e-12, atol=1e-9
        )


@pytest.mark.parametrize(
    "parts",
    [
        ("gtsam_pose3", "pose3example-offdiagonal.txt"),
        ("rtabmap_pose_graphs", "stereo_20Hz_gt.g2o"),
        ("se_sync_3d", "tinyGrid3D.g2o"),
    ],
    ids=lambda p: p[-1],
)
def test_matches_gtsam_readg2o(parts):
    gtsam = pytest.importorskip("gtsam")
    path = shared_file(*parts)
    graph, ids = read_g2o(path)
    factors, initial = gtsam.readG2o(str(path), True)
    assert sorted(initial.keys()) == sorted(int(v) for v in ids)
    mats = np.asarray(graph.poses.as_matrix())
    for slot, vid in enumerate(ids):
        np.testing.assert_allclose(
            mats[slot], initial.atPose3(int(vid)).matrix(), atol=1e-6, rtol=0
        )
        np.testing.assert_allclose(
            mats[slot, :3, 3], initial.atPose3(int(vid)).translation(), atol=1e-15
        )
    slot_of = {int(v): k for k, v in enumerate(ids)}
    ei, ej = np.asarray(graph.edges.i), np.asarray(graph.edges.j)
    si = np.asarray(graph.edges.sqrt_info)
    meas = np.asarray(graph.edges.measured.as_matrix())
    assert factors.size() == int(num_edges(graph))
    for k in range(factors.size()):
        f = factors.at(k)
        a, b = f.keys()
        assert (ei[k], ej[k]) == (slot_of[a], slot_of[b])
        omega = (si[k].T @ si[k])[:6, :6]
        info = f.noiseModel().information()
        np.testing.assert_allclose(
            omega[np.ix_(_TO_GTSAM, _TO_GTSAM)], info, rtol=1e-12, atol=1e-9
        )
        np.testing.assert_allclose(meas[k], f.measured().matrix(), atol=1e-6)


def test_offdiagonal_information_kept():
    path = shared_file("gtsam_pose3", "pose3example-offdiagonal.txt")
    graph, _ = read_g2o(path)
    s = np.asarray(graph.edges.sqrt_info[0])
    omega = s.T @ s
    # File: I_12 .. I_16 = 1, I_23 .. I_26 = 2, I_34 .. = 3, I_45, I_46 = 4, I_56 = 5.
    assert omega[0, 1] == pytest.approx(1.0) and omega[1, 0] == pytest.approx(1.0)
    assert omega[4, 5] == pytest.approx(5.0) and omega[2, 5] == pytest.approx(3.0)
    np.testing.assert_allclose(np.diag(omega)[:6], 1e4)
    assert s[6, 6] == 1.0 and np.all(s[6, :6] == 0) and np.all(s[:6, 6] == 0)
    assert np.allclose(np.tril(s, -1), 0.0)


def _write(tmp_path, text, name="g.g2o"):
    p = tmp_path / name
    p.write_text(text)
    return p


V0 = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n"
V1 = "VERTEX_SE3:QUAT 5 1 0 0 0 0 0 1\n"
INFO = " ".join(
    "1" if r == c else "0" for r in range(6) for c in range(r, 6)
)
E01 = f"EDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 {INFO}\n"


def test_noncontiguous_ids_params_fix_and_comments(tmp_path):
    text = "PARAMS_SE3OFFSET 0 0 0 0 0 0 0 1\n# comment\n\n" + V0 + V1 + E01 + "FIX 5\n"
    graph, ids = read_g2o(_write(tmp_path, text))
    assert list(ids) == [0, 5]
    assert int(graph.anchor) == 1
    assert (int(graph.edges.i[0]), int(graph.edges.j[0])) == (0, 1)
    out = tmp_path / "o.g2o"
    write_g2o(out, graph, ids)
    assert "FIX 5" in out.read_text()
    graph2, ids2 = read_g2o(out)
    assert int(graph2.anchor) == 1 and list(ids2) == [0, 5]


def test_vertices_only_and_default_anchor(tmp_path):
    graph, ids = read_g2o(_write(tmp_path, V1 + V0))
    assert list(ids) == [5, 0] and int(num_edges(graph)) == 0 and int(graph.anchor) == 0
    out = tmp_path / "o.g2o"
    write_g2o(out, graph, ids)
    assert "FIX" not in out.read_text()


def test_quaternion_order_xyzw(tmp_path):
    # 90 degrees about z: (qx, qy, qz, qw) = (0, 0, s, s).
    s = float(np.sqrt(0.5))
    graph, _ = read_g2o(_write(tmp_path, f"VERTEX_SE3:QUAT 0 1 2 3 0 0 {s!r} {s!r}\n"))
    np.testing.assert_allclose(
        np.asarray(graph.poses.apply(np.array([1.0, 0.0, 0.0])))[0], [1.0, 3.0, 3.0], atol=1e-12
    )


@pytest.mark.parametrize(
    "text, line, problem",
    [
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 1\n", 1, "needs 8 values"),
        (V0 + "VERTEX_SE3:QUAT 1 0 0 zero 0 0 0 1\n", 2, "not a number"),
        (V0 + "VERTEX_SE3:QUAT 1 0 0 nan 0 0 0 1\n", 2, "not finite"),
        (V0 + "VERTEX_SE3:QUAT 1.5 0 0 0 0 0 0 1\n", 2, "not an integer"),
        (V0 + "VERTEX_SE3:QUAT 0 1 0 0 0 0 0 1\n", 2, "duplicate vertex id 0"),
        (V0 + "VERTEX_SE3:QUAT 1 0 0 0 0 0 0 2\n", 2, "quaternion not unit"),
        (V0 + V1 + f"EDGE_SE3:QUAT 0 7 1 0 0 0 0 0 1 {INFO}\n", 3, "unknown vertex id 7"),
        (V0 + V1 + f"EDGE_SE3:QUAT 5 5 1 0 0 0 0 0 1 {INFO}\n", 3, "to itself"),
        (V0 + V1 + f"EDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 {INFO} 1\n", 3, "needs 30 values"),
        (V0 + V1 + "EDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 " + " ".join(["0"] * 21) + "\n", 3,
         "not positive definite"),
        (V0 + V1 + "EDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 " + INFO.replace("1", "-1", 1) + "\n", 3,
         "not positive definite"),
        (V0 + V1 + f"EDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 {INFO.replace('1', 'inf', 1)}\n", 3,
         "not finite"),
        (V0 + "EDGE_SE2 0 1 0 0 0 1 0 1 0 1\n", 2, "unsupported record"),
        (V0 + "FIX 9\n", 2, "FIX refers to unknown vertex id 9"),
    ],
)
def test_malformed_files(tmp_path, text, line, problem):
    path = _write(tmp_path, text, "bad.g2o")
    with pytest.raises(LexisgError) as info:
        read_g2o(path, information="strict")
    msg = str(info.value)
    assert msg.startswith(f"{path}:{line}: "), msg
    assert problem in msg


def test_empty_and_missing_files(tmp_path):
    with pytest.raises(LexisgError, match="no VERTEX_SE3:QUAT"):
        read_g2o(_write(tmp_path, "# nothing\n"))
    with pytest.raises(LexisgError, match="cannot read"):
        read_g2o(tmp_path / "absent.g2o")


def test_write_refuses_scale_and_bad_ids(tmp_path):
    poses = Sim3(np.array([[1.0, 0, 0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 1, 0, 0, np.log(2.0)]]))
    graph = make_room_graph(poses, [0], [1], Sim3.identity((1,)), np.eye(7))
    with pytest.raises(LexisgError, match=r"poses\[1\]: scale"):
        write_g2o(tmp_path / "s.g2o", graph)
    poses = Sim3(np.array([[1.0, 0, 0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 1, 0, 0, 0]]))
    meas = Sim3(np.array([[1.0, 0, 0, 0, 1, 0, 0, 0.5]]))
    graph = make_room_graph(poses, [0], [1], meas, np.eye(7))
    with pytest.raises(LexisgError, match=r"edges.measured\[0\]: scale"):
        write_g2o(tmp_path / "s.g2o", graph)
    graph = make_room_graph(poses, [0], [1], Sim3.identity((1,)), np.eye(7))
    with pytest.raises(LexisgError, match="id 3 used twice"):
        write_g2o(tmp_path / "s.g2o", graph, np.array([3, 3]))
    with pytest.raises(LexisgError, match="does not cover"):
        write_g2o(tmp_path / "s.g2o", graph, np.array([3]))


def test_write_after_removal_skips_dead_nodes(tmp_path):
    poses = Sim3(np.tile(np.array([1.0, 0, 0, 0, 0, 0, 0, 0]), (3, 1)))
    graph = make_room_graph(poses, [0, 1], [1, 2], Sim3.identity((2,)), np.eye(7))
    graph = remove_rooms(graph, [1])
    out = tmp_path / "r.g2o"
    write_g2o(out, graph, np.array([10, 11, 12]))
    back, ids = read_g2o(out)
    assert list(ids) == [10, 12] and int(num_edges(back)) == 0


# --- the Sim(3) text format ------------------------------------------------------

def _sim3_graph():
    rng = np.random.default_rng(3)
    n = 6
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    poses = np.concatenate([q, rng.normal(size=(n, 3)), rng.uniform(-1, 1, (n, 1))], axis=1)
    qm = rng.normal(size=(5, 4))
    qm /= np.linalg.norm(qm, axis=1, keepdims=True)
    meas = np.concatenate([qm, rng.normal(size=(5, 3)), rng.uniform(-1, 1, (5, 1))], axis=1)
    a = rng.normal(size=(5, 7, 7))
    sqrt_info = np.triu(a) + 5 * np.eye(7)
    kinds = [EdgeKind.TRANSITION] * 4 + [EdgeKind.LOOP_CLOSURE]
    return make_room_graph(
        Sim3(poses), [0, 1, 2, 3, 0], [1, 2, 3, 4, 5], Sim3(meas), sqrt_info, kinds, anchor=2
    )


def test_sim3_text_round_trip(tmp_path):
    graph = _sim3_graph()
    out = tmp_path / "g.sim3"
    write_sim3_graph(out, graph, np.array([10, 3, 7, 8, 20, 1]))
    text = out.read_text()
    assert text.startswith(HEADER + "\n") and "ANCHOR 7" in text and "LOOP_CLOSURE" in text
    back, ids = read_sim3_graph(out)
    assert list(ids) == [10, 3, 7, 8, 20, 1]
    _assert_same_graph(graph, back)
    out2 = tmp_path / "g2.sim3"
    write_sim3_graph(out2, back, ids)
    back2, _ = read_sim3_graph(out2)
    _assert_same_graph(back, back2)
    # Scales survive (unlike g2o, which refuses them).
    assert np.ptp(np.asarray(back.poses.log_scale()[:6])) > 0.1
    with pytest.raises(LexisgError, match="scale"):
        write_g2o(tmp_path / "g.g2o", graph)


def test_sim3_text_after_edits(tmp_path):
    graph = _sim3_graph()
    graph, k = merge_rooms(graph, 1, 4, Sim3.identity())
    graph = add_edge(graph, k, 0, Sim3.identity(), isotropic_sqrt_info(0.1, 0.1, 0.1), 1)
    out = tmp_path / "g.sim3"
    write_sim3_graph(out, graph)
    back, ids = read_sim3_graph(out)
    live = np.flatnonzero(np.asarray(graph.node_mask))
    assert list(ids) == list(live)
    assert int(num_rooms(back)) == 5 and int(num_edges(back)) == int(num_edges(graph))
    np.testing.assert_allclose(
        np.asarray(back.poses.wxyz_xyz_logs[:5]), np.asarray(graph.poses.wxyz_xyz_logs)[live],
        atol=1e-15,
    )


def test_sim3_text_matches_g2o_for_se3(tmp_path):
    path = shared_file("se_sync_3d", "tinyGrid3D.g2o")
    graph, ids = read_g2o(path)
    out = tmp_path / "t.sim3"
    write_sim3_graph(out, graph, ids)
    back, ids2 = read_sim3_graph(out)
    np.testing.assert_array_equal(ids, ids2)
    _assert_same_graph(graph, back)


_VS = "VERTEX_SIM3:QUAT 0 0 0 0 0 0 0 1 1\nVERTEX_SIM3:QUAT 4 1 0 0 0 0 0 1 2\n"
_INFO7 = " ".join("1" if r == c else "0" for r in range(7) for c in range(r, 7))


@pytest.mark.parametrize(
    "text, line, problem",
    [
        ("VERTEX_SIM3:QUAT 0 0 0 0 0 0 0 1 1\n", 1, "expected header"),
        (HEADER + "\nVERTEX_SIM3:QUAT 0 0 0 0 0 0 0 1 0\n", 2, "scale 0.0 is not positive"),
        (HEADER + "\nVERTEX_SIM3:QUAT 0 0 0 0 0 0 0 1 -2\n", 2, "not positive"),
        (HEADER + "\nVERTEX_SIM3:QUAT 0 0 0 0 0 0 0 1\n", 2, "needs 9 values"),
        (HEADER + "\nVERTEX_SIM3:QUAT 0 0 0 0 0.5 0 0 1 1\n", 2, "quaternion not unit"),
        (HEADER + "\n" + _VS + "VERTEX_SIM3:QUAT 4 0 0 0 0 0 0 1 1\n", 4, "duplicate vertex id 4"),
        (HEADER + "\n" + _VS + f"EDGE_SIM3:QUAT 0 4 BRIDGE 0 0 0 0 0 0 1 1 {_INFO7}\n", 4,
         "unknown edge kind"),
        (HEADER + "\n" + _VS + f"EDGE_SIM3:QUAT 0 9 ODOMETRY 0 0 0 0 0 0 1 1 {_INFO7}\n", 4,
         "unknown vertex id 9"),
        (HEADER + "\n" + _VS + f"EDGE_SIM3:QUAT 0 4 ODOMETRY 0 0 0 0 0 0 1 x {_INFO7}\n", 4,
         "not a number"),
        (HEADER + "\n" + _VS + "EDGE_SIM3:QUAT 0 4 ODOMETRY 0 0 0 0 0 0 1 1 "
         + _INFO7.replace("1", "0", 1) + "\n", 4, "not positive definite"),
        (HEADER + "\n" + _VS + "ANCHOR 4\nANCHOR 0\n", 5, "second ANCHOR"),
        (HEADER + "\n" + _VS + "ANCHOR 5\n", 4, "ANCHOR refers to unknown vertex id 5"),
    ],
)
def test_sim3_text_malformed(tmp_path, text, line, problem):
    path = _write(tmp_path, text, "bad.sim3")
    with pytest.raises(LexisgError) as info:
        read_sim3_graph(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}:{line}: "), msg
    assert problem in msg


def test_sim3_text_anchor_and_scale_read(tmp_path):
    graph, ids = read_sim3_graph(_write(tmp_path, HEADER + "\n" + _VS + "ANCHOR 4\n", "ok.sim3"))
    assert list(ids) == [0, 4] and int(graph.anchor) == 1
    np.testing.assert_allclose(np.asarray(graph.poses.scale()[:2]), [1.0, 2.0], rtol=1e-15)


def test_edges_before_vertices(tmp_path):
    graph, ids = read_g2o(_write(tmp_path, E01 + V0 + V1))
    assert list(ids) == [0, 5] and int(num_edges(graph)) == 1
    assert (int(graph.edges.i[0]), int(graph.edges.j[0])) == (0, 1)


def test_edge3_and_vertex3_read_as_gtsam_reads_them(tmp_path):
    gtsam = pytest.importorskip("gtsam")
    info = " ".join(str(v) for v in [11, 1, 2, 3, 4, 5, 12, 6, 7, 8, 9, 13, 10, 11, 12, 14,
                                     13, 14, 15, 15, 16])
    path = _write(tmp_path, "VERTEX3 0 0 0 0 0 0 0\nVERTEX3 1 1 2 3 0.1 0.2 0.3\n"
                  f"EDGE3 0 1 1 0.5 0 -0.2 0.4 1.1 {info}\n", "e3.txt")
    graph, ids = read_g2o(path)
    factors, initial = gtsam.readG2o(str(path), True)
    np.testing.assert_array_equal(ids, [0, 1])
    np.testing.assert_allclose(np.asarray(graph.poses.as_matrix())[1],
                               initial.atPose3(1).matrix(), atol=1e-12)
    f = factors.at(0)
    np.testing.assert_allclose(np.asarray(graph.edges.measured.as_matrix())[0],
                               f.measured().matrix(), atol=1e-12)
    si = np.asarray(graph.edges.sqrt_info)[0]
    omega = (si.T @ si)[:6, :6]
    np.testing.assert_allclose(omega[np.ix_(_TO_GTSAM, _TO_GTSAM)],
                               f.noiseModel().information(), rtol=1e-12, atol=1e-9)


def test_gtsam_sphere2500_txt_without_vertices_loads_with_composed_poses():
    gtsam = pytest.importorskip("gtsam")
    path = Path(gtsam.findExampleDataFile("sphere2500.txt"))
    graph, ids = read_g2o(path)
    factors, _ = gtsam.readG2o(str(path), True)
    assert int(num_rooms(graph)) == 2500 and int(num_edges(graph)) == factors.size() == 4949
    assert int(graph.anchor) == 0 and ids[0] == 0
    # The odometry edges (k, k+1) form the spanning tree: pose k+1 = pose k * Z.
    mats = np.asarray(graph.poses.as_matrix())
    meas = np.asarray(graph.edges.measured.as_matrix())
    ei, ej = np.asarray(graph.edges.i), np.asarray(graph.edges.j)
    k = int(np.flatnonzero((ei == 10) & (ej == 11))[0])
    np.testing.assert_allclose(mats[10] @ meas[k], mats[11], atol=1e-9)
    np.testing.assert_allclose(mats[0], np.eye(4), atol=1e-15)


def _indefinite_file(tmp_path):
    """tinyGrid-sized graph: a 2 x 3 grid of poses whose odd edges store an indefinite
    information matrix (translation-rotation coupling larger than the blocks allow)."""
    rng = np.random.default_rng(4)
    lines, n = [], 6
    for v in range(n):
        lines.append(f"VERTEX_SE3:QUAT {v} {v % 3} {v // 3} 0 0 0 0 1")
    good = np.diag([20.0, 20, 20, 50, 50, 50])
    bad = good.copy()
    bad[[0, 3], [3, 0]] = 40.0  # eigenvalues 35 +- 42.7 in the (tx, rx) plane
    iu = np.triu_indices(6)
    edges = [(0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5)]
    for k, (a, b) in enumerate(edges):
        d = np.array([(b % 3) - (a % 3), b // 3 - a // 3, 0]) + 0.05 * rng.normal(size=3)
        q = np.concatenate([0.03 * rng.normal(size=3), [1.0]])
        q /= np.linalg.norm(q)
        m = bad if k % 2 else good
        lines.append(f"EDGE_SE3:QUAT {a} {b} " + " ".join(f"{x:.9f}" for x in [*d, *q])
                     + " " + " ".join(f"{x:g}" for x in m[iu]))
    return _write(tmp_path, "\n".join(lines) + "\n", "indefinite.g2o")


def test_indefinite_information_is_repaired_with_one_warning(tmp_path):
    from lexisg_jax.io.g2o import sesync_weights

    path = _indefinite_file(tmp_path)
    with pytest.raises(LexisgError, match=r"indefinite.g2o:8: information matrix not positive"):
        read_g2o(path, information="strict")
    with pytest.warns(UserWarning, match="3 of 7 edges") as record:
        graph, _ = read_g2o(path)
    assert len(record) == 1
    si = np.asarray(graph.edges.sqrt_info)[:7, :6, :6]
    omega = si.transpose(0, 2, 1) @ si
    assert np.all(np.linalg.eigvalsh(omega) > 0)
    np.testing.assert_allclose(omega[0], np.diag([20.0, 20, 20, 50, 50, 50]), atol=1e-12)
    # The projection keeps the eigenvectors and positive eigenvalues, raises the negative one.
    lam, vec = np.linalg.eigh(omega[1])
    want = np.sort([35 + np.hypot(15, 40), 20, 20, 50, 50])
    np.testing.assert_allclose(np.sort(lam)[1:], want, rtol=1e-9)
    assert 0 < lam.min() < 1e-3 * lam.max()
    np.testing.assert_allclose(omega[1][[1, 2, 4, 5]][:, [1, 2, 4, 5]], np.diag([20.0, 20, 50, 50]),
                               atol=1e-9)
    with pytest.warns(UserWarning, match="information='isotropic'"):
        iso, _ = read_g2o(path, information="isotropic")
    s2 = np.asarray(iso.edges.sqrt_info)[1, :6, :6]
    tau, kappa = sesync_weights(np.diag([20.0, 20, 20, 50, 50, 50])[None])
    np.testing.assert_allclose([tau[0], kappa[0]], [20.0, 25.0])
    np.testing.assert_allclose(s2.T @ s2, np.diag([20.0] * 3 + [50.0] * 3), rtol=1e-12)
    with pytest.raises(LexisgError, match="information: expected one of"):
        read_g2o(path, information="clip")


def test_repaired_file_solves_to_gtsams_cost_under_the_same_repair(tmp_path):
    gtsam = pytest.importorskip("gtsam")
    from lexisg_jax.optim import OptimizerConfig, optimize

    with pytest.warns(UserWarning):
        graph, ids = read_g2o(_indefinite_file(tmp_path))
    solved, info = optimize(graph, OptimizerConfig(mode="se3"))
    repaired = tmp_path / "repaired.g2o"
    write_g2o(repaired, graph, ids)  # the repaired information, as GTSAM will read it
    factors, initial = gtsam.readG2o(str(repaired), True)
    factors.add(gtsam.NonlinearEqualityPose3(0, initial.atPose3(0)))
    result = gtsam.LevenbergMarquardtOptimizer(factors, initial).optimize()
    assert bool(info.converged)
    np.testing.assert_allclose(float(info.final_cost), factors.error(result), rtol=1e-6)
