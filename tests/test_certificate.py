"""SE-Sync's optimality certificate (``lexisg_jax.certify``): certified global optima,
uncertified local minima, and the objective against an independent dense construction."""

from __future__ import annotations

import dataclasses

import jaxlie
import numpy as np
import pytest
from jax import numpy as jnp

import lexisg_jax
from conftest import shared_file
from lexisg_jax.errors import LexisgError
from lexisg_jax.graph import make_room_graph
from lexisg_jax.optim import OptimizerConfig, optimize
from lexisg_jax.sim3 import Sim3

SE3 = OptimizerConfig(mode="se3")


def _params(rot, t):
    q = np.asarray(jaxlie.SO3.from_matrix(jnp.asarray(rot)).wxyz)
    return np.concatenate([q, t, np.zeros(q.shape[:-1] + (1,))], -1)


def _ring(n=12, radius=5.0, noise=0.0, seed=0):
    """A loop of ``n`` poses turning 2 pi / n about z per edge, its truth and a start
    with every rotation the identity: LM from there stays at winding number 0, a local
    minimum where every edge carries a 2 pi / n rotation error."""
    rng = np.random.default_rng(seed)
    ang = 2 * np.pi * np.arange(n) / n
    rot = np.asarray(jaxlie.SO3.from_z_radians(jnp.asarray(ang)).as_matrix())
    t = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)], -1)
    i = np.arange(n)
    j = (i + 1) % n
    rz = np.einsum("eba,ebc->eac", rot[i], rot[j])
    tz = np.einsum("eba,eb->ea", rot[i], t[j] - t[i])
    if noise:
        rz = rz @ np.asarray(jaxlie.SO3.exp(jnp.asarray(rng.normal(0, noise, (n, 3)))).as_matrix())
        tz = tz + rng.normal(0, noise, (n, 3))
    info = np.diag([10.0, 10.0, 10.0, 30.0, 30.0, 30.0, 1.0]) ** 0.5

    def graph(poses):
        return make_room_graph(Sim3(jnp.asarray(poses)), i, j, Sim3(jnp.asarray(_params(rz, tz))),
                               info)

    return graph(_params(rot, t)), graph(_params(np.broadcast_to(np.eye(3), (n, 3, 3)), t))


def _dense_q(graph):
    """SE-Sync's ``Q = L(G^rho) + Sigma - V^T L(W^tau)^+ V`` built from its definitions
    (numpy, pseudo-inverse), independent of the module's block-sparse ``M``."""
    ed = graph.edges
    valid = np.asarray(ed.valid)
    i, j = np.asarray(ed.i)[valid], np.asarray(ed.j)[valid]
    z = np.asarray(ed.measured.as_matrix())[valid]
    rz, tz = z[:, :3, :3], z[:, :3, 3]
    s = np.asarray(ed.sqrt_info)[valid][:, :6, :6]
    omega = np.einsum("eki,ekj->eij", s, s)
    tau = 3.0 / np.trace(np.linalg.inv(omega[:, :3, :3]), axis1=1, axis2=2)
    kappa = 3.0 / (2.0 * np.trace(np.linalg.inv(omega[:, 3:, 3:]), axis1=1, axis2=2))
    n = int(np.asarray(graph.node_mask).sum())
    lrho, sigma = np.zeros((3 * n, 3 * n)), np.zeros((3 * n, 3 * n))
    ltau, v = np.zeros((n, n)), np.zeros((n, 3 * n))
    for a, b, r, t, ta, ka in zip(i, j, rz, tz, tau, kappa):
        bi, bj = slice(3 * a, 3 * a + 3), slice(3 * b, 3 * b + 3)
        lrho[bi, bi] += ka * np.eye(3)
        lrho[bj, bj] += ka * np.eye(3)
        lrho[bi, bj] -= ka * r
        lrho[bj, bi] -= ka * r.T
        ltau[a, a] += ta
        ltau[b, b] += ta
        ltau[a, b] -= ta
        ltau[b, a] -= ta
        v[a, bi] += ta * t
        v[b, bi] -= ta * t
        sigma[bi, bi] += ta * np.outer(t, t)
    return lrho + sigma - v.T @ np.linalg.pinv(ltau) @ v


def _stacked_rotations(graph):
    rot = np.asarray(graph.poses.as_matrix())[np.asarray(graph.node_mask), :3, :3]
    return np.concatenate(list(rot), axis=1)  # (3, 3n)


