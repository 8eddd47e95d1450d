"""Absolute trajectory error (translation part), computed as evo computes it.

What evo does (``evo_ape tum ref est [-a [-s]]``) and what this module reproduces:

1. **Association** (``evo.core.sync.associate_trajectories``, default ``nearest_time``):
   the trajectory with *fewer* poses (the estimate when both are equally long) is
   walked in order; each of its stamps is matched to the nearest stamp of the other
   trajectory, after adding ``offset`` to the estimate's stamps, and kept if
   ``|dt| <= max_diff`` (0.01 s by default). With sorted stamps the nearest stamp is
   found by binary search and an exact tie goes to the *earlier* stamp; with
   unsorted stamps a linear search takes the first minimum. Both sides keep the
   matched poses in the order of the shorter trajectory. Trajectories without time
   (KITTI) are compared pose by pose and must have the same length.
2. **Alignment**: the estimate is aligned onto the reference with the unweighted
   Umeyama fit of the matched positions: ``"sim3"`` (``-as``), ``"se3"`` (``-a``)
   or ``"none"``. evo refuses a fit whose cross-covariance has fewer than two
   singular values above machine epsilon; here that is reported as ``valid=False``
   (and :func:`ate_trajectories` raises).
3. **Error**: ``|T_align(t_est) - t_ref|`` per matched pair, and the statistics evo
   prints: rmse, mean, median, std (population), min, max, sse.

:func:`ate` is the jit-able, differentiable core (JAX); it takes matched positions
or ``Sim3`` poses and an optional mask for padded entries. :func:`ate_trajectories`
associates two :class:`~lexisg_jax.io.trajectory.Trajectory` objects (numpy, outside
jit), pads the pairs to a power of two and calls :func:`ate`. :func:`ate_from_files`
reads the files first, in the formats ``evo_ape`` takes (``tum``, ``kitti``,
``euroc`` = EuRoC csv reference with a TUM estimate).
"""

from __future__ import annotations

from os import PathLike
from typing import Literal

import jax
import jax_dataclasses as jdc
import numpy as onp
from jax import numpy as jnp

from ..alignment import umeyama
from ..errors import LexisgError
from ..io.trajectory import Trajectory, read_euroc_csv, read_kitti, read_tum
from ..sim3 import Sim3
from .geometry import capacity_bucket

__all__ = [
    "AteResult",
    "associate",
    "ate",
    "ate_trajectories",
    "ate_from_files",
]

AlignMode = Literal["none", "se3", "sim3"]
_MODES = ("none", "se3", "sim3")
STATISTICS = ("rmse", "mean", "median", "std", "min", "max", "sse")


@jdc.pytree_dataclass
class AteResult:
    """ATE of one trajectory pair (translation part, metres).

    Attributes
    ----------
    rmse, mean, median, std, min, max, sse:
        Statistics of the per-pair errors over the unmasked entries, ``()``.
    errors:
        ``(M,)`` per-pair errors; zero where ``mask`` is false.
    mask:
        ``(M,)`` which entries are real pairs (false on padding).
    alignment:
        ``Sim3`` that was applied to the estimate (identity for ``"none"``).
    num_pairs:
        Number of real pairs, ``()`` int.
    valid:
        False when the alignment is degenerate (evo raises there), or there are no
        pairs; the statistics are then not meaningful.
    """

    rmse: jax.Array
    mean: jax.Array
    median: jax.Array
    std: jax.Array
    min: jax.Array
    max: jax.Array
    sse: jax.Array
    errors: jax.Array
    mask: jax.Array
    alignment: Sim3
    num_pairs: jax.Array
    valid: jax.Array

    def statistics(self) -> dict[str, float]:
        """The statistics as Python floats, keyed like evo's ``get_all_statistics``."""
        return {k: float(getattr(self, k)) for k in STATISTICS}


# --- association (numpy, outside jit) ----------------------------------------------


