"""Transition edges (eq. 2) and their robust Sim(3) fusion."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxlie import SO3

from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import PairEstimate
from lexisg_jax.sim3 import Sim3
from lexisg_jax.rooms.transition_edges import (
    EdgeFusionParams,
    boundary_pairs,
    estimate_transition_edge,
    fuse_sim3,
    pair_room_transforms,
)

FI, FJ = 12, 10
M = 16  # pairs in most tests (one shape: one compilation of the functions below)


def _take(x: Sim3, idx) -> Sim3:
    return jax.tree.map(lambda a: a[idx], x)


@partial(jax.jit, static_argnums=(1,))
def _scene(seed, num_pairs: int = M):
    """Two rooms with camera-to-room poses, the true T_ri_rj and exact pair poses."""
    k = jax.random.split(jax.random.PRNGKey(seed), 5)
    poses_i = Sim3.sample_uniform(k[0], (FI,))
    poses_j = Sim3.sample_uniform(k[1], (FJ,))
    truth = Sim3.from_rotation_translation_log_scale(
        SO3.sample_uniform(k[2]), jnp.array([2.0, -1.0, 0.5]), 0.3
    )
    p = jax.random.randint(k[3], (num_pairs,), 0, FI)
    q = jax.random.randint(k[4], (num_pairs,), 0, FJ)
    # T_pq = T_ri_p^-1 T_ri_rj T_rj_q (pose of q in p's camera).
    t_pq = _take(poses_i, p).inverse() @ truth @ _take(poses_j, q)
    return poses_i, poses_j, truth, p, q, t_pq


def _perturb(t: Sim3, noise: jax.Array) -> Sim3:
    """``t @ D(noise)`` with ``D`` from (translation, rotation vector, log-scale)."""
    d = Sim3.from_rotation_translation_log_scale(SO3.exp(noise[..., 3:6]), noise[..., :3], noise[..., 6])
    return t @ d


_perturb_jit = jax.jit(_perturb)


def _pairs(t_pq: Sim3, valid=None) -> PairEstimate:
    m = t_pq.wxyz_xyz_logs.shape[0]
    return PairEstimate(
        T_pq=t_pq,
        confidence=jnp.ones((m,), t_pq.wxyz_xyz_logs.dtype),
        valid=jnp.ones((m,), bool) if valid is None else jnp.asarray(valid),
    )


def _param_error(a: Sim3, b: Sim3) -> float:
    """Largest parameter difference (quaternion sign aligned), in numpy."""
    x, y = np.asarray(a.wxyz_xyz_logs, np.float64), np.asarray(b.wxyz_xyz_logs, np.float64)
    x, y = np.broadcast_arrays(x, y)
    sign = np.where(np.sum(x[..., :4] * y[..., :4], -1, keepdims=True) < 0, -1.0, 1.0)
    x = np.concatenate([x[..., :4] * sign, x[..., 4:]], -1)
    return float(np.abs(x - y).max())


def _errors(est: Sim3, truth: Sim3):
    """Rotation error (deg), relative translation error, relative scale error (numpy)."""
    qa, qb = np.asarray(est.wxyz_xyz_logs[:4]), np.asarray(truth.wxyz_xyz_logs[:4])
    qa, qb = qa / np.linalg.norm(qa), qb / np.linalg.norm(qb)
    # Relative rotation conj(qa) * qb; its angle 2 atan2(|v|, |w|) (well conditioned).
    w = qa[0] * qb[0] + qa[1:] @ qb[1:]
    v = qa[0] * qb[1:] - qb[0] * qa[1:] - np.cross(qa[1:], qb[1:])
    rot = 2.0 * np.arctan2(np.linalg.norm(v), abs(w))
    ta, tb = np.asarray(est.wxyz_xyz_logs[4:7]), np.asarray(truth.wxyz_xyz_logs[4:7])
    trans = float(np.linalg.norm(ta - tb) / np.linalg.norm(tb))
    scale = abs(float(np.exp(est.wxyz_xyz_logs[7] - truth.wxyz_xyz_logs[7])) - 1.0)
    return np.degrees(rot), trans, scale


def test_exact_pairs_give_the_exact_edge():
    poses_i, poses_j, truth, p, q, t_pq = _scene(0)
    edge = estimate_transition_edge(poses_i, poses_j, p, q, _pairs(t_pq))
    assert _param_error(edge.measured, truth) < 1e-10
    assert bool(edge.valid) and int(edge.inlier_count) == M and not bool(edge.outliers.any())
    # The floor keeps the information finite: S = diag(1 / sigma_floor) up to round-off.
    np.testing.assert_allclose(edge.sqrt_info, np.eye(7) / 0.01, rtol=1e-6, atol=1e-6)
    assert float(jnp.abs(edge.residuals).max()) < 1e-10 and float(edge.spread.max()) < 1e-10
    # Every per-pair estimate equals the truth too (eq. 2 itself).
    per_pair = jax.jit(pair_room_transforms)(poses_i, poses_j, p, q, t_pq)
    assert _param_error(per_pair, truth) < 1e-10


@pytest.mark.parametrize("loss", ["huber", "tukey"])
def test_thirty_percent_outliers_are_flagged_and_ignored(loss):
    m = 64
    poses_i, poses_j, truth, p, q, t_pq = _scene(1, m)
    k = jax.random.split(jax.random.PRNGKey(11), 3)
    sig = jnp.array([0.01, 0.01, 0.01, 0.004, 0.004, 0.004, 0.003])
    noisy = _perturb_jit(t_pq, jax.random.normal(k[0], (m, 7)) * sig)
    is_out = np.zeros(m, bool)
    is_out[np.random.default_rng(0).choice(m, int(round(0.3 * m)), replace=False)] = True
    junk = Sim3.from_rotation_translation_log_scale(
        SO3.sample_uniform(k[1], (m,)),
        jax.random.uniform(k[2], (m, 3), minval=-5, maxval=5),
        jax.random.uniform(k[2], (m,), minval=-1, maxval=1),
    )
    meas = Sim3(jnp.where(is_out[:, None], junk.wxyz_xyz_logs, noisy.wxyz_xyz_logs))
    edge = estimate_transition_edge(poses_i, poses_j, p, q, _pairs(meas), EdgeFusionParams(loss=loss))
    rot_deg, trans, scale = _errors(edge.measured, truth)
    assert rot_deg < 1.0 and trans < 0.02 and scale < 0.01, (rot_deg, trans, scale)
    assert bool(edge.valid)
    flagged = np.asarray(edge.outliers)
    assert flagged[is_out].all()  # every outlier flagged
    assert flagged[~is_out].mean() < 0.05  # and few inliers lost
    assert int(edge.inlier_count) == int((~flagged).sum())
    # Covariance reflects the inlier spread (not the outliers), floor included.
    c = np.asarray(edge.covariance)
    np.testing.assert_allclose(np.asarray(edge.sqrt_info).T @ np.asarray(edge.sqrt_info), np.linalg.inv(c), rtol=1e-8)
    assert np.all(np.diag(c) < 10 * 0.01**2 + 0.01**2 * 10)
    # The spread is the unfloored part of the covariance, well below the validity limits.
    np.testing.assert_allclose(np.asarray(edge.spread) ** 2, np.diag(c) - 0.01**2, rtol=1e-6, atol=1e-15)
    assert bool(edge.consistent) and float(edge.spread.max()) < 0.1


def test_fused_edge_is_differentiable_wrt_pair_measurements():
    """Gradient of a loss on the fused edge (measurement and sqrt_info) w.r.t. the pair
    measurements T_pq agrees with central finite differences along random directions."""
    poses_i, poses_j, truth, p, q, t_pq = _scene(2)
    rng = np.random.default_rng(7)
    wm = jnp.asarray(rng.normal(size=8))
    ws = jnp.asarray(np.triu(rng.normal(size=(7, 7))))

    def loss(noise):
        edge = estimate_transition_edge(poses_i, poses_j, p, q, _pairs(_perturb(t_pq, noise)))
        return jnp.sum(wm * edge.measured.wxyz_xyz_logs) + 1e-3 * jnp.sum(ws * edge.sqrt_info)

    vg = jax.jit(jax.value_and_grad(loss))
    # Noise-free pairs (all residuals zero, MAD at its floor): still a finite gradient,
    # and the edge follows the pairs (each moves the mean by ~1/M).
    _, g_exact = vg(jnp.zeros((M, 7)))
    assert bool(jnp.all(jnp.isfinite(g_exact))) and float(jnp.abs(g_exact).max()) > 0
    noise0 = jnp.asarray(0.01 * rng.normal(size=(M, 7)))
    _, g = vg(noise0)
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).max()) > 0
    eps = 1e-6
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=(M, 7)))
        fd = (vg(noise0 + eps * v)[0] - vg(noise0 - eps * v)[0]) / (2 * eps)
        np.testing.assert_allclose(float(jnp.sum(g * v)), float(fd), rtol=1e-4, atol=1e-7)


def test_pairs_that_disagree_give_an_invalid_edge():
    """Pairs that are all garbage fuse to *something* with plenty of MAD "inliers"; the
    spread limits are what make the edge invalid (the loop-closure rejection)."""
    poses_i, poses_j, truth, p, q, t_pq = _scene(6)
    junk = Sim3.sample_uniform(jax.random.PRNGKey(3), (M,))
    edge = estimate_transition_edge(poses_i, poses_j, p, q, _pairs(junk))
    assert int(edge.inlier_count) >= 3  # the robust scale alone accepts them
    assert not bool(edge.consistent) and not bool(edge.valid)
    # Small noise passes; the same noise fails once the rotation limit is below it.
    sig = jnp.array([0.01, 0.01, 0.01, 0.02, 0.02, 0.02, 0.005])
    noisy = _pairs(_perturb_jit(t_pq, jax.random.normal(jax.random.PRNGKey(8), (M, 7)) * sig))
    ok = estimate_transition_edge(poses_i, poses_j, p, q, noisy)
    assert bool(ok.valid) and bool(ok.consistent)
    assert float(ok.spread[3:6].max()) > 0.002
    tight = estimate_transition_edge(
        poses_i, poses_j, p, q, noisy, EdgeFusionParams(max_rotation_spread=0.002)
    )
    assert not bool(tight.valid) and int(tight.inlier_count) == int(ok.inlier_count)


def test_invalid_pairs_are_ignored_even_if_nan_and_jit_vmap_work():
    poses_i, poses_j, truth, p, q, t_pq = _scene(3)
    params = t_pq.wxyz_xyz_logs.at[5].set(jnp.nan).at[6].set(0.3)
    valid = jnp.ones(M, bool).at[5].set(False).at[6].set(False)
    edge = estimate_transition_edge(poses_i, poses_j, p, q, _pairs(Sim3(params), valid))
    assert _param_error(edge.measured, truth) < 1e-10
    assert int(edge.inlier_count) == M - 2 and not bool(edge.inliers[5]) and not bool(edge.outliers[5])
    assert edge.inliers.shape == (M,) and edge.residuals.shape == (M, 7)
    # Under jit and vmap (two edges of the same size, one with the invalid pairs): the
    # same results as the eager calls.
    stacked = jnp.stack([t_pq.wxyz_xyz_logs, params])
    masks = jnp.stack([jnp.ones(M, bool), valid])
    out = jax.jit(jax.vmap(lambda s, v: estimate_transition_edge(poses_i, poses_j, p, q, _pairs(Sim3(s), v))))(
        stacked, masks
    )
    np.testing.assert_allclose(out.measured.wxyz_xyz_logs[1], edge.measured.wxyz_xyz_logs, atol=1e-12)
    np.testing.assert_array_equal(out.inliers[1], edge.inliers)
    assert _param_error(Sim3(out.measured.wxyz_xyz_logs[0]), truth) < 1e-10
    # fuse_sim3 directly: the same edge from the per-pair estimates.
    direct = fuse_sim3(jax.jit(pair_room_transforms)(poses_i, poses_j, p, q, Sim3(params)), valid)
    np.testing.assert_allclose(direct.measured.wxyz_xyz_logs, edge.measured.wxyz_xyz_logs, atol=1e-12)


def test_too_few_inliers_is_invalid_and_float32_works():
    poses_i, poses_j, truth, p, q, t_pq = _scene(4)
    few = _pairs(t_pq, jnp.arange(M) < 2)
    assert not bool(estimate_transition_edge(poses_i, poses_j, p, q, few).valid)
    f32 = lambda x: Sim3(x.wxyz_xyz_logs.astype(jnp.float32))  # noqa: E731
    edge = estimate_transition_edge(f32(poses_i), f32(poses_j), p, q, _pairs(f32(t_pq)))
    assert edge.measured.wxyz_xyz_logs.dtype == jnp.float32
    rot_deg, trans, scale = _errors(Sim3(edge.measured.wxyz_xyz_logs.astype(jnp.float64)), truth)
    assert bool(edge.valid) and rot_deg < 1e-3 and trans < 1e-4 and scale < 1e-4


def test_boundary_pairs():
    p, q = boundary_pairs(10, 8, 3, 2)
    np.testing.assert_array_equal(p, [7, 7, 8, 8, 9, 9])
    np.testing.assert_array_equal(q, [0, 1, 0, 1, 0, 1])
    with pytest.raises(LexisgError, match="count_j: empty room"):
        boundary_pairs(3, 0, 1, 1)


def test_bad_inputs_raise():
    poses_i, poses_j, truth, p, q, t_pq = _scene(5)
    pairs = _pairs(t_pq)
    with pytest.raises(LexisgError, match=r"p_idx\[2\]: frame 12 outside room i \(frames 0..11\)"):
        estimate_transition_edge(poses_i, poses_j, p.at[2].set(FI), q, pairs)
    with pytest.raises(LexisgError, match=r"q_idx\[0\]: frame -1 outside room j"):
        estimate_transition_edge(poses_i, poses_j, p, q.at[0].set(-1), pairs)
    with pytest.raises(LexisgError, match=r"p_idx: no transition pair"):
        estimate_transition_edge(poses_i, poses_j, p[:0], q[:0], _pairs(Sim3(t_pq.wxyz_xyz_logs[:0])))
    with pytest.raises(LexisgError, match=rf"{M} p indices, {M - 1} q indices"):
        estimate_transition_edge(poses_i, poses_j, p, q[:-1], pairs)
    with pytest.raises(LexisgError, match=r"PairEstimate.T_pq\[1\]: not finite"):
        estimate_transition_edge(poses_i, poses_j, p, q, _pairs(Sim3(t_pq.wxyz_xyz_logs.at[1, 4].set(jnp.nan))))
    with pytest.raises(LexisgError, match=r"poses_j\[3\]: not finite"):
        estimate_transition_edge(poses_i, Sim3(poses_j.wxyz_xyz_logs.at[3].set(jnp.nan)), p, q, pairs)
    with pytest.raises(LexisgError, match=r"params.loss"):
        fuse_sim3(t_pq, params=EdgeFusionParams(loss="cauchy"))