def test_ring_optimum_is_certified_and_its_winding_local_minimum_is_not():
    truth, _ = _ring(noise=0.02)
    _, start = _ring(noise=0.0)
    # The truth is in the global basin; with exact measurements identity rotations
    # (winding number 0) are a critical point of f by the ring's symmetry, a local
    # minimum of every local method.
    ok, bad = lexisg_jax.certify(truth), lexisg_jax.certify(start)
    assert bool(ok.certified) and float(ok.eigengap) > 100 * float(ok.eta)
    assert abs(float(ok.min_eigenvalue)) <= float(ok.eta)
    assert float(ok.rotation_change) < 0.1 and bool(ok.critical) and bool(bad.critical)
    assert not bool(bad.certified)
    assert float(bad.min_eigenvalue) < -1e3 * float(bad.eta)
    assert float(bad.objective) > 100 * float(ok.objective)
    assert int(bad.refinement_steps) <= 1


@pytest.mark.slow  # three LM programs compile (~1 min on the shared 2-core VM)
def test_lm_stuck_at_the_winding_minimum_is_not_certified_and_chordal_is():
    truth, start = _ring(noise=0.02)
    good, _ = optimize(truth, SE3)
    stuck, info = optimize(start, SE3)
    assert bool(info.converged)
    ok, bad = lexisg_jax.certify(truth, good), lexisg_jax.certify(start, stuck)
    assert bool(ok.certified) and not bool(bad.certified)
    assert float(bad.cost) == pytest.approx(float(info.final_cost), rel=1e-9)
    chordal, _ = optimize(start, OptimizerConfig(mode="se3", init="chordal"))
    again = lexisg_jax.certify(start, chordal)
    assert bool(again.certified)
    assert float(again.objective) == pytest.approx(float(ok.objective), rel=1e-8)


def test_objective_and_certificate_matrix_equal_a_dense_numpy_construction():
    # Noisy: SE-Sync's f at the solution's rotations, translations eliminated.
    truth, start = _ring(noise=0.02)
    solved = start  # any poses: f at their rotations, translations eliminated
    q = _dense_q(truth)
    r = _stacked_rotations(solved)
    c = lexisg_jax.certify(truth, solved)
    assert float(c.objective_at_solution) == pytest.approx(np.trace(q @ r.T @ r), rel=1e-9)
    assert float(c.objective) <= float(c.objective_at_solution) * (1 + 1e-12)
    # Noise-free: the truth is a critical point of f (f = 0); S = Q - SymBlockDiag(R^T R Q).
    exact, _ = _ring(noise=0.0)
    q = _dense_q(exact)
    r = _stacked_rotations(exact)
    lam = np.zeros_like(q)
    rrq = r.T @ r @ q
    for k in range(0, q.shape[0], 3):
        blk = rrq[k:k + 3, k:k + 3]
        lam[k:k + 3, k:k + 3] = 0.5 * (blk + blk.T)
    evals = np.linalg.eigvalsh(q - lam)
    c = lexisg_jax.certify(exact)
    assert float(c.objective) == pytest.approx(0.0, abs=1e-18)
    np.testing.assert_allclose(evals[:3], 0.0, atol=1e-9)  # S R^T = 0
    assert float(c.eigengap) == pytest.approx(evals[3], rel=1e-8)
    assert bool(c.certified)


@pytest.mark.slow  # the sparse path's plans and LOBPCG programs compile (~20 s)
def test_lobpcg_path_agrees_with_the_dense_one():
    truth, start = _ring(noise=0.02)
    for g in (truth, optimize(start, SE3)[0]):
        dense = lexisg_jax.certify(truth, g, method="dense")
        sparse = lexisg_jax.certify(truth, g, method="lobpcg")
        assert bool(dense.certified) == bool(sparse.certified)
        assert float(sparse.eigengap) == pytest.approx(float(dense.eigengap), rel=1e-6)


def test_certify_refuses_sim3_edges_and_disconnected_graphs():
    truth, _ = _ring()
    meas = np.asarray(truth.edges.measured.wxyz_xyz_logs).copy()
    meas[3, 7] = 0.1
    scaled = dataclasses.replace(truth, edges=dataclasses.replace(
        truth.edges, measured=Sim3(jnp.asarray(meas))))
    with pytest.raises(LexisgError, match=r"graph.edges.measured\[3\]: certify is for SE\(3\)"):
        lexisg_jax.certify(scaled)
    valid = np.asarray(truth.edges.valid).copy()
    valid[[2, 7]] = False
    cut = dataclasses.replace(truth, edges=dataclasses.replace(truth.edges,
                                                               valid=jnp.asarray(valid)))
    with pytest.raises(LexisgError, match="2 connected components"):
        lexisg_jax.certify(cut)


