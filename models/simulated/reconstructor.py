"""The simulated reconstructor: batches and pairs from ground truth with model-like
errors (``Reconstructor`` protocol)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence, Tuple

import numpy as np
from jax import numpy as jnp
from scipy.spatial.transform import Rotation

from lexisg_jax.errors import field_error
from lexisg_jax.protocols import PairEstimate, RoomReconstruction
from lexisg_jax.sim3 import Sim3

from .frames import _frame_ids_np, _images_np, _params_from_matrices, _SimulatedModel
from .noise import _rng


@dataclass(frozen=True)
class SimulationRecord:
    """What the simulation drew for one ``reconstruct`` call (for tests and diagnosis)."""

    frame_ids: np.ndarray
    scale: float
    failed: bool
    rotation_errors: np.ndarray  # (F, 3) rotation vectors (rad) applied
    translation_errors: np.ndarray  # (F, 3) metres, before scaling
    anchor_distances: np.ndarray  # (F,) metres
    depth_log_errors: np.ndarray  # (F, H, W) (0 where no depth)
    outliers: np.ndarray  # (F, H, W) bool



class SimulatedReconstructor(_SimulatedModel):
    """Simulated feed-forward reconstruction (``Reconstructor`` protocol)."""

    name = "simulated-reconstructor"

    def reconstruct(self, images: Any, frame_ids: Any) -> RoomReconstruction:
        return self.reconstruct_with_record(images, frame_ids)[0]

    def reconstruct_with_record(self, images: Any, frame_ids: Any) -> Tuple[RoomReconstruction, SimulationRecord]:
        imgs = _images_np(images, "images")
        ids = _frame_ids_np(frame_ids, imgs.shape[0], self.source)
        cam = self.source.camera
        if imgs.shape[1:3] != (cam.height, cam.width):
            raise field_error("images", None, f"size {imgs.shape[2]}x{imgs.shape[1]}, source frames are "
                              f"{cam.width}x{cam.height}")
        self._index.register(ids, imgs)
        nz = self.noise
        rng = _rng(nz.seed, "reconstruct", ids)
        F = len(ids)
        T = np.asarray(self.source.poses_c2w)[ids]
        rel = np.linalg.inv(T[0]) @ T
        rel[0] = np.eye(4)
        dist = np.linalg.norm(rel[:, :3, 3], axis=1)
        scale = float(np.exp(rng.normal(0.0, nz.scale_log_std))) if nz.scale_log_std > 0 else 1.0
        rot_err = rng.normal(size=(F, 3)) * np.radians(nz.rotation_drift) * dist[:, None]
        trans_err = rng.normal(size=(F, 3)) * nz.translation_drift * dist[:, None]
        noisy = rel.copy()
        if nz.rotation_drift > 0:
            noisy[:, :3, :3] = Rotation.from_rotvec(rot_err).as_matrix() @ rel[:, :3, :3]
        noisy[:, :3, 3] = (rel[:, :3, 3] + trans_err) * scale
        noisy[0] = np.eye(4)
        noisy = self._register_visits(ids, rel, noisy, rng)

        depth_gt = np.stack([np.asarray(self.source.depth(int(i)), dtype=np.float64) for i in ids])
        valid = depth_gt > 0
        shape = depth_gt.shape
        log_err = np.zeros(shape)
        outliers = np.zeros(shape, bool)
        if nz.depth_log_std > 0:
            log_err = rng.normal(0.0, nz.depth_log_std, shape)
        if nz.depth_outlier_prob > 0:
            outliers = (rng.random(shape) < nz.depth_outlier_prob) & valid
            log_err = np.where(outliers, rng.normal(0.0, nz.depth_outlier_log_std, shape), log_err)
        log_err = np.where(valid, log_err, 0.0)
        depth = depth_gt * np.exp(log_err) * scale if (nz.depth_log_std > 0 or nz.depth_outlier_prob > 0 or scale != 1.0) else depth_gt.copy()
        if nz.depth_log_std > 0:
            conf = 1.0 + 9.0 * np.exp(-np.abs(log_err) / (3.0 * nz.depth_log_std))
        else:
            conf = np.where(outliers, 1.0, 10.0)
        conf = np.where(valid, conf, 0.0)
        failed = bool(rng.random() < nz.failure_prob) if nz.failure_prob > 0 else False

        # Room points from every stride-th pixel.
        s = nz.point_stride
        rays = cam.pixel_rays()[::s, ::s].reshape(-1, 3)
        pts, cols, pf, pc = [], [], [], []
        for f in range(F):
            d = depth[f, ::s, ::s].reshape(-1)
            keep = d > 0
            pc_cam = rays[keep] * d[keep, None]
            pts.append(pc_cam @ noisy[f, :3, :3].T + noisy[f, :3, 3])
            rgb = imgs[f, ::s, ::s].reshape(-1, 3)[keep]
            cols.append(rgb.astype(np.float64) / 255.0 if imgs.dtype == np.uint8 else rgb.astype(np.float64))
            pf.append(np.full(int(keep.sum()), f, np.int32))
            pc.append(conf[f, ::s, ::s].reshape(-1)[keep])
        points = np.concatenate(pts)
        params = _params_from_matrices(noisy)
        params[0] = [1.0, 0, 0, 0, 0, 0, 0, 0]
        if failed:
            params[1:] = np.nan
            depth = np.full(shape, np.nan)
            conf = np.zeros(shape)
            points = np.full_like(points, np.nan)
        K = np.broadcast_to(cam.K, (F, 3, 3)).copy()
        recon = RoomReconstruction(
            frame_ids=jnp.asarray(ids, dtype=jnp.int32),
            poses=Sim3(wxyz_xyz_logs=jnp.asarray(params)),
            depth=jnp.asarray(depth),
            intrinsics=jnp.asarray(K),
            confidence=jnp.asarray(conf),
            points=jnp.asarray(points),
            point_colors=jnp.asarray(np.concatenate(cols)),
            point_frame=jnp.asarray(np.concatenate(pf)),
            point_confidence=jnp.asarray(np.concatenate(pc)),
        )
        record = SimulationRecord(ids, scale, failed, rot_err, trans_err, dist, log_err, outliers)
        return recon, record

    def _register_visits(self, ids: np.ndarray, rel: np.ndarray, noisy: np.ndarray,
                         rng: np.random.Generator) -> np.ndarray:
        """A batch of several visits (runs of frame ids split at gaps over
        ``visit_gap`` times the median gap) is registered visit by visit from its own
        content: a visit whose surfaces the earlier visits saw (co-visibility, from the
        depth maps, at least ``min_covisibility``) gets a small extra error; one that
        shares too little is placed with a gross error (a yaw of 20-180 deg and a metre
        scale offset), as a model fusing unrelated views would."""
        nz = self.noise
        gaps = np.diff(ids)
        if len(ids) < 3 or nz.visit_gap <= 0:
            return noisy
        cut = np.flatnonzero(gaps > nz.visit_gap * max(float(np.median(gaps)), 1.0)) + 1
        if not len(cut):
            return noisy
        bounds = [0, *cut.tolist(), len(ids)]
        out = noisy.copy()
        for v in range(1, len(bounds) - 1):
            sel = np.arange(bounds[v], bounds[v + 1])
            covis = self.covisibility(ids[:bounds[v]], ids[sel])
            if covis >= nz.min_covisibility:
                ang = rng.normal(size=3) * np.radians(nz.visit_rotation_std)
                off = rng.normal(size=3) * nz.visit_translation_std
            else:
                yaw = float(rng.uniform(np.radians(20), np.pi)) * (1 if rng.random() < 0.5 else -1)
                ang = np.array([0.0, -yaw, 0.0])  # about the anchor camera's vertical (-y)
                off = rng.normal(size=3) * 1.0
            E = np.eye(4)
            E[:3, :3] = Rotation.from_rotvec(ang).as_matrix()
            c = out[sel[0], :3, 3]
            E[:3, 3] = c - E[:3, :3] @ c + off
            out[sel] = E @ out[sel]
        return out

    def covisibility(self, ids_a: Sequence[int], ids_b: Sequence[int], stride: int = 8) -> float:
        """Share of the surface points seen by frames ``ids_b`` (depth maps, every
        ``stride``-th pixel) that some frame of ``ids_a`` sees too: in view, depth
        within 5 %, the same surface (instance id) at that pixel."""
        cam = self.source.camera
        poses = np.asarray(self.source.poses_c2w)
        rays = cam.pixel_rays()[::stride, ::stride].reshape(-1, 3)
        pts, inst = [], []
        for i in ids_b:
            d = np.asarray(self.source.depth(int(i)))[::stride, ::stride].reshape(-1)
            k = d > 0
            pts.append((rays[k] * d[k, None]) @ poses[int(i)][:3, :3].T + poses[int(i)][:3, 3])
            inst.append(np.asarray(self.source.instance(int(i)))[::stride, ::stride].reshape(-1)[k])
        if not pts:
            return 0.0
        P = np.concatenate(pts)
        I = np.concatenate(inst)
        seen = np.zeros(len(P), bool)
        for j in ids_a:
            T = poses[int(j)]
            pc = (P - T[:3, 3]) @ T[:3, :3]
            z = pc[:, 2]
            ok = z > 1e-6
            uv = np.full((len(P), 2), -1.0)
            uv[ok] = cam.project(pc[ok])
            u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            ok &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            dj = np.asarray(self.source.depth(int(j)))
            ij = np.asarray(self.source.instance(int(j)))
            ok[ok] &= (np.abs(dj[v[ok], u[ok]] - z[ok]) <= 0.05 * z[ok]) & (ij[v[ok], u[ok]] == I[ok])
            seen |= ok
        return float(seen.mean()) if len(P) else 0.0

    def relative_pose(self, images_p: Any, images_q: Any) -> PairEstimate:
        ip = _images_np(images_p, "images_p")
        iq = _images_np(images_q, "images_q")
        if ip.shape[0] != iq.shape[0]:
            raise field_error("images_q", None, f"{iq.shape[0]} images for {ip.shape[0]} in images_p")
        p = [self._index.lookup(im, f"images_p[{k}]") for k, im in enumerate(ip)]
        q = [self._index.lookup(im, f"images_q[{k}]") for k, im in enumerate(iq)]
        return self.relative_pose_ids(p, q)

    def relative_pose_ids(self, p_ids: Sequence[int], q_ids: Sequence[int]) -> PairEstimate:
        """``relative_pose`` for frames given by id."""
        nz = self.noise
        P, Q = np.asarray(p_ids, np.int64), np.asarray(q_ids, np.int64)
        poses = np.asarray(self.source.poses_c2w)
        M = len(P)
        out = np.zeros((M, 4, 4))
        valid = np.zeros(M, bool)
        conf = np.zeros(M)
        for m in range(M):
            rng = _rng(nz.seed, "pair", (P[m], Q[m]))
            T = np.linalg.inv(poses[P[m]]) @ poses[Q[m]]
            angle = np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0)))  # optical axes
            s = float(np.exp(rng.normal(0.0, nz.pair_scale_log_std))) if nz.pair_scale_log_std > 0 else 1.0
            w = rng.normal(size=3) * np.radians(nz.pair_rotation_std)
            e = rng.normal(size=3) * nz.pair_translation_std
            fail = rng.random() < nz.pair_failure_prob or angle > nz.pair_max_angle
            N = T.copy()
            if nz.pair_rotation_std > 0:
                N[:3, :3] = Rotation.from_rotvec(w).as_matrix() @ T[:3, :3]
            N[:3, 3] = (T[:3, 3] + e) * s
            out[m] = N
            valid[m] = not fail
            conf[m] = 0.0 if fail else float(np.exp(-angle / 90.0))
        params = _params_from_matrices(out) if M else np.zeros((0, 8))
        params[~valid] = np.nan
        return PairEstimate(
            T_pq=Sim3(wxyz_xyz_logs=jnp.asarray(params)),
            confidence=jnp.asarray(conf),
            valid=jnp.asarray(valid),
        )
