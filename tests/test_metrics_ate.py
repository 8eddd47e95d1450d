"""ATE against evo (pip) on public trajectory pairs, plus association, gradients, masks."""

from __future__ import annotations

import copy
import functools

import jax
import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.core.geometry import umeyama_alignment
from evo.core.trajectory import PoseTrajectory3D
from evo.tools import file_interface
from jax import numpy as jnp
from scipy.spatial.transform import Rotation

from lexisg_jax.errors import LexisgError
from lexisg_jax.io.trajectory import Trajectory, read_euroc_csv, read_kitti, read_tum
from lexisg_jax.metrics.ate import associate, ate, ate_from_files, ate_trajectories
from lexisg_jax.sim3 import Sim3

from conftest import shared_file

E = "evo_test_data"
R = "rpg_euroc_V1_02_vislam"
PAIRS = {
    "fr2_desk_ORB": ("tum", (E, "fr2_desk_groundtruth.txt"), (E, "fr2_desk_ORB.txt")),
    "fr1_xyz_rgbdslam": ("tum", (E, "freiburg1_xyz-groundtruth.txt"), (E, "freiburg1_xyz-rgbdslam.txt")),
    "fr1_xyz_drift": ("tum", (E, "freiburg1_xyz-groundtruth.txt"), (E, "freiburg1_xyz-rgbdslam_drift.txt")),
    "fr1_xyz_drift_short": (
        "tum",
        (E, "freiburg1_xyz-groundtruth.txt"),
        (E, "freiburg1_xyz-rgbdslam_drift_short.txt"),
    ),
    "kitti00_ORB": ("kitti", (E, "KITTI_00_gt.txt"), (E, "KITTI_00_ORB.txt")),
    "kitti00_SPTAM": ("kitti", (E, "KITTI_00_gt.txt"), (E, "KITTI_00_SPTAM.txt")),
    "V102_euroc": ("euroc", (E, "V102_groundtruth.csv"), (E, "V102.txt")),
    "slambook2_ch4": (
        "tum",
        ("slambook2", "ch4", "example", "groundtruth.txt"),
        ("slambook2", "ch4", "example", "estimated.txt"),
    ),
    "rpg_V102_est0": ("tum", (R, "stamped_groundtruth.txt"), (R, "stamped_traj_estimate0.txt")),
    "rpg_V102_est1": ("tum", (R, "stamped_groundtruth.txt"), (R, "stamped_traj_estimate1.txt")),
    "rpg_V102_est2": ("tum", (R, "stamped_groundtruth.txt"), (R, "stamped_traj_estimate2.txt")),
}
MODES = ("none", "se3", "sim3")


@functools.lru_cache(maxsize=None)
def _ours(fmt: str, ref: str, est: str) -> tuple[Trajectory, Trajectory]:
    if fmt == "tum":
        return read_tum(ref), read_tum(est)
    if fmt == "kitti":
        return read_kitti(ref), read_kitti(est)
    return read_euroc_csv(ref), read_tum(est)


@functools.lru_cache(maxsize=None)
def _evo_synced(fmt: str, ref: str, est: str):
    if fmt == "tum":
        r, e = file_interface.read_tum_trajectory_file(ref), file_interface.read_tum_trajectory_file(est)
    elif fmt == "kitti":
        return file_interface.read_kitti_poses_file(ref), file_interface.read_kitti_poses_file(est)
    else:
        r = file_interface.read_euroc_csv_trajectory(ref)
        e = file_interface.read_tum_trajectory_file(est)
    return sync.associate_trajectories(r, e)


def _evo_stats(fmt: str, ref: str, est: str, mode: str):
    r, e = _evo_synced(fmt, ref, est)
    e = copy.deepcopy(e)
    scale = 1.0
    if mode != "none":
        _, _, scale = e.align(r, correct_scale=(mode == "sim3"))
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    return ape.get_all_statistics(), ape.error, scale