def _nearest_matches(
    stamps_1: onp.ndarray, stamps_2: onp.ndarray, max_diff: float, offset_2: float
) -> tuple[onp.ndarray, onp.ndarray]:
    """For each stamp of ``stamps_1``, the nearest of ``stamps_2 + offset_2`` within ``max_diff``."""
    s1 = onp.asarray(stamps_1, dtype=onp.float64)
    s2 = onp.asarray(stamps_2, dtype=onp.float64) + offset_2
    n2 = s2.shape[0]
    if n2 == 0 or s1.shape[0] == 0:
        empty = onp.zeros(0, dtype=onp.int64)
        return empty, empty
    if not onp.all(onp.diff(s2) >= 0):
        # Unsorted: linear search, first minimum (in chunks to bound memory).
        best = onp.empty(s1.shape[0], dtype=onp.int64)
        best_diff = onp.empty(s1.shape[0])
        chunk = max(1, 2**22 // n2)
        for k in range(0, s1.shape[0], chunk):
            d = onp.abs(s2[None, :] - s1[k : k + chunk, None])
            best[k : k + chunk] = onp.argmin(d, axis=1)
            best_diff[k : k + chunk] = d[onp.arange(d.shape[0]), best[k : k + chunk]]
        keep = best_diff <= max_diff
        return onp.flatnonzero(keep), best[keep]
    in_range = ~((s1 < s2[0] - max_diff) | (s1 > s2[-1] + max_diff))
    upper = onp.minimum(onp.searchsorted(s2, s1, side="right"), n2 - 1)
    diff_ub = s2[upper] - s1
    diff_lb = onp.where(upper > 0, s1 - s2[onp.maximum(upper - 1, 0)], onp.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = in_range & (take_ub | take_lb)
    best = onp.where(take_ub, upper, upper - 1)
    return onp.flatnonzero(keep), best[keep].astype(onp.int64)


def associate(
    stamps_ref: onp.ndarray | None,
    stamps_est: onp.ndarray | None,
    max_diff: float = 0.01,
    offset: float = 0.0,
    num_ref: int | None = None,
    num_est: int | None = None,
) -> tuple[onp.ndarray, onp.ndarray]:
    """Indices ``(i_ref, i_est)`` of the matched poses, as evo associates them.

    Parameters
    ----------
    stamps_ref, stamps_est:
        ``(N_ref,)`` and ``(N_est,)`` seconds. If either is ``None`` (a trajectory
        without time), poses are matched by index and ``num_ref == num_est`` is
        required.
    max_diff:
        Largest accepted ``|t_ref - (t_est + offset)|``.
    offset:
        Added to the estimate's stamps before matching (evo's ``--t_offset``).

    Raises
    ------
    LexisgError
        No pair found, or untimed trajectories of different lengths.
    """
    if stamps_ref is None or stamps_est is None:
        n_ref = len(stamps_ref) if stamps_ref is not None else num_ref
        n_est = len(stamps_est) if stamps_est is not None else num_est
        if n_ref is None or n_est is None:
            raise LexisgError("associate: pass num_ref/num_est for trajectories without stamps")
        if n_ref != n_est:
            raise LexisgError(
                f"associate: trajectories without timestamps are compared pose by pose "
                f"and need equal lengths, got {n_ref} (reference) and {n_est} (estimate)"
            )
        idx = onp.arange(n_ref, dtype=onp.int64)
        return idx, idx.copy()
    stamps_ref = onp.asarray(stamps_ref, dtype=onp.float64)
    stamps_est = onp.asarray(stamps_est, dtype=onp.float64)
    est_longer = stamps_est.shape[0] > stamps_ref.shape[0]
    if est_longer:
        i_ref, i_est = _nearest_matches(stamps_ref, stamps_est, max_diff, offset)
    else:
        i_est, i_ref = _nearest_matches(stamps_est, stamps_ref, max_diff, -offset)
    if i_ref.size == 0:
        raise LexisgError(
            f"associate: no matching timestamps with max_diff {max_diff} s and "
            f"offset {offset} s"
        )
    return i_ref, i_est


# --- the differentiable core ---------------------------------------------------------


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """``sqrt`` with a zero (not NaN/inf) derivative at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _fit(mode: jax.Array, est: jax.Array, ref: jax.Array, w: jax.Array) -> jax.Array:
    """Parameters of the alignment for ``mode`` (0 none, 1 SE(3), 2 Sim(3)).

    ``lax.switch`` runs (and differentiates) only the selected branch, so a
    degenerate fit in an unused mode cannot leak NaN into the result or gradient.
    """
    def none(est, ref, w):
        return jnp.zeros(8, est.dtype).at[0].set(1.0)

    def se3(est, ref, w):
        return umeyama(est, ref, weights=w, with_scale=False).wxyz_xyz_logs

    def sim3(est, ref, w):
        return umeyama(est, ref, weights=w, with_scale=True).wxyz_xyz_logs

    return jax.lax.switch(mode, (none, se3, sim3), est, ref, w)


@jax.jit
def _ate_core(ref: jax.Array, est: jax.Array, mask: jax.Array, mode: jax.Array) -> AteResult:
    dtype = est.dtype
    w = mask.astype(dtype)
    n = jnp.sum(w)
    n_safe = jnp.maximum(n, 1.0)
    transform = Sim3(wxyz_xyz_logs=_fit(mode, est, ref, w))
    # evo's rank test on the cross-covariance (singular values > eps).
    mu_x = jnp.sum(w[:, None] * est, axis=0) / n_safe
    mu_y = jnp.sum(w[:, None] * ref, axis=0) / n_safe
    cov = jnp.einsum("n,ni,nj->ij", w, ref - mu_y, est - mu_x) / n_safe
    sv = jnp.linalg.svd(jax.lax.stop_gradient(cov), compute_uv=False)
    rank_ok = jnp.sum(sv > jnp.finfo(dtype).eps) >= 2
    valid = (n > 0) & ((mode == 0) | rank_ok)
    aligned = transform.apply(est)
    d = aligned - ref
    sq = jnp.where(mask, jnp.sum(d * d, axis=-1), 0.0)
    errors = _safe_sqrt(sq)
    sse = jnp.sum(sq)
    mean = jnp.sum(errors) / n_safe
    var = jnp.sum(jnp.where(mask, (errors - mean) ** 2, 0.0)) / n_safe
    big = jnp.asarray(jnp.inf, dtype)
    ordered = jnp.sort(jnp.where(mask, errors, big))
    n_int = jnp.sum(mask.astype(jnp.int32))
    lo = jnp.maximum((n_int - 1) // 2, 0)
    hi = jnp.maximum(n_int // 2, 0)
    median = 0.5 * (ordered[lo] + ordered[hi])
    return AteResult(
        rmse=_safe_sqrt(sse / n_safe),
        mean=mean,
        median=jnp.where(n_int > 0, median, 0.0),
        std=_safe_sqrt(var),
        min=jnp.where(n_int > 0, jnp.min(jnp.where(mask, errors, big)), 0.0),
        max=jnp.max(jnp.where(mask, errors, 0.0)),
        sse=sse,
        errors=errors,
        mask=mask,
        alignment=transform,
        num_pairs=n_int,
        valid=valid,
    )


def ate(
    ref: jax.Array | Sim3,
    est: jax.Array | Sim3,
    alignment: AlignMode = "sim3",
    mask: jax.Array | None = None,
) -> AteResult:
    """ATE of already matched poses; jit-able and differentiable w.r.t. ``est``.

    Parameters
    ----------
    ref, est:
        Matched reference and estimated poses (``Sim3`` with batch ``(M,)``) or
        positions ``(M, 3)``; only the translations enter the error.
    alignment:
        ``"sim3"`` (Umeyama with scale, evo ``-as``), ``"se3"`` (``-a``) or ``"none"``.
        The alignment is recomputed from ``est``, so gradients flow through it.
    mask:
        ``(M,)`` bool, false on padded entries (they are ignored everywhere).

    Returns
    -------
    AteResult
    """
    if alignment not in _MODES:
        raise LexisgError(f"alignment: must be one of {_MODES}, got {alignment!r}")
    ref_t = ref.translation() if isinstance(ref, Sim3) else jnp.asarray(ref)
    est_t = est.translation() if isinstance(est, Sim3) else jnp.asarray(est)
    if ref_t.ndim != 2 or ref_t.shape[-1] != 3 or ref_t.shape != est_t.shape:
        raise LexisgError(
            f"est: positions must be (M, 3) like ref, got {est_t.shape} and {ref_t.shape}"
        )
    dtype = jnp.result_type(est_t.dtype, ref_t.dtype)
    if mask is None:
        mask = jnp.ones(est_t.shape[0], dtype=bool)
    mask = jnp.asarray(mask, dtype=bool)
    if mask.shape != est_t.shape[:1]:
        raise LexisgError(f"mask: shape {mask.shape} does not match {est_t.shape[0]} pairs")
    mode = jnp.asarray(_MODES.index(alignment), dtype=jnp.int32)
    return _ate_core(ref_t.astype(dtype), est_t.astype(dtype), mask, mode)


def ate_trajectories(
    ref: Trajectory,
    est: Trajectory,
    alignment: AlignMode = "sim3",
    max_diff: float = 0.01,
    offset: float = 0.0,
    pad: bool = True,
) -> AteResult:
    """Associate ``est`` with ``ref`` like evo, then :func:`ate`.

    The matched pairs are padded to a power of two (``pad=True``) so repeated calls
    compile a bounded number of times. Raises :class:`LexisgError` if no pairs match
    or the alignment is degenerate (where evo raises too).
    """
    i_ref, i_est = associate(
        ref.stamps, est.stamps, max_diff, offset, num_ref=len(ref), num_est=len(est)
    )
    m = i_ref.shape[0]
    size = capacity_bucket(m) if pad else m
    ref_t = onp.zeros((size, 3))
    est_t = onp.zeros((size, 3))
    ref_t[:m] = ref.positions[i_ref]
    est_t[:m] = est.positions[i_est]
    mask = onp.arange(size) < m
    result = ate(ref_t, est_t, alignment=alignment, mask=mask)
    if not bool(result.valid):
        raise LexisgError(
            f"{est.name or 'estimate'}: degenerate {alignment} alignment onto "
            f"{ref.name or 'reference'} ({m} pairs): the matched positions do not span "
            "at least a line pair (cross-covariance rank < 2)"
        )
    return result


def ate_from_files(
    ref_path: str | PathLike,
    est_path: str | PathLike,
    fmt: Literal["tum", "kitti", "euroc"] = "tum",
    alignment: AlignMode = "sim3",
    max_diff: float = 0.01,
    offset: float = 0.0,
) -> AteResult:
    """ATE of two trajectory files, like ``evo_ape <fmt> ref est``.

    ``fmt="euroc"`` reads the reference as EuRoC ground-truth csv and the estimate
    as TUM, as ``evo_ape euroc`` does. ``alignment="sim3"`` corresponds to ``-as``,
    ``"se3"`` to ``-a``.
    """
    if fmt == "tum":
        ref, est = read_tum(ref_path), read_tum(est_path)
    elif fmt == "kitti":
        ref, est = read_kitti(ref_path), read_kitti(est_path)
    elif fmt == "euroc":
        ref, est = read_euroc_csv(ref_path), read_tum(est_path)
    else:
        raise LexisgError(f"fmt: must be 'tum', 'kitti' or 'euroc', got {fmt!r}")
    return ate_trajectories(ref, est, alignment=alignment, max_diff=max_diff, offset=offset)
