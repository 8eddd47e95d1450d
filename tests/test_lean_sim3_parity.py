"""The optimiser's component-wise Sim(3) (``lexisg_jax.optim.lean_sim3``) is the same group
as the public :class:`lexisg_jax.sim3.Sim3`: exp, log, compose, inverse, apply and their
derivatives agree to rounding, in float64 and float32, from the identity to large angles
and log-scales."""

from __future__ import annotations

import jax
import numpy as onp
import pytest
from jax import numpy as jnp

from lexisg_jax.optim import lean_sim3 as L
from lexisg_jax.sim3 import Sim3

#: (absolute tolerance on values, on first derivatives) per dtype. float32 rounding of an
#: exp/log chain with ``|sigma| <= 2`` (scales up to e^2) stays within a few 1e-6.
TOL = {jnp.float64: (1e-11, 1e-9), jnp.float32: (3e-5, 3e-4)}


def _tangents(dtype, n: int = 64) -> jax.Array:
    """Tangents from near the identity to large angles and log-scales, in ``dtype``."""
    key = jax.random.PRNGKey(3)
    rows = []
    for k, scale in enumerate((1e-7, 1e-3, 0.3, 1.0)):
        x = jax.random.normal(jax.random.fold_in(key, k), (n, 7), jnp.float64) * scale
        x = x.at[: n // 2, 3:6].multiply(0.01)  # small angles with large translation / scale
        rows.append(x)
    x = jnp.concatenate(rows)
    # Rotation angles up to 2.8 rad (log is defined up to pi) and |sigma| <= 2.
    om = x[:, 3:6]
    norm = jnp.linalg.norm(om, axis=1, keepdims=True)
    om = jnp.where(norm > 2.8, om * 2.8 / norm, om)
    x = x.at[:, 3:6].set(om).at[:, 6].set(jnp.clip(x[:, 6], -2.0, 2.0))
    return x.astype(dtype)


def _lean_apply(p, v):
    q, t, s = L.from_params(p)
    return jnp.exp(s) * (L.rotation_matrix(q) @ v) + jnp.stack(t)


def _lean(p):
    return L.from_params(p)


def _case(dtype):
    xi = _tangents(dtype)
    a = Sim3.exp(xi)
    b = Sim3.exp(xi[::-1] * 0.7)
    pts = (jax.random.normal(jax.random.PRNGKey(5), (xi.shape[0], 3), jnp.float64) * 3.0).astype(dtype)
    return dtype, xi, a, b, pts


def _close(got, want, atol, what):
    got, want = onp.asarray(got), onp.asarray(want)
    assert got.dtype == want.dtype, (what, got.dtype, want.dtype)
    scale = onp.maximum(1.0, onp.abs(want))
    err = onp.max(onp.abs(got - want) / scale)
    assert err <= atol, f"{what}: max relative error {err:.3g} > {atol:.1g}"


# These compile large programs (5-30 s each on a shared 2-core VM) and run with -m slow; the
# default run keeps tests/test_optimize.py::test_lean_sim3_matches_sim3 (float64 exp, log and
# compose-inverse values).
@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32], ids=["float64", "float32"])
def test_values_match(dtype):
    dtype, xi, a, b, pts = _case(dtype)
    tol = TOL[dtype][0]

    @jax.jit
    def lean(xi, pa, pb, v):
        exp = jax.vmap(lambda d: L.to_params(L.exp_params(d)))(xi)
        log = jax.vmap(lambda p: L.log_vector(_lean(p)))(pa)
        comp = jax.vmap(lambda p, q: L.to_params(L.compose(_lean(p), _lean(q))))(pa, pb)
        inv = jax.vmap(lambda p: L.to_params(L.inverse(_lean(p))))(pa)
        app = jax.vmap(_lean_apply)(pa, v)
        return exp, log, comp, inv, app

    @jax.jit
    def ref(xi, pa, pb, v):
        a, b = Sim3(pa), Sim3(pb)
        return Sim3.exp(xi).wxyz_xyz_logs, a.log(), (a @ b).wxyz_xyz_logs, a.inverse().wxyz_xyz_logs, a.apply(v)

    got = lean(xi, a.wxyz_xyz_logs, b.wxyz_xyz_logs, pts)
    want = ref(xi, a.wxyz_xyz_logs, b.wxyz_xyz_logs, pts)
    for name, g, w in zip(("exp", "log", "compose", "inverse", "apply"), got, want):
        assert g.dtype == dtype, name
        _close(g, w, tol, name)
    # log(exp(xi)) returns xi through both implementations (a check that could fail on its own).
    _close(got[1], xi, 50 * tol, "log(exp(xi))")


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32], ids=["float64", "float32"])
def test_jacobians_match(dtype):
    """Forward- and reverse-mode derivatives through each implementation agree: exp and log
    (w.r.t. tangent / parameters), the relative-pose residual ``log(inv(a exp(da)) b exp(db))``
    w.r.t. both perturbations (the optimiser's edge residual), and apply w.r.t. pose and point."""
    dtype, xi, a, b, pts = _case(dtype)
    tol = TOL[dtype][1]
    zero = jnp.zeros(7, dtype)

    def lean_resid(pa, pb, da, db):
        ea, eb = L.exp_params(da), L.exp_params(db)
        left = L.compose(_lean(pa), ea)
        right = L.compose(_lean(pb), eb)
        return L.log_vector(L.compose(L.inverse(left), right))

    def ref_resid(pa, pb, da, db):
        left = Sim3(pa) @ Sim3.exp(da)
        right = Sim3(pb) @ Sim3.exp(db)
        return (left.inverse() @ right).log()

    def lean_apply_d(p, d, v):
        return _lean_apply(L.to_params(L.compose(_lean(p), L.exp_params(d))), v)

    def ref_apply_d(p, d, v):
        return (Sim3(p) @ Sim3.exp(d)).apply(v)

    def jacs(resid, exp_p, log_v, app):
        def one(x, pa, pb, v):
            return (
                jax.jacfwd(exp_p)(x),
                jax.jacfwd(log_v)(pa),
                jax.jacfwd(resid, argnums=(2, 3))(pa, pb, zero, zero),
                jax.jacrev(resid, argnums=(2, 3))(pa, pb, 0.1 * x, -0.1 * x),
                jax.jacfwd(app, argnums=(1, 2))(pa, zero, v),
            )

        return jax.jit(jax.vmap(one))

    lean = jacs(
        lean_resid, lambda x: L.to_params(L.exp_params(x)), lambda p: L.log_vector(_lean(p)), lean_apply_d
    )
    ref = jacs(ref_resid, lambda x: Sim3.exp(x).wxyz_xyz_logs, lambda p: Sim3(p).log(), ref_apply_d)
    args = (xi, a.wxyz_xyz_logs, b.wxyz_xyz_logs, pts)
    got, want = lean(*args), ref(*args)
    names = ("d exp / d xi", "d log / d params", "d resid / d (da, db) at 0", "d resid (reverse mode)", "d apply")
    for name, g, w in zip(names, got, want):
        for gk, wk in zip(jax.tree.leaves(g), jax.tree.leaves(w)):
            assert onp.isfinite(onp.asarray(gk)).all(), name
            _close(gk, wk, tol, name)
    # At the identity perturbation the residual's Jacobian w.r.t. db is Sim3.jlog of a^-1 b.
    jl = (a.inverse() @ b).jlog()
    _close(got[2][1], jl, tol, "d resid / d db == jlog")


def test_lean_sim3_stays_private_to_the_optimiser():
    """Only :mod:`lexisg_jax.optim` imports the component-wise form; everything else uses Sim3."""
    import ast
    from pathlib import Path

    import lexisg_jax

    root = Path(lexisg_jax.__file__).resolve().parent
    users = set()
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            if any(n.split(".")[-1] == "lean_sim3" for n in names):
                users.add(path.relative_to(root).as_posix())
    assert users, "the walk found no user of lean_sim3 (the optimiser's residuals use it)"
    assert all(u.startswith("optim/") for u in users), sorted(users)
    assert "lean_sim3" not in getattr(lexisg_jax, "__all__", [])