def _assert_ate_equals_evo(fmt: str, ref_path: str, est_path: str) -> None:
    """Ours against evo on one file pair: association, every statistic, every error, the scale."""
    ref, est = _ours(fmt, ref_path, est_path)
    r_evo, e_evo = _evo_synced(fmt, ref_path, est_path)
    if fmt != "kitti":
        i_ref, i_est = associate(ref.stamps, est.stamps)
        np.testing.assert_array_equal(ref.stamps[i_ref], r_evo.timestamps)
        np.testing.assert_array_equal(est.stamps[i_est], e_evo.timestamps)
    for mode in MODES:
        ours = ate_trajectories(ref, est, alignment=mode)
        stats, errors, scale = _evo_stats(fmt, ref_path, est_path, mode)
        assert int(ours.num_pairs) == errors.shape[0]
        got = ours.statistics()
        for key, want in stats.items():
            assert got[key] == pytest.approx(want, rel=1e-9, abs=0), (mode, key)
        m = int(ours.num_pairs)
        np.testing.assert_allclose(np.asarray(ours.errors)[:m], errors, rtol=1e-9, atol=1e-12)
        assert float(ours.alignment.scale()) == pytest.approx(scale, rel=1e-9)
        assert not np.any(np.asarray(ours.errors)[m:])


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_ate_equals_evo(pair):
    fmt, ref_parts, est_parts = PAIRS[pair]
    _assert_ate_equals_evo(fmt, str(shared_file(*ref_parts)), str(shared_file(*est_parts)))


def _write_generated_pair(folder, fmt: str, seed: int) -> tuple[str, str]:
    """A smooth ground-truth walk and a drifting, noisy, scaled, rotated estimate of it,
    on its own time stamps (offset, jittered, with gaps, so association matters)."""
    rng = np.random.default_rng(seed)
    n = 400
    t = np.linspace(0.0, 40.0, n)
    xyz = np.column_stack([3 * np.sin(t / 7), 2 * np.cos(t / 5), 0.3 * np.sin(t / 3)])
    rot = Rotation.from_rotvec(np.column_stack([0.1 * np.sin(t / 4), 0.2 * np.cos(t / 6), t / 9]))
    g = Rotation.from_rotvec(rng.normal(size=3))
    drift = np.cumsum(rng.normal(scale=0.004, size=(n, 3)), axis=0)
    est_xyz = 1.7 * g.apply(xyz + drift) + rng.normal(size=3)
    est_rot = g * rot * Rotation.from_rotvec(rng.normal(scale=0.01, size=(n, 3)))
    keep = np.sort(rng.choice(n, size=300, replace=False))
    est_t = t[keep] + rng.uniform(-0.004, 0.004, size=keep.size)
    ref_path, est_path = folder / f"ref_{fmt}_{seed}.txt", folder / f"est_{fmt}_{seed}.txt"
    if fmt == "kitti":  # no stamps: pose k against pose k
        for path, p, r in ((ref_path, xyz, rot), (est_path, est_xyz, est_rot)):
            m = np.concatenate([r.as_matrix(), p[:, :, None]], axis=2).reshape(len(p), 12)
            np.savetxt(path, m, fmt="%.12e")
        return str(ref_path), str(est_path)
    est_rows = np.column_stack([est_t, est_xyz[keep], est_rot[keep].as_quat()])  # xyzw
    np.savetxt(est_path, est_rows, fmt="%.9f")
    if fmt == "tum":
        np.savetxt(ref_path, np.column_stack([t, xyz, rot.as_quat()]), fmt="%.9f")
    else:  # EuRoC ground truth: ns stamps, p, q as wxyz, then velocity and biases
        q = rot.as_quat()[:, [3, 0, 1, 2]]
        rows = np.column_stack([np.round(t * 1e9).astype(np.int64), xyz, q, np.zeros((n, 9))])
        header = "#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z, v_x, v_y, v_z, b_w_x, b_w_y, b_w_z, b_a_x, b_a_y, b_a_z"
        lines = [header] + [",".join([str(int(r[0]))] + [f"{v:.9f}" for v in r[1:]]) for r in rows]
        ref_path.write_text("\n".join(lines) + "\n")
    return str(ref_path), str(est_path)


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
@pytest.mark.parametrize("seed", [0, 1])
def test_ate_equals_evo_on_generated_trajectories(tmp_path, fmt, seed):
    """evo parity that needs no downloaded file: evo reads the same generated files."""
    ref_path, est_path = _write_generated_pair(tmp_path, fmt, seed)
    _assert_ate_equals_evo(fmt, ref_path, est_path)
    if fmt != "kitti":  # association really dropped and matched poses
        ref, est = _ours(fmt, ref_path, est_path)
        assert 250 < int(ate_trajectories(ref, est, alignment="sim3").num_pairs) <= 300


