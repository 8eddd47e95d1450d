"""Starting poses for Levenberg-Marquardt: odometry, chordal relaxation, spanning tree.

``"odometry"``
    The graph's own poses (what the caller or the file gives).
``"chordal"``
    Martinec & Pajdla (CVPR 2007); Carlone, Tron, Daniilidis & Dellaert (ICRA 2015).
    With SE-Sync's isotropic weights of each edge's information ``Omega`` (translation
    block first), ``tau = 3 / tr(Omega_tt^-1)`` and ``kappa = 3 / (2 tr(Omega_RR^-1))``:

    1. rotations: minimise ``sum kappa ||R_j - R_i R~_ij||_F^2`` over unconstrained
       3x3 matrices with the anchor's rotation fixed (a linear least-squares problem,
       the same 3x3-block Laplacian-like matrix for the three rows of every ``R``),
       then project each onto SO(3) by SVD, ``U diag(1, 1, det(U V^T)) V^T``; then
       (``rotation_steps``, default 1) Gauss-Newton steps on the rotation-only cost
       ``sum kappa |Log(R~_ij^T R_i^T R_j)|^2``, each kept where it lowers that cost.
       The relaxation's rotations are biased under large rotation noise; one step
       moves them most of the way to the rotation-only optimum, and LM from there
       needs fewer of its (larger) steps: on the smallGrid3D structure with 0.36 and
       0.5 rad of rotation noise, 5 and 6 LM steps instead of 6 and 11;
    2. Sim(3) only: log-scales by ``sum w (sigma_j - sigma_i - sigma~_ij)^2`` with
       ``w`` the scale information, the anchor's fixed (SE(3): scales kept);
    3. translations: ``sum tau ||t_j - t_i - s_i R_i t~_ij||^2`` with the anchor's fixed.
``"spanning_tree"``
    Compose the measurements outward from the anchor along a breadth-first spanning
    tree of the valid edges (one vectorised pass per tree depth, in a ``while_loop``).

All three are traceable (``jit``/``vmap``). The linear solves are dense Cholesky,
or the sparse supernodal Cholesky of :mod:`sparse_cholesky` when a plan of the
structure with 3x3 blocks is given (what :func:`~lexisg_jax.optim.optimize` makes for
graphs above ``dense_max_dof`` when the structure is on the host). The anchor and
padded nodes keep their input poses.
"""

from __future__ import annotations

import jax
import jaxlie
from jax import numpy as jnp

from ..graph import RoomPoseGraph
from . import sparse_cholesky

__all__ = ["INITIALISATIONS", "initial_params", "chordal_params", "spanning_tree_params",
           "isotropic_weights"]

INITIALISATIONS = ("odometry", "chordal", "spanning_tree")


def isotropic_weights(sqrt_info: jax.Array) -> tuple[jax.Array, jax.Array]:
    """SE-Sync's ``(tau, kappa)`` ``(E,)`` from ``(E, 7, 7)`` square-root information."""
    omega = jnp.einsum("eki,ekj->eij", sqrt_info[:, :6, :6], sqrt_info[:, :6, :6])
    tr_t = jnp.trace(jnp.linalg.inv(omega[:, :3, :3]), axis1=-2, axis2=-1)
    tr_r = jnp.trace(jnp.linalg.inv(omega[:, 3:, 3:]), axis1=-2, axis2=-1)
    return 3.0 / tr_t, 3.0 / (2.0 * tr_r)


def _fixed(graph: RoomPoseGraph) -> jax.Array:
    n = graph.node_mask.shape[0]
    return ~graph.node_mask | (jnp.arange(n) == graph.anchor)


