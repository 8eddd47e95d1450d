"""A tiny symbolic world and fake front ends for fast mapper tests (no renderer).

The camera walks along x through rooms ``room_length`` metres long (and back, for
revisits). Every image is 8 x 8 pixels and carries its frame id in pixel (0, 0), so
the fake models know which frame they see. The reconstructor returns ground truth
relative poses with a per-batch scale and optional noise; the cue encoder makes
frames near a room boundary look like "doorway". No test functions here.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as onp
from jax import numpy as jnp
from scipy.spatial.transform import Rotation

from lexisg_jax.protocols import InstanceMasks, PairEstimate, RoomReconstruction
from lexisg_jax.sim3 import Sim3

H = W = 8
FX = 6.0
WALL_Z = 2.0  # the fake world's one wall (cameras near z = 0 look along +z)


def _rng(tag: str, ids: Sequence[int], seed: int = 0) -> onp.random.Generator:
    h = hashlib.sha256(f"{tag}:{seed}:{','.join(map(str, ids))}".encode()).digest()
    return onp.random.default_rng(int.from_bytes(h[:8], "little"))


class FakeWorld:
    """``rooms`` visited in order (a list of room indices along x)."""

    def __init__(self, visits: Sequence[int] = (0, 1, 2), frames_per_room: int = 40,
                 room_length: float = 4.0, door_frames: int = 6) -> None:
        xs, rooms, cue = [], [], []
        for k, r in enumerate(visits):
            nxt = visits[k + 1] if k + 1 < len(visits) else r
            direction = 1.0 if nxt >= r else -1.0
            lo = r * room_length
            for f in range(frames_per_room):
                u = (f + 0.5) / frames_per_room
                x = lo + (u if direction > 0 else 1.0 - u) * room_length
                xs.append(x)
                rooms.append(r)
                near_exit = f >= frames_per_room - door_frames and k + 1 < len(visits)
                near_entry = f < 2 and k > 0
                cue.append(near_exit or near_entry)
        self.n = len(xs)
        self.room_ids = onp.asarray(rooms)
        self.cue = onp.asarray(cue)
        t = onp.arange(self.n)
        yaw = 0.3 * onp.sin(t / 7.0)
        rot = Rotation.from_euler("y", yaw[:, None])  # camera looks along z, turns about y (down)
        pos = onp.stack([onp.asarray(xs), 0.1 * onp.sin(t / 5.0), 0.05 * onp.cos(t / 3.0)], axis=1)
        q = rot.as_quat()  # xyzw
        self.poses = onp.concatenate([q[:, 3:], q[:, :3], pos, onp.zeros((self.n, 1))], axis=1)
        self.timestamps = t / 10.0

    def image(self, i: int) -> onp.ndarray:
        img = onp.full((H, W, 3), 90, onp.uint8)
        img[0, 0] = [i % 256, (i // 256) % 256, i // 65536]
        img[1:, :, int(self.room_ids[i]) % 3] = 160
        return img

    def images(self) -> onp.ndarray:
        return onp.stack([self.image(i) for i in range(self.n)])


def frame_of(image: onp.ndarray) -> int:
    px = onp.asarray(image)[0, 0].astype(onp.int64)
    return int(px[0] + 256 * px[1] + 65536 * px[2])


class FakeEncoder:
    """Text: transition prompts -> e0, interior -> e1. Image: cue / room signature."""

    dim = 12

    def __init__(self, world: FakeWorld, noise: float = 0.0) -> None:
        self.world = world
        self.noise = noise

    def encode_text(self, prompts: Sequence[str]):
        from lexisg_jax.rooms.cues import DEFAULT_TRANSITION_PROMPTS

        out = onp.zeros((len(prompts), self.dim))
        for k, p in enumerate(prompts):
            out[k, 0 if p in DEFAULT_TRANSITION_PROMPTS else 1] = 1.0
        return jnp.asarray(out)

    def encode_images(self, images):
        feats = []
        for img in onp.asarray(images if onp.asarray(images).dtype == onp.uint8 else onp.rint(onp.asarray(images) * 255).astype(onp.uint8)):
            i = frame_of(img)
            f = onp.zeros(self.dim)
            f[0 if self.world.cue[i] else 1] = 1.0
            f[2 + int(self.world.room_ids[i]) % (self.dim - 2)] = 2.0
            f += self.noise * _rng("cue", [i]).normal(size=self.dim)
            feats.append(f)
        return jnp.asarray(onp.stack(feats))


class FakeReconstructor:
    """Ground-truth relative poses, per-batch scale ``exp(N(0, scale_std))``,
    rotation noise growing with the distance from the anchor."""

    def __init__(self, world: FakeWorld, scale_std: float = 0.0, drift_deg_per_m: float = 0.0,
                 pair_rot_deg: float = 0.0, pair_trans: float = 0.0, seed: int = 0) -> None:
        self.world = world
        self.scale_std = scale_std
        self.drift = drift_deg_per_m
        self.pair_rot = pair_rot_deg
        self.pair_trans = pair_trans
        self.seed = seed
        self.calls = 0

    def _T(self, i: int) -> Sim3:
        return Sim3(jnp.asarray(self.world.poses[i]))

    def reconstruct(self, images, frame_ids) -> RoomReconstruction:
        self.calls += 1
        ids = onp.asarray(frame_ids)
        rng = _rng("rec", ids.tolist(), self.seed)
        s = float(onp.exp(rng.normal(0.0, self.scale_std))) if self.scale_std else 1.0
        t0 = self._T(int(ids[0])).inverse()
        params = []
        for k, i in enumerate(ids.tolist()):
            rel = onp.array((t0 @ self._T(i)).wxyz_xyz_logs)
            d = float(onp.linalg.norm(rel[4:7]))
            if self.drift and k:
                w = rng.normal(size=3) * onp.radians(self.drift) * d
                r = Rotation.from_rotvec(w) * Rotation.from_quat(onp.r_[rel[1:4], rel[0]])
                x, y, z, qw = r.as_quat()
                rel[:4] = [qw, x, y, z]
            rel[4:7] *= s
            params.append(rel)
        params = onp.asarray(params)
        params[0] = [1.0, 0, 0, 0, 0, 0, 0, 0]
        f = len(ids)
        k_mat = onp.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1.0]])
        uv = onp.stack(onp.meshgrid(onp.arange(W), onp.arange(H)), -1).reshape(-1, 2)
        rays = onp.c_[(uv - [W / 2, H / 2]) / FX, onp.ones(len(uv))]
        # Every camera sees one world wall, the plane z = WALL_Z (consistent across frames).
        depth = onp.zeros((f, H, W))
        for k, i in enumerate(ids.tolist()):
            q = self.world.poses[i]
            R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
            depth[k] = ((WALL_Z - q[6]) / (rays @ R[2])).reshape(H, W) * s
        pts, pf = [], []
        for k in range(f):
            cam = rays * depth[k].reshape(-1, 1)
            pts.append(onp.asarray(Sim3(jnp.asarray(params[k])).apply(jnp.asarray(cam))))
            pf.append(onp.full(len(cam), k, onp.int32))
        pts = onp.concatenate(pts)
        return RoomReconstruction(
            frame_ids=jnp.asarray(ids, jnp.int32), poses=Sim3(jnp.asarray(params)),
            depth=jnp.asarray(depth), intrinsics=jnp.asarray(onp.broadcast_to(k_mat, (f, 3, 3)).copy()),
            confidence=jnp.ones((f, H, W)), points=jnp.asarray(pts),
            point_colors=jnp.full((len(pts), 3), 0.5), point_frame=jnp.asarray(onp.concatenate(pf)),
            point_confidence=jnp.ones(len(pts)),
        )

    def relative_pose(self, images_p, images_q) -> PairEstimate:
        out = []
        for a, b in zip(onp.asarray(images_p), onp.asarray(images_q)):
            p, q = frame_of(a), frame_of(b)
            rel = onp.array((self._T(p).inverse() @ self._T(q)).wxyz_xyz_logs)
            rng = _rng("pair", [p, q], self.seed)
            if self.pair_rot:
                r = Rotation.from_rotvec(rng.normal(size=3) * onp.radians(self.pair_rot))
                r = r * Rotation.from_quat(onp.r_[rel[1:4], rel[0]])
                x, y, z, qw = r.as_quat()
                rel[:4] = [qw, x, y, z]
            rel[4:7] += rng.normal(size=3) * self.pair_trans
            out.append(rel)
        m = len(out)
        return PairEstimate(T_pq=Sim3(jnp.asarray(onp.asarray(out).reshape(m, 8))),
                            confidence=jnp.ones(m), valid=jnp.ones(m, bool))


class FailingReconstructor:
    """Wraps a reconstructor: raises for a batch containing ``raise_on``, returns NaN
    poses for a batch containing ``nan_on``."""

    def __init__(self, base: FakeReconstructor, raise_on: int | None = None, nan_on: int | None = None) -> None:
        self.base = base
        self.raise_on = raise_on
        self.nan_on = nan_on

    def reconstruct(self, images, frame_ids) -> RoomReconstruction:
        ids = onp.asarray(frame_ids).tolist()
        if self.raise_on in ids:
            raise RuntimeError("CUDA out of memory (simulated)")
        rec = self.base.reconstruct(images, frame_ids)
        if self.nan_on in ids:
            p = onp.array(rec.poses.wxyz_xyz_logs)
            p[1:] = onp.nan
            rec = RoomReconstruction(**{**rec.__dict__, "poses": Sim3(jnp.asarray(p))})
        return rec

    def relative_pose(self, images_p, images_q) -> PairEstimate:
        return self.base.relative_pose(images_p, images_q)


class UnregisteringReconstructor:
    """Wraps a reconstructor: frames for which ``unregistered(batch ids, frame id)`` holds
    come back as an image front-end marks a frame it could not register: NaN pose,
    zero depth, zero confidence, and no points."""

    def __init__(self, base: FakeReconstructor, unregistered) -> None:
        self.base = base
        self.unregistered = unregistered

    def reconstruct(self, images, frame_ids) -> RoomReconstruction:
        rec = self.base.reconstruct(images, frame_ids)
        ids = onp.asarray(frame_ids).tolist()
        bad = onp.asarray([bool(self.unregistered(ids, i)) for i in ids])
        if not bad.any():
            return rec
        p = onp.array(rec.poses.wxyz_xyz_logs)
        p[bad] = onp.nan
        depth, conf = onp.array(rec.depth), onp.array(rec.confidence)
        depth[bad] = 0.0
        conf[bad] = 0.0
        keep = ~bad[onp.asarray(rec.point_frame)]
        return RoomReconstruction(**{
            **rec.__dict__, "poses": Sim3(jnp.asarray(p)), "depth": jnp.asarray(depth),
            "confidence": jnp.asarray(conf), "points": rec.points[keep], "point_colors": rec.point_colors[keep],
            "point_frame": rec.point_frame[keep], "point_confidence": rec.point_confidence[keep]})

    def relative_pose(self, images_p, images_q) -> PairEstimate:
        return self.base.relative_pose(images_p, images_q)


class FakeSegmenter:
    """One object per room: the centre 2 x 2 pixels, label ``box<room>``."""

    def __init__(self, world: FakeWorld, dim: int = 4) -> None:
        self.world = world
        self.dim = dim

    def segment(self, images, frame_ids) -> InstanceMasks:
        ids = onp.asarray(frame_ids)
        rooms = sorted({int(self.world.room_ids[i]) for i in ids})
        masks = onp.zeros((len(ids), H, W), onp.int32)
        first = {}
        for k, i in enumerate(ids.tolist()):
            r = rooms.index(int(self.world.room_ids[i]))
            masks[k, 3:5, 3:5] = r + 1
            first.setdefault(r, k)
        feats = onp.zeros((len(rooms), self.dim))
        for r in range(len(rooms)):
            feats[r, rooms[r] % self.dim] = 1.0
        return InstanceMasks(
            frame_ids=jnp.asarray(ids, jnp.int32), masks=jnp.asarray(masks), features=jnp.asarray(feats),
            track_ids=jnp.asarray(rooms, jnp.int32), first_frame=jnp.asarray([first[r] for r in range(len(rooms))], jnp.int32),
            scores=jnp.ones(len(rooms)), labels=tuple(f"box{r}" for r in rooms),
        )


def run_fake(world: FakeWorld, reconstructor=None, config=None, segmenter=True, encoder_noise=0.0):
    """Map the whole fake stream; returns the MapResult."""
    from lexisg_jax.mapper.config import MapperConfig
    from lexisg_jax.mapper.streaming import StreamingMapper

    rec = reconstructor or FakeReconstructor(world)
    mapper = StreamingMapper(rec, FakeEncoder(world, encoder_noise), FakeSegmenter(world) if segmenter else None,
                             config or MapperConfig(min_room_length=10, persistence=3))
    images = world.images()
    for i in range(world.n):
        mapper.add_frame(images[i], i, float(world.timestamps[i]))
    return mapper.finish()