def test_published_values():
    fr2 = ate_from_files(
        shared_file(E, "fr2_desk_groundtruth.txt"), shared_file(E, "fr2_desk_ORB.txt"), "tum", "se3"
    )
    assert round(float(fr2.rmse), 6) == 0.008119  # evo doc/performance.md
    assert int(fr2.num_pairs) == 2174
    kitti = ate_from_files(
        shared_file(E, "KITTI_00_gt.txt"), shared_file(E, "KITTI_00_ORB.txt"), "kitti", "se3"
    )
    assert f"{float(kitti.rmse):.8g}" == "1.3034497"  # evo res_files/orb_ape.zip


# --- association against evo's own function --------------------------------------


def _evo_assoc(stamps_ref, stamps_est, max_diff, offset):
    def traj(stamps):
        n = len(stamps)
        xyz = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])
        return PoseTrajectory3D(xyz, np.tile([1.0, 0, 0, 0], (n, 1)), np.asarray(stamps, float))

    r, e = sync.associate_trajectories(traj(stamps_ref), traj(stamps_est), max_diff=max_diff, offset_2=offset)
    return r.positions_xyz[:, 0].astype(int), e.positions_xyz[:, 0].astype(int)


@pytest.mark.parametrize("case", range(12))
def test_association_matches_evo(case):
    rng = np.random.default_rng(case)
    n_ref, n_est = [(30, 50), (50, 30), (40, 40)][case % 3]
    step = 0.01 if case % 2 else 0.03
    ref = np.round(np.cumsum(rng.uniform(0.5, 1.5, n_ref)) * step, 3)
    est = np.round(np.cumsum(rng.uniform(0.5, 1.5, n_est)) * step, 3)
    if case >= 6:  # exact ties: estimate stamps half-way between reference stamps
        est = np.round(0.5 * (ref[:-1] + ref[1:])[: n_est], 4)
    if case in (4, 5):  # unsorted stamps: evo falls back to a linear search
        rng.shuffle(est)
        rng.shuffle(ref)
    offset = [0.0, 0.004, -0.007][case % 3]
    for max_diff in (0.002, 0.01, 0.02):
        try:
            want = _evo_assoc(ref, est, max_diff, offset)
        except sync.SyncException:
            with pytest.raises(LexisgError, match="no matching timestamps"):
                associate(ref, est, max_diff, offset)
            continue
        got = associate(ref, est, max_diff, offset)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_tie_goes_to_the_earlier_stamp():
    # Two reference stamps equally far from the single estimate stamp.
    i_ref, i_est = associate(np.array([0.0, 1.0, 2.0]), np.array([1.5]), max_diff=0.6)
    assert i_ref.tolist() == [1] and i_est.tolist() == [0]


def test_untimed_trajectories_need_equal_lengths():
    q = np.tile([1.0, 0, 0, 0], (4, 1))
    a = Trajectory.from_arrays(None, np.random.default_rng(0).normal(size=(4, 3)), q)
    b = Trajectory.from_arrays(None, np.zeros((3, 3)), q[:3])
    with pytest.raises(LexisgError, match="equal lengths, got 4 .* and 3"):
        ate_trajectories(a, b)
    assert float(ate_trajectories(a, a, "none").rmse) == 0.0