def _solve_blocks(graph, hii, hjj, hij, known, lin, plan=None):
    """Minimise the quadratic with per-edge 3x3 blocks ``hii``, ``hjj``, ``hij`` and
    linear terms ``lin`` ``(K, N, 3)`` (gradient at zero) over the free nodes, the
    fixed nodes held at ``known`` ``(K, N, 3)``; returns ``(K, N, 3)``."""
    ed = graph.edges
    n = graph.node_mask.shape[0]
    fixed = _fixed(graph)
    free = ~fixed
    w = ed.valid.astype(hij.dtype)[:, None, None]
    hii, hjj, hij = hii * w, hjj * w, hij * w
    diag = jax.ops.segment_sum(hii, ed.i, n) + jax.ops.segment_sum(hjj, ed.j, n)
    # Terms of the fixed nodes move to the right-hand side: rhs = -g - H_fc x_c.
    xk = jnp.where(fixed[None, :, None], known, 0.0)
    hx = (jnp.einsum("nab,knb->kna", diag, xk)
          + jax.vmap(lambda x: jax.ops.segment_sum(jnp.einsum("eab,eb->ea", hij, x[ed.j]), ed.i, n)
                     + jax.ops.segment_sum(jnp.einsum("eba,eb->ea", hij, x[ed.i]), ed.j, n))(xk))
    rhs = jnp.where(free[None, :, None], -lin - hx, 0.0)
    eye = jnp.eye(3, dtype=hij.dtype)
    diag = jnp.where(free[:, None, None], diag, eye)
    if plan is not None:
        fac = sparse_cholesky.factor(plan, diag, hij)
        x = jax.vmap(lambda r: sparse_cholesky.solve(plan, fac, r))(rhs)
    else:
        fe = (free[ed.i] & free[ed.j]).astype(hij.dtype)[:, None, None]
        h = jnp.zeros((n, 3, n, 3), hij.dtype)
        h = h.at[jnp.arange(n), :, jnp.arange(n), :].add(diag)
        h = h.at[ed.i, :, ed.j, :].add(hij * fe)
        h = h.at[ed.j, :, ed.i, :].add(jnp.swapaxes(hij * fe, -1, -2))
        h = h.reshape(3 * n, 3 * n)
        c = jnp.linalg.cholesky(h)
        x = jax.vmap(lambda r: jax.scipy.linalg.cho_solve((c, True), r.reshape(-1)))(rhs)
        x = x.reshape(rhs.shape)
    return jnp.where(fixed[None, :, None], known, x)


def _project_so3(m: jax.Array) -> jax.Array:
    u, _, vt = jnp.linalg.svd(m)
    d = jnp.linalg.det(u @ vt)
    u = u.at[..., :, 2].multiply(d[..., None])
    return u @ vt


def _rotation_cost_terms(graph: RoomPoseGraph, rot, rz):
    """Per edge of the rotation-only cost ``sum kappa |Log(R~^T R_i^T R_j)|^2``: the
    residual ``r`` ``(E, 3)`` and its inverse right Jacobian ``Jr^-1(r)`` ``(E, 3, 3)``."""
    ed = graph.edges
    err = jaxlie.SO3.from_matrix(
        jnp.swapaxes(rz, -1, -2) @ jnp.swapaxes(rot[ed.i], -1, -2) @ rot[ed.j]
    )
    return err.log(), err.jlog().astype(rot.dtype)  # (jaxlie's jlog is float64 under x64)


def _refine_rotations(graph: RoomPoseGraph, rot, rz, kappa, plan, steps: int):
    """``steps`` Gauss-Newton steps on the rotation-only cost from ``rot`` ``(N, 3, 3)``
    (fixed nodes held), each kept only where it lowers that cost.

    With right increments ``R <- R Exp(d)`` the residual of edge ``(i, j)`` moves by
    ``Jr^-1(r) (d_j - R_j^T R_i d_i)``; the normal equations have the same 3x3-block
    structure as the chordal solve."""
    ed = graph.edges
    n = rot.shape[0]
    w = kappa * ed.valid
    k = w[:, None, None]
    zero = jnp.zeros((1, n, 3), rot.dtype)

    def cost(r):
        return jnp.sum(w * jnp.sum(r * r, -1))

    for _ in range(steps):
        r, jb = _rotation_cost_terms(graph, rot, rz)
        ja = -jb @ jnp.swapaxes(rot[ed.j], -1, -2) @ rot[ed.i]
        jat, jbt = jnp.swapaxes(ja, -1, -2), jnp.swapaxes(jb, -1, -2)
        gi = jnp.einsum("eab,eb->ea", k * jat, r)
        gj = jnp.einsum("eab,eb->ea", k * jbt, r)
        lin = jax.ops.segment_sum(gi, ed.i, n) + jax.ops.segment_sum(gj, ed.j, n)
        d = _solve_blocks(graph, k * jat @ ja, k * jbt @ jb, k * jat @ jb, zero, lin[None],
                          plan)[0]
        new = rot @ jaxlie.SO3.exp(d).as_matrix()
        c_new = cost(_rotation_cost_terms(graph, new, rz)[0])
        better = jnp.isfinite(c_new) & (c_new < cost(r))
        rot = jnp.where(better, new, rot)
    return rot


