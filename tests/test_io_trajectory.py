"""TUM / KITTI / EuRoC trajectory files: values as evo reads them, lossless writing,
and malformed files named by file and line."""

from __future__ import annotations

import numpy as np
import pytest
from evo.tools import file_interface

from lexisg_jax.errors import LexisgError
from lexisg_jax.io.trajectory import (
    Trajectory,
    read_euroc_csv,
    read_kitti,
    read_trajectory,
    read_tum,
    write_kitti,
    write_tum,
)

from conftest import shared_file

TUM_FILES = [
    ("evo_test_data", "fr2_desk_groundtruth.txt"),
    ("evo_test_data", "fr2_desk_ORB.txt"),
    ("evo_test_data", "freiburg1_xyz-groundtruth.txt"),
    ("evo_test_data", "freiburg1_xyz-rgbdslam.txt"),
    ("evo_test_data", "freiburg1_xyz-rgbdslam_drift.txt"),
    ("evo_test_data", "freiburg1_xyz-rgbdslam_drift_short.txt"),
    ("evo_test_data", "V102.txt"),
    ("slambook2", "ch4", "example", "groundtruth.txt"),
    ("slambook2", "ch4", "example", "estimated.txt"),
    ("rpg_euroc_V1_02_vislam", "stamped_groundtruth.txt"),
    ("rpg_euroc_V1_02_vislam", "stamped_traj_estimate0.txt"),
]
KITTI_FILES = ["KITTI_00_gt.txt", "KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt"]


def _params(traj: Trajectory) -> np.ndarray:
    return np.asarray(traj.poses.wxyz_xyz_logs)


@pytest.mark.parametrize("parts", TUM_FILES, ids=lambda p: p[-1])
def test_tum_matches_evo_and_round_trips_bit_for_bit(parts, tmp_path):
    path = shared_file(*parts)
    traj = read_tum(path)
    ref = file_interface.read_tum_trajectory_file(str(path))
    assert len(traj) == ref.num_poses
    np.testing.assert_array_equal(traj.stamps, ref.timestamps)
    np.testing.assert_array_equal(traj.positions, ref.positions_xyz)
    np.testing.assert_array_equal(_params(traj)[:, :4], ref.orientations_quat_wxyz)
    assert np.all(_params(traj)[:, 7] == 0.0)
    out = tmp_path / "out.txt"
    write_tum(out, traj)
    again = read_tum(out)
    np.testing.assert_array_equal(again.stamps, traj.stamps)
    np.testing.assert_array_equal(_params(again), _params(traj))
    # evo reads what we write (one comment line, 8 columns).
    assert file_interface.read_tum_trajectory_file(str(out)).num_poses == len(traj)