@pytest.mark.slow  # 2,500 poses: LM, Gauss-Newton on f, sparse Cholesky and LOBPCG (minutes)
def test_sphere2500_solution_is_certified_at_the_published_optimum():
    from lexisg_jax.io.g2o import read_g2o

    graph, _ = read_g2o(shared_file("se_sync_3d", "sphere2500.g2o"))
    # From the file's vertices LM reaches the optimum's basin (GTSAM does too).
    solved, info = optimize(graph, SE3)
    c = lexisg_jax.certify(graph, solved)
    assert bool(info.converged) and bool(c.certified)
    assert float(c.eigengap) > 0.0
    assert float(c.objective) == pytest.approx(1.687e3, abs=0.5)  # SE-Sync, IJRR Table 2


@pytest.mark.slow  # one LM program and the certificate's compile (~30 s on the shared VM)
def test_cli_optimize_chordal_certify_prints_the_certificate(capsys, tmp_path):
    import re

    from lexisg_jax.cli import EXIT_OK, main
    from lexisg_jax.io.g2o import write_g2o

    _, start = _ring(noise=0.02)
    src = tmp_path / "ring.g2o"
    write_g2o(src, start)
    out = tmp_path / "solved.g2o"
    assert main(["optimize", str(src), "--init", "chordal", "--certify", "--out", str(out)]) == EXIT_OK
    text = capsys.readouterr().out
    m = re.search(r"certificate: certified global optimum \(min eigenvalue ([0-9.e+-]+), off the "
                  r"null space ([0-9.e+-]+), .*SE-Sync objective ([0-9.e+-]+)", text)
    assert m, text
    assert float(m.group(2)) > 0
    want = lexisg_jax.certify(_ring(noise=0.02)[0])
    assert float(m.group(3)) == pytest.approx(float(want.objective), rel=1e-6)


def test_cli_certify_computes_one_certificate_per_solve(capsys, tmp_path, monkeypatch):
    # An uncertified answer on a graph whose Q fits densely: its staircase bound comes
    # with the one certificate, not from a second certify of the same solve.
    import lexisg_jax.optim as optim
    from lexisg_jax.cli import EXIT_OK, main
    from lexisg_jax.optim import Certificate
    from lexisg_jax.io.g2o import write_g2o

    _, start = _ring(noise=0.02)
    src = tmp_path / "ring.g2o"
    write_g2o(src, start)
    calls = []
    fields = {f.name: jnp.asarray(0.0) for f in dataclasses.fields(Certificate)}
    fields.update(certified=jnp.asarray(False), sdp_certified=jnp.asarray(True),
                  sdp_rank=jnp.asarray(4), lower_bound=jnp.asarray(38.25))
    fake = Certificate(**fields)
    monkeypatch.setattr(optim, "certify", lambda g, s, **kw: calls.append(kw) or fake)
    assert main(["optimize", str(src), "--certify", "--out", str(tmp_path / "o.g2o")]) == EXIT_OK
    assert calls == [{"bound": "staircase"}]
    text = capsys.readouterr().out
    assert "NOT certified" in text
    assert ("lower bound on the global optimum of the SE-Sync objective 38.25 (SDP value by "
            "the Riemannian staircase at rank 4, the SDP optimum)") in text


def test_staircase_of_a_certified_answer_stops_at_rank_3_before_it_starts(monkeypatch):
    from lexisg_jax.optim import relaxation

    truth, _ = _ring(noise=0.02)
    dual = lexisg_jax.certify(truth)
    monkeypatch.setattr(relaxation, "staircase", lambda *a, **k: pytest.fail("staircase ran"))
    stair = lexisg_jax.certify(truth, bound="staircase")
    assert bool(stair.certified) and bool(stair.sdp_certified) and int(stair.sdp_rank) == 3
    assert float(stair.sdp_value) == float(stair.objective) == float(dual.objective)
    assert float(stair.lower_bound) == float(dual.lower_bound)