def chordal_params(
    graph: RoomPoseGraph, mode: str = "sim3", plan=None, rotation_steps: int = 1
) -> jax.Array:
    """``(N, 8)`` chordal-relaxation poses (module docstring); ``plan``: a sparse plan
    of the structure with 3x3 blocks, or ``None`` for dense solves; ``rotation_steps``:
    Gauss-Newton steps on the rotation-only cost after the projection (0: the plain
    chordal rotations)."""
    ed = graph.edges
    p = graph.poses.wxyz_xyz_logs
    dt = p.dtype
    ident = jnp.zeros((8,), dt).at[0].set(1.0)
    p = jnp.where(graph.node_mask[:, None], p, ident)
    valid = ed.valid
    z = jnp.where(valid[:, None], ed.measured.wxyz_xyz_logs.astype(dt), ident)
    s = jnp.where(valid[:, None, None], ed.sqrt_info.astype(dt), jnp.eye(7, dtype=dt))
    tau, kappa = isotropic_weights(s)
    e_count = z.shape[0]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=dt), (e_count, 3, 3))
    rz = jaxlie.SO3(z[:, :4]).as_matrix()
    rot = jaxlie.SO3(p[:, :4]).as_matrix()

    # 1. Rotations: unknown X_i = R_i^T, column c of X_i is row c of R_i; residual
    # x_j - R~^T x_i per column, so H_ii = H_jj = kappa I, H_ij = -kappa R~.
    k = kappa[:, None, None]
    known = jnp.transpose(rot, (1, 0, 2))  # (3 columns c, N, 3): row c of each R
    cols = _solve_blocks(graph, k * eye, k * eye, -k * rz, known, jnp.zeros_like(known), plan)
    r_new = _project_so3(jnp.transpose(cols, (1, 0, 2)))
    fixed = _fixed(graph)
    r_new = jnp.where(fixed[:, None, None], rot, r_new)
    if rotation_steps:
        r_new = _refine_rotations(graph, r_new, rz, kappa, plan, rotation_steps)

    # 2. Log-scales (Sim(3)): the scalar Laplacian, solved as its 3x3 Kronecker copy.
    sigma = p[:, 7]
    if mode == "sim3":
        ws = (s[:, 6, 6] ** 2)[:, None, None]
        d = z[:, 7]
        known_s = jnp.broadcast_to(sigma[None, :, None], (1,) + sigma.shape + (3,))
        g = jnp.zeros_like(known_s)
        # 0.5 w (sigma_j - sigma_i - d)^2: gradient at 0 is w d at i and -w d at j.
        n = sigma.shape[0]
        wd = (ws[:, 0, 0] * d * valid)[:, None] * jnp.ones((1, 3), dt)
        g = g.at[0].add(jax.ops.segment_sum(wd, ed.i, n) - jax.ops.segment_sum(wd, ed.j, n))
        sig = _solve_blocks(graph, ws * eye, ws * eye, -ws * eye, known_s, g, plan)
        sigma = sig[0, :, 0]

    # 3. Translations: residual t_j - t_i - c with c = s_i R_i t~.
    c = jnp.exp(sigma[ed.i])[:, None] * jnp.einsum("eab,eb->ea", r_new[ed.i], z[:, 4:7])
    tw = (tau * valid)[:, None]
    n = p.shape[0]
    g = jax.ops.segment_sum(tw * c, ed.i, n) - jax.ops.segment_sum(tw * c, ed.j, n)
    t = tau[:, None, None]
    trans = _solve_blocks(graph, t * eye, t * eye, -t * eye, p[None, :, 4:7], g[None], plan)[0]

    q = jaxlie.SO3.from_matrix(r_new).wxyz
    out = jnp.concatenate([q, trans, sigma[:, None]], axis=-1)
    return jnp.where(fixed[:, None], p, out)


