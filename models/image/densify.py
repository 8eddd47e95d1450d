"""Dense depth by plane-sweep stereo over neighbouring frames, in JAX.

For each reference frame, fronto-parallel planes at ``D`` depths (uniform in inverse
depth over the range the triangulated points span) are swept; for each plane the
``N`` nearest registered frames of the batch are warped into the reference view
(exact per-pixel projection, bilinear sampling) and compared by zero-mean normalised
cross-correlation over a square window. Costs ``1 - ZNCC`` are averaged over the
neighbours that see the pixel; the depth is the winner with a parabolic sub-plane
refinement, and the confidence is how far the winner's cost falls below the mean cost
of all planes (0 when the curve is flat, e.g. on texture-less walls; below 1, which marks the
triangulated pixels).

Why plane sweep: it is a few array operations per plane (no per-pixel iteration as
in PatchMatch), so one jitted function runs the whole batch, ``vmap``-ed over frames
(in chunks, to bound memory) and over planes, on CPU now and on a GPU unchanged.
The triangulated pixels keep their depth (confidence 1); pixels whose confidence is
below ``min_confidence`` get depth 0 (unknown).
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache, partial
from typing import Optional, Tuple

import jax
import numpy as np
from jax import numpy as jnp

__all__ = ["SweepOptions", "densify_depth", "plane_sweep"]


@dataclasses.dataclass(frozen=True)
class SweepOptions:
    planes: int = 32
    neighbours: int = 2
    window: int = 5
    min_confidence: float = 0.15
    chunk: int = 2
    """Reference frames per ``vmap`` chunk (memory: chunk x planes x neighbours x H x W)."""


def _box(x: jax.Array, k: int) -> jax.Array:
    """Mean over a ``k x k`` window (separable sums), the image extended by its edges."""
    pad = k // 2
    xp = jnp.pad(x, pad, mode="edge")
    s = jax.lax.reduce_window(xp, 0.0, jax.lax.add, (k, 1), (1, 1), "VALID")
    s = jax.lax.reduce_window(s, 0.0, jax.lax.add, (1, k), (1, 1), "VALID")
    return s / (k * k)


def _bilinear(img: jax.Array, u: jax.Array, v: jax.Array) -> Tuple[jax.Array, jax.Array]:
    h, w = img.shape
    inside = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    u = jnp.clip(u, 0, w - 1)
    v = jnp.clip(v, 0, h - 1)
    u0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, w - 2)
    v0 = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, h - 2)
    a, b = u - u0, v - v0
    val = ((1 - a) * (1 - b) * img[v0, u0] + a * (1 - b) * img[v0, u0 + 1]
           + (1 - a) * b * img[v0 + 1, u0] + a * b * img[v0 + 1, u0 + 1])
    return val, inside


def _zncc_cost(ref: jax.Array, mr: jax.Array, vr: jax.Array, warped: jax.Array, k: int) -> jax.Array:
    """``1 - ZNCC`` of ``warped`` against ``ref`` (its window mean ``mr`` and variance
    ``vr`` computed once per reference frame); 2 where either window is flat."""
    mw = _box(warped, k)
    vw = _box(warped * warped, k) - mw * mw
    cov = _box(ref * warped, k) - mr * mw
    zncc = cov / jnp.sqrt(jnp.maximum(vr * vw, 1e-10))
    textured = (vr > 1e-5) & (vw > 1e-5)
    return jnp.where(textured, 1.0 - zncc, 2.0)


@partial(jax.jit, static_argnames=("window",))
def plane_sweep(ref: jax.Array, nbrs: jax.Array, T_nr: jax.Array, nb_ok: jax.Array,
                K: jax.Array, depths: jax.Array, window: int = 7) -> Tuple[jax.Array, jax.Array]:
    """Depth and confidence ``(H, W)`` of one grey reference image.

    ``nbrs`` ``(N, H, W)`` grey neighbours, ``T_nr`` ``(N, 4, 4)`` reference-camera to
    neighbour-camera transforms, ``nb_ok`` ``(N,)`` bool, ``depths`` ``(D,)`` planes.
    """
    h, w = ref.shape
    # Pixel grid from a traced value, so XLA does not constant-fold the whole sweep.
    zero = ref[0, 0] * 0
    u = jnp.arange(w, dtype=ref.dtype)[None, :] + zero + jnp.zeros((h, 1), ref.dtype)
    v = jnp.arange(h, dtype=ref.dtype)[:, None] + zero + jnp.zeros((1, w), ref.dtype)
    rays = jnp.stack([u, v, jnp.ones_like(u)], -1) @ jnp.linalg.inv(K).T
    mr = _box(ref, window)
    vr = _box(ref * ref, window) - mr * mr

    def cost_at(d: jax.Array) -> jax.Array:
        X = rays * d  # (H, W, 3) in the reference camera

        def one(img, T, ok):
            Xn = X @ T[:3, :3].T + T[:3, 3]
            z = Xn[..., 2]
            px = Xn @ K.T
            zs = jnp.where(z > 1e-6, z, 1.0)
            val, inside = _bilinear(img, px[..., 0] / zs, px[..., 1] / zs)
            seen = inside & (z > 1e-6) & ok
            c = _zncc_cost(ref, mr, vr, jnp.where(seen, val, 0.0), window)
            return jnp.where(seen, c, 0.0), seen.astype(ref.dtype)

        c, s = jax.vmap(one)(nbrs, T_nr, nb_ok)
        n = s.sum(0)
        return jnp.where(n > 0, c.sum(0) / jnp.maximum(n, 1), 2.0)

    vol = jax.vmap(cost_at)(depths)  # (D, H, W)
    best = jnp.argmin(vol, axis=0)
    dcount = depths.shape[0]
    i0 = jnp.clip(best, 1, dcount - 2)
    take = lambda k: jnp.take_along_axis(vol, k[None], 0)[0]  # noqa: E731
    cm, c0, cp = take(i0 - 1), take(i0), take(i0 + 1)
    denom = cm - 2 * c0 + cp
    off = jnp.where(denom > 1e-9, 0.5 * (cm - cp) / jnp.maximum(denom, 1e-9), 0.0)
    off = jnp.where((best == i0), jnp.clip(off, -0.5, 0.5), 0.0)
    inv = 1.0 / depths
    step = inv[1] - inv[0]
    depth = 1.0 / (inv[best] + off * step)
    cmin = take(best)
    conf = jnp.clip(vol.mean(0) - cmin, 0.0, 0.99) * (cmin < 1.0)
    return depth, conf


@lru_cache(maxsize=None)
def _batched_sweep(window: int):
    """One jitted, frame-vmapped sweep per window size (compiled once per image size,
    chunk and neighbour count, not once per room)."""
    return jax.jit(jax.vmap(partial(plane_sweep, window=window), in_axes=(0, 0, 0, 0, None, None)))


def _grey(images: np.ndarray) -> np.ndarray:
    """Grey levels in ``[0, 1]``, float32 (the sweep runs in float32: image noise is far
    above its rounding, and it halves the time on a CPU)."""
    return (images.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0


def densify_depth(images: np.ndarray, T_wc: np.ndarray, K: np.ndarray, sparse: np.ndarray,
                  options: SweepOptions = SweepOptions(), targets: Optional[np.ndarray] = None
                  ) -> Tuple[np.ndarray, np.ndarray]:
    """Dense depth and confidence for ``(F, H, W, 3)`` uint8 frames with poses ``T_wc``.

    ``T_wc`` ``(F, 4, 4)`` camera-to-room (NaN for frames that did not register: their
    depth and confidence stay 0), ``K`` at the images' resolution, ``sparse``
    ``(F, H, W)`` triangulated depths (0 = none), which set the swept range and are kept.
    ``targets`` (``(F,)`` bool, default all): the frames to densify; the others keep
    their sparse depth (all registered frames still serve as neighbour views).
    """
    f, h, w, _ = images.shape
    reg = np.isfinite(T_wc).all(axis=(1, 2))
    depth = np.where(sparse > 0, sparse, 0.0)
    conf = (sparse > 0).astype(np.float64)
    vals = sparse[sparse > 0]
    regs = np.flatnonzero(reg)
    if vals.size < 10 or regs.size < 2:
        return depth, conf
    lo, hi = np.percentile(vals, 2) * 0.8, np.percentile(vals, 98) * 1.25
    depths = 1.0 / np.linspace(1.0 / lo, 1.0 / hi, options.planes)
    n = min(options.neighbours, regs.size - 1)
    allreg = regs
    grey = _grey(images)
    T_cw = np.linalg.inv(np.where(reg[:, None, None], T_wc, np.eye(4)))
    if targets is not None:
        regs = regs[np.asarray(targets, bool)[regs]]
        if regs.size == 0:
            return depth, conf
    nb_idx = np.zeros((regs.size, n), np.int64)
    for k, r in enumerate(regs):
        others = allreg[allreg != r]
        nb_idx[k] = others[np.argsort(np.abs(others - r), kind="stable")[:n]]
    T_nr = T_cw[nb_idx] @ T_wc[regs][:, None]
    sweep = _batched_sweep(options.window)
    # Pad to whole chunks (one compiled shape); padded rows have no valid neighbour.
    m = regs.size
    pad = (-m) % options.chunk
    rows = np.concatenate([regs, np.repeat(regs[:1], pad)])
    nb = np.concatenate([nb_idx, np.repeat(nb_idx[:1], pad, 0)])
    T_nr = np.concatenate([T_nr, np.repeat(T_nr[:1], pad, 0)])
    ok = np.arange(rows.size) < m
    out_d, out_c = [], []
    for s in range(0, rows.size, options.chunk):
        sl = slice(s, s + options.chunk)
        d, c = sweep(jnp.asarray(grey[rows[sl]]), jnp.asarray(grey[nb[sl]]), jnp.asarray(T_nr[sl], jnp.float32),
                     jnp.asarray(np.repeat(ok[sl, None], n, 1)), jnp.asarray(K, jnp.float32),
                     jnp.asarray(depths, jnp.float32))
        out_d.append(np.asarray(d))
        out_c.append(np.asarray(c))
    dd, cc = np.concatenate(out_d)[:m], np.concatenate(out_c)[:m]
    keep = cc >= options.min_confidence
    dense_d = np.where(keep, dd, 0.0)
    dense_c = np.where(keep, cc, 0.0)
    depth[regs] = np.where(sparse[regs] > 0, sparse[regs], dense_d)
    conf[regs] = np.where(sparse[regs] > 0, 1.0, dense_c)
    return depth, conf