def test_tum_write_is_lossless_for_arbitrary_doubles(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    traj = Trajectory.from_arrays(
        stamps=1.6e9 + np.cumsum(rng.uniform(1e-3, 0.1, n)),
        positions=rng.normal(scale=1e3, size=(n, 3)) * rng.uniform(1e-12, 1, (n, 1)),
        quat_wxyz=q,
    )
    write_tum(tmp_path / "a.txt", traj)
    back = read_tum(tmp_path / "a.txt")
    np.testing.assert_array_equal(back.stamps, traj.stamps)
    np.testing.assert_array_equal(_params(back), _params(traj))
    write_tum(tmp_path / "b.txt", back)
    assert (tmp_path / "a.txt").read_text() == (tmp_path / "b.txt").read_text()


@pytest.mark.parametrize("name", KITTI_FILES)
def test_kitti_matches_evo_and_round_trips(name, tmp_path):
    path = shared_file("evo_test_data", name)
    traj = read_kitti(path)
    ref = file_interface.read_kitti_poses_file(str(path))
    assert traj.stamps is None and len(traj) == ref.num_poses
    np.testing.assert_array_equal(traj.positions, ref.positions_xyz)
    mats = np.asarray(traj.poses.as_matrix())
    np.testing.assert_allclose(mats[:, :3, :3], np.asarray(ref.poses_se3)[:, :3, :3], atol=5e-7)
    write_kitti(tmp_path / "k.txt", traj)
    back = read_kitti(tmp_path / "k.txt")
    np.testing.assert_array_equal(back.positions, traj.positions)
    np.testing.assert_allclose(
        np.asarray(back.poses.as_matrix()), mats, rtol=0, atol=1e-12
    )


def test_euroc_csv_matches_evo():
    path = shared_file("evo_test_data", "V102_groundtruth.csv")
    traj = read_euroc_csv(path)
    ref = file_interface.read_euroc_csv_trajectory(str(path))
    np.testing.assert_array_equal(traj.stamps, ref.timestamps)
    np.testing.assert_array_equal(traj.positions, ref.positions_xyz)
    np.testing.assert_array_equal(_params(traj)[:, :4], ref.orientations_quat_wxyz)
    assert read_trajectory(path, "euroc").name == "V102_groundtruth.csv"


def test_comments_and_blank_lines_are_skipped(tmp_path):
    f = tmp_path / "c.txt"
    f.write_text(
        "# timestamp tx ty tz qx qy qz qw\n\n"
        "1.0 1 2 3 0 0 0 1  # trailing comment\n"
        "   \n"
        "2.5\t4 5 6 0 0 1 0\n"
    )
    t = read_tum(f)
    np.testing.assert_array_equal(t.stamps, [1.0, 2.5])
    np.testing.assert_array_equal(t.positions, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(_params(t)[:, :4], [[1, 0, 0, 0], [0, 0, 0, 1]])


BAD_TUM = [
    ("1 2 3 4 5 6 7\n", "expected 8 values"),
    ("1 2 3 4 0 0 0 1 9\n", "expected 8 values"),
    ("1 2 x 4 0 0 0 1\n", "not a number"),
    ("1 2 nan 4 0 0 0 1\n", "not finite"),
    ("1 2 3 4 0 0 0 2\n", "quaternion norm"),
    ("1 2 3 4 0 0 0 0\n", "quaternion norm"),
    ("# only a comment\n", "no poses"),
]


@pytest.mark.parametrize("body,problem", BAD_TUM)
def test_malformed_tum_names_file_and_line(tmp_path, body, problem):
    f = tmp_path / "bad.txt"
    good = "0.5 0 0 0 0 0 0 1\n"
    f.write_text("# header\n" + good + body if "no poses" not in problem else body)
    with pytest.raises(LexisgError) as e:
        read_tum(f)
    line = 1 if "no poses" in problem else 3
    assert f"bad.txt:{line}:" in str(e.value)
    assert problem in str(e.value)


def test_malformed_kitti_and_euroc(tmp_path):
    k = tmp_path / "k.txt"
    k.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(LexisgError, match=r"k\.txt:2: expected 12 values"):
        read_kitti(k)
    k.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(LexisgError, match=r"k\.txt:2: 3x3 block is not a rotation"):
        read_kitti(k)
    k.write_text("1 0 0 0 0 1 0 0 0 0 -1 0\n")  # a reflection
    with pytest.raises(LexisgError, match=r"k\.txt:1: 3x3 block is not a rotation"):
        read_kitti(k)
    e = tmp_path / "gt.csv"
    e.write_text("#timestamp,x,y,z,qw,qx,qy,qz\n1403715524907143168,1,2,3,1,0,0,0\n14,1,2,3,1,0\n")
    with pytest.raises(LexisgError, match=r"gt\.csv:3: expected at least 8"):
        read_euroc_csv(e)
    with pytest.raises(LexisgError, match=r"missing\.txt: cannot read"):
        read_tum(tmp_path / "missing.txt")
    with pytest.raises(LexisgError, match="unknown trajectory format"):
        read_trajectory(e, "bag")


def test_write_refuses_what_the_format_cannot_hold(tmp_path):
    traj = Trajectory.from_arrays(
        [0.0, 1.0], np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), log_scale=[0.0, 0.1]
    )
    with pytest.raises(LexisgError, match=r"poses\[1\]: scale .* TUM"):
        write_tum(tmp_path / "s.txt", traj)
    with pytest.raises(LexisgError, match=r"poses\[1\]: scale .* KITTI"):
        write_kitti(tmp_path / "s.txt", traj)
    untimed = Trajectory.from_arrays(None, np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)))
    with pytest.raises(LexisgError, match="TUM needs timestamps"):
        write_tum(tmp_path / "u.txt", untimed)
    with pytest.raises(LexisgError, match="does not match"):
        Trajectory.from_arrays([0.0], np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)))