def spanning_tree_params(graph: RoomPoseGraph, mode: str = "sim3") -> jax.Array:
    """``(N, 8)`` poses composed from the anchor along a breadth-first spanning tree
    (SE(3) mode: the measured scales are ignored and the input scales kept)."""
    ed = graph.edges
    p = graph.poses.wxyz_xyz_logs
    n = p.shape[0]
    dt = p.dtype
    ident = jnp.zeros((8,), dt).at[0].set(1.0)
    p = jnp.where(graph.node_mask[:, None], p, ident)
    meas = ed.measured.wxyz_xyz_logs.astype(dt)
    if mode == "se3":
        meas = meas.at[:, 7].set(0.0)

    def as_mat(x):
        r = jaxlie.SO3(x[..., :4]).as_matrix() * jnp.exp(x[..., 7])[..., None, None]
        top = jnp.concatenate([r, x[..., 4:7, None]], -1)
        bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], dt), x.shape[:-1] + (1, 4))
        return jnp.concatenate([top, bottom], -2)

    zm = as_mat(meas)
    zinv = jnp.linalg.inv(zm)
    known = jnp.arange(n) == graph.anchor
    mats = as_mat(p)

    def body(state):
        known, mats, _ = state
        fwd = ed.valid & known[ed.i] & ~known[ed.j]
        bwd = ed.valid & known[ed.j] & ~known[ed.i]
        # Each newly reached node takes its value from one edge (a scatter picks one).
        tgt = jnp.where(fwd, ed.j, jnp.where(bwd, ed.i, n))
        val = jnp.where(fwd[:, None, None], mats[ed.i] @ zm, mats[ed.j] @ zinv)
        ext = jnp.concatenate([mats, jnp.eye(4, dtype=dt)[None]])
        ext = ext.at[tgt].set(val, mode="drop")
        new = jnp.zeros(n + 1, bool).at[tgt].set(True)[:n]
        return known | new, ext[:n], jnp.any(new)

    known, mats, _ = jax.lax.while_loop(lambda s: s[2], body, (known, mats, jnp.asarray(True)))
    scale = jnp.cbrt(jnp.linalg.det(mats[:, :3, :3]))
    rot = mats[:, :3, :3] / scale[:, None, None]
    out = jnp.concatenate(
        [jaxlie.SO3.from_matrix(rot).wxyz, mats[:, :3, 3], jnp.log(scale)[:, None]], -1
    )
    return jnp.where((known & graph.node_mask)[:, None], out, p)


def initial_params(
    graph: RoomPoseGraph, init: str, mode: str, plan=None, rotation_steps: int = 1
) -> jax.Array:
    """``(N, 8)`` start of LM for ``init`` (module docstring); padded rows identity;
    ``rotation_steps``: see :func:`chordal_params`."""
    if init == "chordal":
        return chordal_params(graph, mode, plan, rotation_steps)
    if init == "spanning_tree":
        p = spanning_tree_params(graph, mode)
        if mode == "se3":  # scales are held in SE(3) mode
            p = p.at[:, 7].set(graph.poses.wxyz_xyz_logs[:, 7].astype(p.dtype))
        return p
    p = graph.poses.wxyz_xyz_logs
    ident = jnp.zeros((8,), p.dtype).at[0].set(1.0)
    return jnp.where(graph.node_mask[:, None], p, ident)