@pytest.mark.slow  # jax.hessian's compile: 174 s at load 20 (the ring test beside it 102 s)
def test_newton_blocks_of_the_refinement_equal_the_hessian_of_f():
    # The refinement's Newton step: Gauss-Newton's blocks plus the residual-curvature
    # term, against jax.hessian of f(R Exp(w), t + dt) / 2 at a noisy ring.
    import jax

    from lexisg_jax.optim import certificate as c
    from lexisg_jax.optim import sesync_refinement as gn

    truth, _ = _ring(n=5, noise=0.3)
    d = c._problem(truth, truth.poses.wxyz_xyz_logs)
    data = c._Edges(i=jnp.asarray(d.i), j=jnp.asarray(d.j), anchor=jnp.asarray(d.anchor),
                    rz=jnp.asarray(d.rz), tz=jnp.asarray(d.tz), tau=jnp.asarray(d.tau),
                    kappa=jnp.asarray(d.kappa))
    rot, trans, n = jnp.asarray(d.rot), jnp.asarray(d.trans), d.n

    def half_f(x):
        x = x.reshape(n, 6)
        r = rot @ jax.vmap(lambda w: jaxlie.SO3.exp(w).as_matrix())(x[:, 3:])
        return 0.5 * gn.sesync_objective(r, trans + x[:, :3], data)

    h = np.asarray(jax.hessian(half_f)(jnp.zeros(6 * n))).reshape(n, 6, n, 6)
    diag, _, g = gn._gn_system(rot, trans, data)
    newton = np.asarray(diag.at[:, 3:, 3:].add(gn._second_order_blocks(rot, trans, data)))
    blocks = np.stack([h[k, :, k, :] for k in range(n)])
    assert np.abs(blocks - np.asarray(diag)).max() > 1.0  # Gauss-Newton alone is off
    np.testing.assert_allclose(newton, blocks, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(half_f)(jnp.zeros(6 * n))).reshape(n, 6),
                               atol=1e-10)


def test_dual_bound_is_below_the_certified_optimum_and_equals_it_where_certified():
    truth, start = _ring(noise=0.02)
    ok, bad = lexisg_jax.certify(truth), lexisg_jax.certify(truth, start)
    f_star = float(ok.objective)  # certified: the global optimum of f
    assert float(ok.lower_bound) == pytest.approx(f_star, rel=1e-9)
    assert float(ok.lower_bound) <= f_star
    assert float(bad.lower_bound) <= f_star < float(bad.objective)
    n = 12
    dual = float(bad.objective) + 3 * n * float(bad.min_eigenvalue)
    assert dual < 0.0 and float(bad.lower_bound) == 0.0  # f >= 0: Q is positive semidefinite
    assert np.isinf(float(bad.gap))
    near = lexisg_jax.certify(*_ring(noise=1.2, seed=1))  # not certified, positive bound
    assert not bool(near.certified) and 0.0 < float(near.lower_bound) < float(near.objective)
    assert float(near.lower_bound) == pytest.approx(
        float(near.objective) + 3 * n * float(near.min_eigenvalue), rel=1e-12)
    assert float(near.gap) * float(near.lower_bound) == pytest.approx(
        float(near.objective_at_solution) - float(near.lower_bound), rel=1e-12)
    assert np.isnan(float(ok.sdp_value)) and int(ok.sdp_rank) == 0


@pytest.mark.slow  # the staircase's trust-region program compiles (~8 s on the shared VM)
def test_staircase_reaches_the_certified_optimum_from_a_local_minimum(monkeypatch):
    # Tight: the truth's basin is certified; from the winding minimum (not certified)
    # the staircase climbs in rank and ends at the same value, the SDP optimum.
    from lexisg_jax.optim import relaxation

    truth, start = _ring(noise=0.02)
    ok = lexisg_jax.certify(truth)
    dual = lexisg_jax.certify(truth, start)
    eighs = []
    real = relaxation._min_eig
    monkeypatch.setattr(relaxation, "_min_eig", lambda q, y: eighs.append(1) or real(q, y))
    stair = lexisg_jax.certify(truth, start, bound="staircase")
    # rank 3 starts at the verified (critical) point: the certificate's eigenpair is used
    assert len(eighs) == int(stair.sdp_rank) - 3
    assert bool(ok.certified) and not bool(stair.certified)
    assert float(ok.lower_bound) == pytest.approx(float(ok.objective), rel=1e-9)
    assert float(ok.lower_bound) <= float(ok.objective)
    assert bool(stair.sdp_certified) and int(stair.sdp_rank) > 3
    assert float(stair.sdp_value) == pytest.approx(float(ok.objective), rel=1e-8)
    assert float(stair.lower_bound) == pytest.approx(float(ok.objective), rel=1e-8)
    assert float(dual.lower_bound) < float(stair.lower_bound)  # the dual bound is weaker
    assert float(stair.gap) == pytest.approx(
        (float(stair.objective_at_solution) - float(stair.lower_bound)) / float(stair.lower_bound))


