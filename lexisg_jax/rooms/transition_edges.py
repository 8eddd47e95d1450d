"""Transition edges between adjacent rooms (paper III.D, eq. 2) and their robust fusion.

For each transition pair ``(p, q)`` -- ``p`` a frame of room ``i``, ``q`` a frame of
room ``j`` -- the reconstructor gives ``T_pq`` (pose of camera ``q`` in camera ``p``),
and the rooms give ``T_ri_p`` and ``T_rj_q`` (camera-to-room poses). Each pair yields
one estimate of the room-to-room transform (eq. 2)::

    T_ri_rj = T_ri_p @ T_pq @ T_rj_q^-1

computed for all pairs at once (:func:`pair_room_transforms`, a ``vmap``). The
estimates are fused by :func:`fuse_sim3` into one edge ``Z_ij = T_ri_rj`` in the
convention of :mod:`lexisg_jax.graph` (``Z_ij ~= T_i^-1 T_j``).

Robust Sim(3) mean
------------------
Residuals are taken on the right, ``D_m = X^-1 T_m``, in the chart
``c(D) = (t_D, Log_SO3(R_D), log s_D)`` (translation, rotation vector, log-scale), in
the order ``(rho, omega, sigma)`` of the graph's tangent ``Log(X^-1 T_m)``. The
chart equals ``Log`` to first order (``t_D = W rho`` with ``W = I + O(|delta|)``), so
means, flags and the covariance agree with tangent-space ones up to terms of
second order in the inlier spread, and the square-root information is in the
graph's tangent convention to that order. The chart costs a fraction of ``Sim3.log``
/ ``Sim3.exp`` (whose series and recurrences dominate compile and run time).

1. *Initialisation*: the coordinate-wise median of ``c(X^-1 T_m)``, re-centred
   ``median_passes`` times starting from the first valid sample (robust to up to 50%
   outliers). Order statistics use at most ``subset`` (1024) valid samples, evenly
   spread, since sorting all of them would dominate the cost.
2. *Scale*: per coordinate ``k``, ``s_k = 1.4826 MAD_k`` of the residuals at the
   initial estimate, floored at ``min_scale`` (so exact data do not divide by 0).
3. *Outliers*: ``d_m^2 = sum_k ((r_mk - mu_k) / s_k)^2`` (chi-square with 7 degrees of
   freedom for Gaussian inliers); pair ``m`` is an outlier when
   ``d_m > outlier_cutoff`` (default ``sqrt(chi2_7(0.999)) = 4.93``).
4. *IRLS*: at the current estimate ``X`` the residuals ``r_m = c(X^-1 T_m)`` are
   computed once; ``iterations`` reweighted means ``mu <- sum w r / sum w`` follow,
   with Huber (``w = min(1, k / d)``) or Tukey (``w = (1 - (d / c)^2)^2``) weights and
   ``w = 0`` for outliers (re-flagged every iteration with the fixed scale); then
   ``X <- X c^-1(mu)``. This is repeated ``recenter_passes`` (2) times, so the result
   is the robust mean in the chart at itself. Flags and covariance use residuals
   recomputed at the result.
5. *Covariance*: the weighted spread of the inlier residuals,
   ``C = sum w r r^T / sum w``, plus a floor ``diag(sigma_floor^2)``. The floor keeps a
   perfect fit (or a single pair) from claiming infinite information; default
   ``sigma_floor = 0.01`` (1 cm-per-room-unit, 0.57 degrees, 1% scale). ``C`` is the
   spread of *one* pair estimate, not divided by the number of pairs: the pairs of one
   boundary share the model and the images, so their errors are correlated and
   dividing by ``n`` would be over-confident (set ``covariance_of_mean=True`` to
   divide). ``sqrt_info`` is the upper-triangular ``S`` with ``S^T S = C^-1``.
6. *Validity*: the edge is valid when it is finite, has at least ``min_inliers``
   inlier pairs, and the inliers *agree*: the standard deviation of the inlier
   residuals (before the floor), ``spread``, is at most ``max_translation_spread``
   (room units; 0.5, i.e. 50 cm for metric models) on each ``rho`` coordinate,
   ``max_rotation_spread`` (0.15 rad, 8.6 degrees) on each ``omega`` coordinate and
   ``max_log_scale_spread`` (0.15, ~16 % scale) on ``sigma``. The MAD scale adapts to
   whatever spread the data have, so without this test a set of pairs that are *all*
   garbage (a failed verification, paper III.E) would fuse into a "valid" edge.

Shapes
------
:func:`fuse_sim3` and :func:`estimate_transition_edge` pad the pair set to a size
bucket (64, then powers of two up to 1024, then multiples of 1024) with invalid
pairs, and the room poses to a power of two (at least 16) with identities, so that
rooms and pair sets of similar size share one compilation; per-pair outputs are cut
back to ``M``. Results do not depend on the padding.

The whole fusion is a fixed number of array operations (no data-dependent control
flow), so it is jittable, vmappable and differentiable with respect to the pair
measurements (medians are differentiable almost everywhere, through the sort).
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..errors import field_error
from ..protocols import PairEstimate
from jaxlie import SO3

from ..sim3 import Sim3

__all__ = [
    "EdgeFusionParams",
    "FusedEdge",
    "boundary_pairs",
    "estimate_transition_edge",
    "fuse_sim3",
    "pair_room_transforms",
]

_CHI2_7_999 = 24.321886347856854  # scipy.stats.chi2(7).ppf(0.999)
_CHI2_7_95 = 14.067140449340169  # scipy.stats.chi2(7).ppf(0.95)


@jdc.pytree_dataclass
class EdgeFusionParams:
    """Settings of :func:`fuse_sim3` (numbers are pytree leaves, strings static)."""

    outlier_cutoff: float = float(onp.sqrt(_CHI2_7_999))
    """Normalised residual norm above which a pair is an outlier (4.93)."""
    huber_k: float = float(onp.sqrt(_CHI2_7_95))
    """Huber corner on the normalised norm (3.75)."""
    tukey_c: float = float(onp.sqrt(_CHI2_7_999))
    """Tukey cut-off on the normalised norm (4.93)."""
    min_scale: float = 1e-9
    """Floor of the MAD scale per tangent coordinate."""
    sigma_floor: float = 0.01
    """Standard deviation added in quadrature to every tangent coordinate."""
    min_inliers: int = 3
    """An edge is valid only with at least this many inlier pairs."""
    max_translation_spread: float = 0.5
    """Largest inlier standard deviation of each ``rho`` coordinate for a valid edge."""
    max_rotation_spread: float = 0.15
    """Largest inlier standard deviation of each ``omega`` coordinate (rad)."""
    max_log_scale_spread: float = 0.15
    """Largest inlier standard deviation of ``sigma`` (log-scale)."""
    loss: jdc.Static[str] = "huber"
    """``"huber"`` or ``"tukey"``."""
    iterations: jdc.Static[int] = 10
    """IRLS iterations per re-centring."""
    recenter_passes: jdc.Static[int] = 2
    """Charts (tangent spaces at the current estimate) the IRLS runs in."""
    median_passes: jdc.Static[int] = 3
    """Re-centrings of the coordinate-wise median initialisation."""
    subset: jdc.Static[int] = 1024
    """At most this many valid samples (evenly spread) enter the medians and the MAD."""
    covariance_of_mean: jdc.Static[bool] = False
    """Divide the spread by the inlier count (see module docstring)."""


@jdc.pytree_dataclass
class FusedEdge:
    """Result of fusing ``M`` relative-pose estimates."""

    measured: Sim3
    """``()`` fused transform ``T_ri_rj`` (the edge measurement ``Z_ij``)."""
    sqrt_info: jax.Array
    """``(7, 7)`` upper-triangular square-root information."""
    covariance: jax.Array
    """``(7, 7)`` covariance (floored), tangent order ``rho, omega, sigma``."""
    inliers: jax.Array
    """``(M,)`` bool, valid and not rejected."""
    outliers: jax.Array
    """``(M,)`` bool, valid but rejected."""
    inlier_count: jax.Array
    """``()`` int32."""
    residuals: jax.Array
    """``(M, 7)`` chart residuals ``c(Z^-1 T_m)`` at the result (``Log(Z^-1 T_m)`` to
    first order; zero for invalid pairs)."""
    scale: jax.Array
    """``(7,)`` the robust per-coordinate scale used."""
    valid: jax.Array
    """``()`` bool: finite, at least ``min_inliers`` inliers, and ``consistent``."""
    spread: jax.Array
    """``(7,)`` standard deviation of the inlier residuals per tangent coordinate
    (weighted, before the floor)."""
    consistent: jax.Array
    """``()`` bool: ``spread`` within the ``max_*_spread`` limits."""


def pair_room_transforms(
    poses_i: Sim3, poses_j: Sim3, p_idx: jax.Array, q_idx: jax.Array, T_pq: Sim3
) -> Sim3:
    """Eq. 2 for every pair: ``T_ri_p[p] @ T_pq @ T_rj_q[q]^-1``, shape ``(M,)``; jittable.

    ``poses_i`` ``(Fi,)`` and ``poses_j`` ``(Fj,)`` are camera-to-room poses of the two
    rooms; ``p_idx``/``q_idx`` ``(M,)`` index them (use :func:`estimate_transition_edge`
    for checked indices; here out-of-range indices are clamped).
    """

    def one(p: jax.Array, q: jax.Array, t: Sim3) -> Sim3:
        tp = jax.tree.map(lambda x: x[p], poses_i)
        tq = jax.tree.map(lambda x: x[q], poses_j)
        return tp @ t @ tq.inverse()

    return jax.vmap(one)(jnp.asarray(p_idx), jnp.asarray(q_idx), T_pq)


def _masked_median(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Median over axis 0 of ``x`` ``(M, C)`` restricted to rows where ``mask``."""
    n = jnp.sum(mask)
    big = jnp.asarray(jnp.finfo(x.dtype).max, x.dtype)
    s = jnp.sort(jnp.where(mask[:, None], x, big), axis=0)
    lo = jnp.clip((n - 1) // 2, 0, x.shape[0] - 1)
    hi = jnp.clip(n // 2, 0, x.shape[0] - 1)
    return 0.5 * (s[lo] + s[hi])


def _safe_norm(v: jax.Array) -> jax.Array:
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _chart(d: Sim3) -> jax.Array:
    """``(t, Log_SO3(R), log s)`` of ``d``: equal to ``d.log()`` to first order."""
    return jnp.concatenate(
        [d.translation(), d.rotation().log(), d.log_scale()[..., None]], axis=-1
    )


def _chart_inv(c: jax.Array) -> Sim3:
    """Inverse of :func:`_chart`."""
    return Sim3.from_rotation_translation_log_scale(SO3.exp(c[..., 3:6]), c[..., :3], c[..., 6])


def _residuals(x: Sim3, samples: Sim3, mask: jax.Array) -> jax.Array:
    r = _chart(x.inverse() @ samples)
    return jnp.where(mask[:, None], r, 0.0)


def fuse_sim3(
    samples: Sim3, valid: jax.Array | None = None, params: EdgeFusionParams | None = None
) -> FusedEdge:
    """Robust mean of ``(M,)`` Sim(3) samples with covariance (see module docstring).

    Jittable, vmappable, differentiable w.r.t. ``samples``. ``valid`` ``(M,)`` masks
    padded or failed samples (their values are ignored, even if NaN).
    """
    params = EdgeFusionParams() if params is None else params
    if params.loss not in ("huber", "tukey"):
        raise field_error("params.loss", None, f"{params.loss!r}, expected 'huber' or 'tukey'")
    m = samples.wxyz_xyz_logs.shape[0]
    valid = jnp.ones((m,), bool) if valid is None else jnp.asarray(valid, bool)
    samples, valid = _pad_pairs(samples, valid)
    return _cut(_fuse_jit(samples, valid, params), m)


_IDENTITY8 = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _pair_bucket(m: int) -> int:
    """Padded pair count: 64, powers of two up to 1024, then multiples of 1024."""
    if m <= 64:
        return 64
    if m <= 1024:
        return 1 << (m - 1).bit_length()
    return -(-m // 1024) * 1024


def _frame_bucket(f: int) -> int:
    return max(16, 1 << (max(f, 1) - 1).bit_length())


def _pad_rows(x: jax.Array, n: int, fill: object) -> jax.Array:
    extra = n - x.shape[0]
    if extra == 0:
        return x
    tail = jnp.broadcast_to(jnp.asarray(fill, x.dtype), (extra,) + x.shape[1:])
    return jnp.concatenate([x, tail], axis=0)


def _pad_pairs(samples: Sim3, valid: jax.Array) -> Tuple[Sim3, jax.Array]:
    n = _pair_bucket(int(valid.shape[0]))
    return Sim3(_pad_rows(samples.wxyz_xyz_logs, n, _IDENTITY8)), _pad_rows(valid, n, False)


def _pad_poses(poses: Sim3) -> Sim3:
    f = int(poses.wxyz_xyz_logs.shape[0])
    return Sim3(_pad_rows(poses.wxyz_xyz_logs, _frame_bucket(f), _IDENTITY8))


def _cut(edge: FusedEdge, m: int) -> FusedEdge:
    """Per-pair fields back to the first ``m`` pairs."""
    if edge.inliers.shape[0] == m:
        return edge
    return jdc.replace(
        edge,
        inliers=edge.inliers[:m],
        outliers=edge.outliers[:m],
        residuals=edge.residuals[:m],
    )


def _fuse(samples: Sim3, valid: jax.Array, params: EdgeFusionParams) -> FusedEdge:
    m = samples.wxyz_xyz_logs.shape[0]
    dtype = samples.wxyz_xyz_logs.dtype
    finite = jnp.all(jnp.isfinite(samples.wxyz_xyz_logs), axis=-1)
    valid = valid & finite
    ident = jnp.asarray([1.0, 0, 0, 0, 0, 0, 0, 0], dtype)
    samples = Sim3(jnp.where(valid[:, None], samples.wxyz_xyz_logs, ident))

    # Subset for the order statistics (sorting all M samples dominates otherwise).
    k = min(m, params.subset)
    n_valid = jnp.sum(valid)
    (compact,) = jnp.nonzero(valid, size=m, fill_value=0)
    # All valid samples when they fit (slot i takes valid sample i), else k evenly spread.
    pick = compact[(jnp.arange(k) * jnp.maximum(n_valid, k)) // k]
    sub = jax.tree.map(lambda a: a[pick], samples)
    sub_valid = valid[pick] & (jnp.arange(k) < jnp.maximum(jnp.minimum(n_valid, k), 1))

    # 1. Coordinate-wise median, re-centred, in the cheap chart
    #    (translation, SO3 log, log-scale) of x^-1 T_m.
    def median_pass(x: Sim3, _: None) -> Tuple[Sim3, None]:
        c = _residuals(x, sub, sub_valid)
        med = _masked_median(c, sub_valid)
        return x @ _chart_inv(med), None

    x0 = jax.tree.map(lambda a: a[pick[0]], samples)
    x, _ = jax.lax.scan(median_pass, x0, None, length=params.median_passes)

    def weights(r: jax.Array, scale: jax.Array) -> Tuple[jax.Array, jax.Array]:
        d = _safe_norm(r / scale)
        inl = valid & (d <= params.outlier_cutoff)
        if params.loss == "huber":
            w = jnp.where(d > params.huber_k, params.huber_k / jnp.maximum(d, 1e-300), 1.0)
        else:
            u = jnp.clip(d / params.tukey_c, 0.0, 1.0)
            w = (1.0 - u * u) ** 2
        return jnp.where(inl, w, 0.0), inl

    # 2.-4. In each chart: residuals of all samples once; on the first chart the robust
    # scale (MAD over the subset); then reweighted means in the chart.
    def chart_pass(carry: Tuple[Sim3, jax.Array], first: jax.Array):
        x, scale = carry
        r = _residuals(x, samples, valid)
        mad = _masked_median(jnp.abs(r[pick]), sub_valid)
        scale = jnp.where(first, jnp.maximum(1.4826 * mad, params.min_scale), scale)

        def step(mu: jax.Array, _: None) -> Tuple[jax.Array, None]:
            w, _inl = weights(r - mu, scale)
            total = jnp.sum(w)
            new = jnp.sum(w[:, None] * r, axis=0) / jnp.where(total > 0, total, 1.0)
            return jnp.where(total > 0, new, mu), None

        mu, _ = jax.lax.scan(step, jnp.zeros((7,), dtype), None, length=params.iterations)
        return (x @ _chart_inv(mu), scale), None

    firsts = jnp.arange(params.recenter_passes) == 0
    (x, scale), _ = jax.lax.scan(chart_pass, (x, jnp.ones((7,), dtype)), firsts)

    # 5. Flags and covariance from the residuals at the result.
    r = _residuals(x, samples, valid)
    w, inl = weights(r, scale)
    total = jnp.sum(w)
    cov = jnp.einsum("m,mi,mj->ij", w, r, r) / jnp.where(total > 0, total, 1.0)
    var = jnp.diagonal(cov)
    spread = jnp.where(var > 0, jnp.sqrt(jnp.where(var > 0, var, 1.0)), 0.0)
    limits = jnp.concatenate(
        [
            jnp.full((3,), params.max_translation_spread, dtype),
            jnp.full((3,), params.max_rotation_spread, dtype),
            jnp.full((1,), params.max_log_scale_spread, dtype),
        ]
    )
    consistent = jnp.all(var <= limits**2)
    count = jnp.sum(inl, dtype=jnp.int32)
    if params.covariance_of_mean:
        cov = cov / jnp.maximum(count, 1).astype(dtype)
    cov = cov + jnp.eye(7, dtype=dtype) * jnp.asarray(params.sigma_floor, dtype) ** 2
    cov = 0.5 * (cov + cov.T)
    info = jnp.linalg.inv(cov)
    info = 0.5 * (info + info.T)
    sqrt_info = jnp.linalg.cholesky(info).T
    ok = (
        (count >= params.min_inliers)
        & jnp.all(jnp.isfinite(x.wxyz_xyz_logs))
        & jnp.all(jnp.isfinite(sqrt_info))
        & consistent
    )
    return FusedEdge(
        measured=x,
        sqrt_info=sqrt_info,
        covariance=cov,
        inliers=inl,
        outliers=valid & ~inl,
        inlier_count=count,
        residuals=r,
        scale=scale,
        valid=ok,
        spread=spread,
        consistent=consistent,
    )


_fuse_jit = jax.jit(_fuse)


def boundary_pairs(
    count_i: int, count_j: int, num_p: int, num_q: int
) -> Tuple[jax.Array, jax.Array]:
    """All pairs of the last ``num_p`` frames of room ``i`` and first ``num_q`` of ``j``.

    Returns batch indices ``(p_idx, q_idx)``, each ``(num_p * num_q,)``. ``num_p`` and
    ``num_q`` are clipped to the room sizes. Eager (static sizes).
    """
    if int(count_i) < 1 or int(count_j) < 1:
        raise field_error("count_i" if int(count_i) < 1 else "count_j", None, "empty room")
    num_p = max(1, min(int(num_p), int(count_i)))
    num_q = max(1, min(int(num_q), int(count_j)))
    p = onp.arange(int(count_i) - num_p, int(count_i))
    q = onp.arange(num_q)
    pp, qq = onp.meshgrid(p, q, indexing="ij")
    return jnp.asarray(pp.ravel(), jnp.int32), jnp.asarray(qq.ravel(), jnp.int32)


def _check_pair_index(idx: object, count: int, field: str, room: str) -> onp.ndarray:
    arr = onp.asarray(idx)
    if arr.ndim != 1:
        raise field_error(field, None, f"shape {arr.shape}, expected (M,)")
    if arr.size and not onp.issubdtype(arr.dtype, onp.integer):
        raise field_error(field, None, f"dtype {arr.dtype}, expected integer")
    bad = (arr < 0) | (arr >= count)
    if bad.any():
        k = int(onp.argmax(bad))
        raise field_error(
            field, k, f"frame {int(arr[k])} outside room {room} (frames 0..{count - 1})"
        )
    return arr


def estimate_transition_edge(
    poses_i: Sim3,
    poses_j: Sim3,
    p_idx: jax.Array,
    q_idx: jax.Array,
    pairs: PairEstimate,
    params: EdgeFusionParams | None = None,
) -> FusedEdge:
    """Eq. 2 for every pair, then :func:`fuse_sim3`: the edge ``Z_ij = T_ri_rj``.

    Parameters
    ----------
    poses_i, poses_j
        ``(Fi,)``, ``(Fj,)`` camera-to-room poses of rooms ``i`` and ``j``.
    p_idx, q_idx
        ``(M,)`` batch indices of the pair frames in room ``i`` / room ``j``.
    pairs
        ``(M,)`` relative poses ``T_pq`` from ``Reconstructor.relative_pose``; pairs
        with ``valid = False`` are ignored.

    Eagerly (outside jit), raises LexisgError for an empty pair set, mismatched
    lengths, a pair index outside its room, non-finite room poses, or a non-finite
    *valid* pair.
    """
    if not isinstance(p_idx, jax.core.Tracer) and not isinstance(
        pairs.T_pq.wxyz_xyz_logs, jax.core.Tracer
    ):
        fi = int(poses_i.wxyz_xyz_logs.shape[0])
        fj = int(poses_j.wxyz_xyz_logs.shape[0])
        p = _check_pair_index(p_idx, fi, "p_idx", "i")
        q = _check_pair_index(q_idx, fj, "q_idx", "j")
        m = int(pairs.valid.shape[0])
        if p.shape[0] == 0:
            raise field_error("p_idx", None, "no transition pair (M = 0)")
        if q.shape[0] != p.shape[0] or m != p.shape[0]:
            raise field_error(
                "q_idx",
                None,
                f"{p.shape[0]} p indices, {q.shape[0]} q indices and {m} pair estimates",
            )
        for name, poses in (("poses_i", poses_i), ("poses_j", poses_j)):
            arr = onp.asarray(poses.wxyz_xyz_logs)
            bad = ~onp.isfinite(arr).all(-1)
            if bad.any():
                raise field_error(name, int(onp.argmax(bad)), "not finite")
        pairs.check_finite()
    m = int(pairs.valid.shape[0])
    n = _pair_bucket(m)
    p_pad = _pad_rows(jnp.asarray(p_idx, jnp.int32), n, 0)
    q_pad = _pad_rows(jnp.asarray(q_idx, jnp.int32), n, 0)
    t_pq, valid = _pad_pairs(pairs.T_pq, jnp.asarray(pairs.valid, bool))
    t = _pairs_jit(_pad_poses(poses_i), _pad_poses(poses_j), p_pad, q_pad, t_pq)
    params = EdgeFusionParams() if params is None else params
    if params.loss not in ("huber", "tukey"):
        raise field_error("params.loss", None, f"{params.loss!r}, expected 'huber' or 'tukey'")
    return _cut(_fuse_jit(t, valid, params), m)


_pairs_jit = jax.jit(pair_room_transforms)