def test_degenerate_alignment_and_bad_arguments_raise():
    q = np.tile([1.0, 0, 0, 0], (5, 1))
    ref = Trajectory.from_arrays(np.arange(5.0), np.random.default_rng(1).normal(size=(5, 3)), q)
    same_point = Trajectory.from_arrays(np.arange(5.0), np.ones((5, 3)), q)
    with pytest.raises(LexisgError, match="degenerate sim3 alignment"):
        ate_trajectories(ref, same_point, "sim3")
    with pytest.raises(LexisgError, match="alignment: must be one of"):
        ate(np.zeros((3, 3)), np.zeros((3, 3)), alignment="se2")
    with pytest.raises(LexisgError, match="positions must be"):
        ate(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(LexisgError, match="fmt: must be"):
        ate_from_files("a", "b", fmt="bag")


# --- the differentiable core --------------------------------------------------------


M = 64  # one shape for all the core tests: one compilation


def _random_pair(seed: int, m: int = M) -> tuple[Sim3, Sim3]:
    """Reference poses and an estimate = a Sim(3)-moved, noisy copy (numpy-built)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ref_t = rng.uniform(-2, 2, size=(m, 3))
    rot = Rotation.random(random_state=seed).as_matrix()
    est_t = 0.7 * ref_t @ rot.T + np.array([0.3, -1.0, 2.0]) + 0.05 * rng.normal(size=(m, 3))
    zeros = np.zeros((m, 1))
    ref = Sim3(wxyz_xyz_logs=jnp.asarray(np.concatenate([q, ref_t, zeros], axis=1)))
    est = Sim3(wxyz_xyz_logs=jnp.asarray(np.concatenate([q, est_t, zeros], axis=1)))
    return ref, est


def test_gradient_matches_finite_differences():
    ref, est = _random_pair(3)

    @jax.jit
    def f(tau, mode):
        moved = est @ Sim3.exp(tau)
        return jax.lax.switch(
            mode, [lambda: ate(ref, moved, a).rmse for a in MODES]
        )

    grad_f = jax.jit(jax.grad(f))
    tau0 = 0.01 * jax.random.normal(jax.random.PRNGKey(7), (M, 7))
    rng = np.random.default_rng(0)
    for mode in range(3):
        grad = np.asarray(grad_f(tau0, mode))
        assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
        for _ in range(5):
            i, j = int(rng.integers(M)), int(rng.integers(7))
            h = 1e-6
            fd = (f(tau0.at[i, j].add(h), mode) - f(tau0.at[i, j].add(-h), mode)) / (2 * h)
            assert grad[i, j] == pytest.approx(float(fd), rel=1e-5, abs=1e-9), (MODES[mode], i, j)


def test_gradient_is_finite_at_zero_error():
    ref, _ = _random_pair(4)
    g = jax.grad(lambda p: ate(ref, p, "se3").rmse)(ref.translation())
    assert np.all(np.isfinite(np.asarray(g)))


def test_padding_mask_against_evo_umeyama():
    ref, est = _random_pair(5)
    m = 37
    ref_p = np.asarray(ref.translation()).copy()
    est_p = np.asarray(est.translation()).copy()
    ref_p[m:] = 1e3
    est_p[m:] = -1e3
    padded = ate(ref_p, est_p, "sim3", mask=np.arange(M) < m)
    r, t, c = umeyama_alignment(est_p[:m].T, ref_p[:m].T, True)
    err = np.linalg.norm(c * est_p[:m] @ r.T + t - ref_p[:m], axis=1)
    want = {
        "rmse": np.sqrt(np.mean(err**2)), "mean": err.mean(), "median": np.median(err),
        "std": err.std(), "min": err.min(), "max": err.max(), "sse": np.sum(err**2),
    }
    for key, value in want.items():
        assert padded.statistics()[key] == pytest.approx(value, rel=1e-10), key
    assert int(padded.num_pairs) == m
    assert float(padded.alignment.scale()) == pytest.approx(c, rel=1e-12)


def test_median_and_std_follow_numpy_on_odd_and_even_counts():
    est = np.zeros((M, 3))
    est[:, 0] = np.arange(1.0, M + 1)[::-1] ** 1.5
    for m in (7, 8):
        r = ate(np.zeros((M, 3)), est, "none", mask=np.arange(M) < m)
        e = est[:m, 0]
        assert float(r.median) == pytest.approx(np.median(e), rel=1e-14)
        assert float(r.std) == pytest.approx(np.std(e), rel=1e-14)
        assert float(r.min) == pytest.approx(e.min()) and float(r.max) == pytest.approx(e.max())


def test_float32_works():
    ref, est = _random_pair(6)
    r64 = ate(ref, est, "sim3")
    r32 = ate(ref.translation().astype(jnp.float32), est.translation().astype(jnp.float32), "sim3")
    assert r32.rmse.dtype == jnp.float32
    assert float(r32.rmse) == pytest.approx(float(r64.rmse), rel=1e-4)