@pytest.mark.slow  # the staircase's trust-region program compiles (~8 s on the shared VM)
def test_where_the_relaxation_is_not_tight_the_bound_is_below_every_critical_point():
    # A ring with 0.8 rad of rotation noise per axis: two distinct critical points of f,
    # neither certified; the SDP value (staircase on an independent numpy Q) lies below
    # both, and its certificate at the last rank holds.
    from lexisg_jax.optim import relaxation

    truth, start = _ring(noise=0.8, seed=1)
    found = [lexisg_jax.certify(truth, g) for g in (truth, start)]
    assert all(bool(c.critical) and not bool(c.certified) for c in found)
    fs = [float(c.objective) for c in found]
    assert abs(fs[0] - fs[1]) > 1.0
    q = _dense_q(truth)
    rot = np.asarray(start.poses.as_matrix())[np.asarray(start.node_mask), :3, :3]
    eta = float(found[0].eta)
    sdp = relaxation.staircase(jnp.asarray(q), jnp.asarray(rot), eta, 1e-8)
    y = np.asarray(sdp.y)
    n = rot.shape[0]
    blocks = y.reshape(y.shape[0], n, 3).transpose(1, 0, 2)
    np.testing.assert_allclose(np.einsum("npa,npb->nab", blocks, blocks),
                               np.broadcast_to(np.eye(3), (n, 3, 3)), atol=1e-10)
    assert np.abs(y[sdp.rank:]).max() == 0.0 and sdp.rank > 3
    z = y.T @ y
    assert sdp.value == pytest.approx(np.trace(q @ z), rel=1e-10)
    lam = np.zeros_like(q)
    for k in range(0, 3 * n, 3):
        blk = (z @ q)[k:k + 3, k:k + 3]
        lam[k:k + 3, k:k + 3] = 0.5 * (blk + blk.T)
    lmin = np.linalg.eigvalsh(q - lam)[0]
    assert sdp.certified and lmin >= -eta
    assert sdp.bound == pytest.approx(sdp.value + 3 * n * min(0.0, lmin), rel=1e-9)
    for c in found:  # dual bound <= staircase bound < every critical point's f
        assert float(c.lower_bound) <= sdp.bound
        assert sdp.bound < float(c.objective) * (1 - 1e-3)
    stair = lexisg_jax.certify(truth, start, bound="staircase")
    assert float(stair.lower_bound) == pytest.approx(sdp.bound, rel=1e-7)


def test_certify_names_the_field_of_an_invalid_bound_request():
    truth, _ = _ring()
    with pytest.raises(LexisgError, match=r"bound: expected 'dual' or 'staircase'"):
        lexisg_jax.certify(truth, bound="sdp")
    with pytest.raises(LexisgError, match=r"max_rank: expected an integer of at least 4"):
        lexisg_jax.certify(truth, bound="staircase", max_rank=3)
    with pytest.raises(LexisgError, match=r"bound: 'staircase' forms Q densely"):
        lexisg_jax.certify(truth, bound="staircase", method="lobpcg")


@pytest.mark.slow  # one LM program, the certificate's and the staircase's compile (~1 min)
def test_cli_certify_prints_the_proven_bound_where_not_certified(capsys, tmp_path):
    import re

    from lexisg_jax.cli import EXIT_OK, main
    from lexisg_jax.io.g2o import write_g2o

    truth, start = _ring(noise=1.2, seed=1)  # the relaxation is not tight here
    src = tmp_path / "ring.g2o"
    write_g2o(src, start)
    assert main(["optimize", str(src), "--init", "chordal", "--certify",
                 "--out", str(tmp_path / "solved.g2o")]) == EXIT_OK
    text = capsys.readouterr().out
    assert "NOT certified" in text
    m = re.search(r"proven lower bound on the global optimum of the SE-Sync objective "
                  r"([0-9.e+-]+) \(SDP value by the Riemannian staircase at rank (\d+), .*\); "
                  r"the solution's objective is ([0-9.e+-]+) relative above it", text)
    assert m, text
    want = lexisg_jax.certify(truth, bound="staircase")
    assert bool(want.sdp_certified)
    assert float(m.group(1)) == pytest.approx(float(want.lower_bound), rel=1e-6)
    assert float(m.group(3)) > 0
