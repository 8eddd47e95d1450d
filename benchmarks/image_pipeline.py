"""The image-only front-end end to end, beside the simulated one, on seeded synthetic worlds.

Run from the repository root (needs the ``image`` extra)::

    python benchmarks/image_pipeline.py --quick                       # 2 worlds of 3 rooms
    python benchmarks/image_pipeline.py --scenes 10 --rooms 5         # the many-world run
    # the same worlds split over two processes, then one report:
    python benchmarks/image_pipeline.py --first-seed 1 --scenes 5 --rooms 5 --json a.json
    python benchmarks/image_pipeline.py --first-seed 6 --scenes 5 --rooms 5 --json b.json
    python benchmarks/image_pipeline.py --rooms 5 --merge-json a.json b.json

Per world (seed ``s``: world and walkthrough seeded by ``s``; textured, lit procedural
apartments rendered by ray casting, i.e. SIMULATED worlds), both front ends map the
same rendered frames with the same mapper (rooms mode, loop closure on, objects off):

* ``image``: :mod:`models.image` from the pixels alone (COLMAP per room batch of at
  most 60 frames, the batch of ``lexisg run``; each model cut to the part its consecutive
  frames' matches support; plane-sweep depth whose pixels join the room clouds,
  pixel-novelty room cues); intrinsics given (the renderer's camera), as a calibrated
  camera would be;
  consecutive rooms without a valid pair linked by a motion prior
  (``MapperConfig.weak_edge_prior``), or with ``--boundary-window on`` first by one
  reconstruction of their boundary window where it registers frames of both and agrees
  with the chained turns (``MapperConfig.boundary_window``), optionally a length cut
  (``--max-room-frames``);
* ``simulated``: :mod:`models.simulated` (ground truth with model-like noise), batch 60.

Metrics (``benchmarks/paper_tables.py``'s functions): keyframe ATE RMSE after a Sim(3)
alignment (evo's method); chamfer distance per GT room (mean over rooms); room
precision / recall, Hydra's and HOV-SG's variants, over spaces (rooms that a length cut
split are one space: ``MapResult.room_groups``); for the image front end also the
share of room-batch frames that registered (reconstruction calls on frames an earlier call
already held, boundary windows and merges, are timed but not counted; the share over every
call is reported beside it) and the per-room reconstruction ATE after a
Sim(3) alignment of that room's poses alone, as a share of the room's diagonal (room of
most of the batch's frames; median over rooms). Frames/s: stream frames over the wall
time of the mapping call (front end + mapper; rendering excluded). The ground truth
scores results only; nothing in the image path reads it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import platform
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as onp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402,F401  (before pycolmap)

from paper_tables import build_scene, chamfer_rooms, room_metrics, RunResult  # noqa: E402

from lexisg_jax.mapper.batch import map_sequence  # noqa: E402
from lexisg_jax.mapper.config import MapperConfig  # noqa: E402
from lexisg_jax.mapper.evaluation import score_map  # noqa: E402
from models.image.frontend import make_image_frontend  # noqa: E402
from models.simulated import SimulatedNoise, make_simulated_frontend  # noqa: E402

from lexisg_jax.cli.common import IMAGE_BATCH, IMAGE_BOUNDARY_WINDOW, IMAGE_WEAK_EDGE_PRIOR  # noqa: E402
IMAGE_MAPPER = {"max_room_frames": 0, "pair_frames": 3, "weak_edge_prior": IMAGE_WEAK_EDGE_PRIOR,
                "boundary_window": IMAGE_BOUNDARY_WINDOW}  # as in run and demo
"""Mapper settings of the image column beside the batch size (``--max-room-frames``,
``--pair-frames``): no length cut by default (on the development world with 24-frame batches,
cuts at 24 and 40 frames registered more frames, 94 % at 24, but gave no better map ATE,
3.6 and 3.9 m against 3.1 m without, at 2-3x the time);
consecutive rooms without a valid pair are linked by a motion prior instead of the identity."""


def _sim3_rmse(est: onp.ndarray, gt: onp.ndarray) -> float:
    """RMSE of camera centres after the Umeyama Sim(3) of ``est`` onto ``gt`` (N, 3)."""
    a, b = est - est.mean(0), gt - gt.mean(0)
    U, S, Vt = onp.linalg.svd(b.T @ a / len(a))
    D = onp.eye(3)
    D[2, 2] = onp.sign(onp.linalg.det(U @ Vt))
    R = U @ D @ Vt
    var = (a ** 2).sum(1).mean()
    s = onp.trace(onp.diag(S) @ D) / var if var > 0 else 0.0
    e = b - s * a @ R.T
    return float(onp.sqrt((e ** 2).sum(1).mean()))


class RoomLog:
    """Wraps a reconstructor: per batch, registered frames and room ATE / diagonal."""

    def __init__(self, inner: Any, scene: Any) -> None:
        self._inner, self._scene = inner, scene
        self.batches: List[Dict[str, float]] = []
        self.seconds: Dict[str, float] = {"reconstruct": 0.0, "sfm": 0.0, "densify": 0.0, "pairs": 0.0}
        self.counts: Dict[str, int] = {}
        self._seen: set = set()
        self.rereconstructions = 0
        self.all_calls = [0, 0]  # registered and given frames over every call
        """Calls on frames that earlier calls already held (boundary windows, merges): timed,
        not counted in the registered share or the room ATE."""

    def _report(self, t0: float) -> None:
        self.seconds["reconstruct"] += time.perf_counter() - t0
        rep = getattr(self._inner, "last_report", None)
        for k, v in ((rep.seconds or {}) if rep is not None else {}).items():
            self.seconds[k] = self.seconds.get(k, 0.0) + v
        for k, v in ((rep.counts or {}) if rep is not None else {}).items():
            self.counts[k] = self.counts.get(k, 0) + v

    def reconstruct(self, images, frame_ids):
        ids = onp.asarray(frame_ids)
        t0 = time.perf_counter()
        try:
            recon = self._inner.reconstruct(images, frame_ids)
        except Exception:
            self._report(t0)
            self.all_calls[1] += len(ids)
            if self._seen.issuperset(ids.tolist()):
                self.rereconstructions += 1
                raise
            self._seen.update(ids.tolist())
            self.batches.append({"frames": len(ids), "registered": 0, "ate_share": onp.nan})
            raise
        self._report(t0)
        T = onp.asarray(recon.poses.as_matrix())
        ok = onp.isfinite(T).all(axis=(1, 2))
        seen = self._seen.issuperset(ids.tolist())
        self._seen.update(ids.tolist())
        self.all_calls[0] += int(ok.sum())
        self.all_calls[1] += len(ids)
        if seen:  # a boundary window or a merge: frames a room batch already holds
            self.rereconstructions += 1
            return recon
        entry = {"frames": len(ids), "registered": int(ok.sum()), "ate_share": onp.nan}
        if ok.sum() >= 3:
            gt = self._scene.walk.poses_c2w[ids[ok]]
            rid = onp.bincount(onp.asarray(self._scene.walk.room_ids)[ids]).argmax()
            box = [r for r in self._scene.world.plan.rooms if r.id == rid][0].box(self._scene.world.plan.height)
            diag = float(onp.linalg.norm(box.extents))
            entry["ate_share"] = _sim3_rmse(T[ok, :3, 3], gt[:, :3, 3]) / diag
        self.batches.append(entry)
        return recon

    def relative_pose(self, images_p, images_q):
        t0 = time.perf_counter()
        try:
            return self._inner.relative_pose(images_p, images_q)
        finally:
            self.seconds["pairs"] += time.perf_counter() - t0

    def __getattr__(self, name: str) -> Any:
        """The inner front end's optional capabilities (``relative_rotation`` of a
        :class:`~lexisg_jax.protocols.TurnEstimator`, timed with the pairs), so the
        mapper sees what the unwrapped front end offers."""
        inner = self.__dict__.get("_inner")
        if name != "relative_rotation" or inner is None:
            raise AttributeError(name)
        method = getattr(inner, name)

        def timed(images_p, images_q):
            t0 = time.perf_counter()
            try:
                return method(images_p, images_q)
            finally:
                self.seconds["pairs"] += time.perf_counter() - t0
        return timed


class CueLog:
    """Wraps a cue encoder: wall seconds spent encoding."""

    def __init__(self, inner: Any) -> None:
        self._inner, self.seconds = inner, 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def encode_images(self, images):
        t0 = time.perf_counter()
        try:
            return self._inner.encode_images(images)
        finally:
            self.seconds += time.perf_counter() - t0


def run_front_end(scene: Any, name: str, base: MapperConfig) -> Dict[str, Any]:
    t_cam = scene.seq.camera
    if name == "image":
        fe = make_image_frontend(intrinsics=(t_cam.fx, t_cam.fy, t_cam.cx, t_cam.cy))
        rec, cues = RoomLog(fe.reconstructor, scene), CueLog(fe.cue_encoder)
        cfg = dataclasses.replace(base, max_batch=IMAGE_BATCH, **IMAGE_MAPPER)
    else:
        fe = make_simulated_frontend(scene.seq, dataclasses.replace(SimulatedNoise(seed=scene.seed), failure_prob=0.0))
        rec, cues, cfg = fe.reconstructor, fe.cue_encoder, base
    run = RunResult(name)
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            run.result = map_sequence(scene.images, rec, cues, None, cfg, timestamps=scene.walk.timestamps)
        except Exception as err:  # a failed run is a table entry, not a crash
            run.error = f"{type(err).__name__}: {err}"
    run.seconds = time.perf_counter() - t0
    cpu = time.process_time() - c0
    out: Dict[str, Any] = {"frames": int(scene.images.shape[0]), "seconds": run.seconds, "cpu_seconds": cpu,
                           "fps": scene.images.shape[0] / run.seconds, "cpu_fps": scene.images.shape[0] / cpu,
                           "load": _load(), "error": run.error}
    if isinstance(rec, RoomLog):
        stages = dict(rec.seconds, cues=cues.seconds)
        stages["mapper (rest)"] = run.seconds - rec.seconds["reconstruct"] - rec.seconds["pairs"] - cues.seconds
        out["stages"] = stages
        out["counts"] = dict(rec.counts)
        fr = sum(b["frames"] for b in rec.batches)
        out["registered"] = sum(b["registered"] for b in rec.batches) / fr if fr else 0.0
        out["registered_all_calls"] = rec.all_calls[0] / rec.all_calls[1] if rec.all_calls[1] else 0.0
        out["rereconstructions"] = rec.rereconstructions
        shares = [b["ate_share"] for b in rec.batches if onp.isfinite(b["ate_share"])]
        out["room_ate_share"] = float(onp.median(shares)) if shares else None
    if run.result is not None and run.result.live_rooms():
        run.scores = score_map(run.result, scene.walk.timestamps, scene.walk.poses_c2w)
        out["ate"] = float(run.scores.ate_rmse)
        ch = [v[0] for v in chamfer_rooms(scene, run, icp=False).values() if v is not None]
        out["chamfer"] = float(onp.mean(ch)) if ch else None
        out.update(room_metrics(scene, run))
        out["edge_errors"] = edge_errors(run.result, scene.walk.poses_c2w)
        out["edge_notes"] = [e.note[:200] for e in run.result.live_edges() if e.note]
        out["merges"] = sum(1 for r in run.result.rooms if r.merged_from)
        out["merge_rejections"] = [why[:120] for _, _, why in run.result.merge_rejections]
        out["edges_over_10deg"] = sum(rot > 10.0 for v in out["edge_errors"].values() for rot, _ in v)
        out["live_rooms"] = len(run.result.live_rooms())
        out["failed_rooms"] = len(run.result.failed_rooms())
    return out


EDGE_KINDS = ("pairs", "boundary window", "motion prior, consecutive rooms", "over a failed room", "merge")


def _edge_kind(note: str) -> str:
    if not note:
        return "pairs"
    if note.startswith("boundary window"):
        return "boundary window"
    if note.startswith("weak edge"):
        return "motion prior, consecutive rooms"
    if note.startswith("re-estimated"):
        return "merge"
    return "over a failed room"


def _room_fit(frame_ids: onp.ndarray, local_poses: onp.ndarray, gt: onp.ndarray) -> Optional[onp.ndarray]:
    """Room-to-world Sim(3) matrix of one room against the ground truth: the rotation
    from the cameras' orientations, scale and translation from their centres; None with
    fewer than two frames or no spread of the centres."""
    from lexisg_jax.sim3 import Sim3

    if frame_ids.size < 2 or local_poses.shape[0] != frame_ids.size:
        return None
    T = onp.asarray(Sim3(onp.asarray(local_poses, onp.float64)).as_matrix())
    a, b = T[:, :3, 3], gt[frame_ids, :3, 3]
    U, _, Vt = onp.linalg.svd(sum(gt[i, :3, :3] @ T[k, :3, :3].T for k, i in enumerate(frame_ids)))
    R = U @ onp.diag([1.0, 1.0, onp.linalg.det(U @ Vt)]) @ Vt
    ac, bc = a - a.mean(0), b - b.mean(0)
    if (ac ** 2).sum() < 1e-9:
        return None
    scale = float((bc * (ac @ R.T)).sum() / (ac ** 2).sum())
    W = onp.eye(4)
    W[:3, :3], W[:3, 3] = scale * R, b.mean(0) - scale * R @ a.mean(0)
    return W


def edge_errors(result: Any, gt_c2w: onp.ndarray) -> Dict[str, List[List[float]]]:
    """Per kind of live transition edge (:data:`EDGE_KINDS`), ``[rotation error (deg),
    translation error (m)]`` of each edge against the relative pose of its two rooms' own
    ground-truth fits (:func:`_room_fit`); edges of a room without a fit are left out."""
    from lexisg_jax.graph import EdgeKind
    from lexisg_jax.sim3 import Sim3

    fits = {r.id: _room_fit(onp.asarray(r.frame_ids), onp.asarray(r.local_poses), gt_c2w)
            for r in result.live_rooms()}
    out: Dict[str, List[List[float]]] = {k: [] for k in EDGE_KINDS}
    for e in result.live_edges():
        wa, wb = fits.get(e.a), fits.get(e.b)
        if e.kind != EdgeKind.TRANSITION or wa is None or wb is None:
            continue
        z = onp.asarray(Sim3(onp.asarray(e.measured, onp.float64)).as_matrix())
        z_gt = onp.linalg.inv(wa) @ wb
        r_m, r_g = (m[:3, :3] / onp.cbrt(onp.linalg.det(m[:3, :3])) for m in (z, z_gt))
        rot = float(onp.degrees(onp.arccos(onp.clip((onp.trace(r_m.T @ r_g) - 1.0) / 2.0, -1.0, 1.0))))
        out[_edge_kind(e.note)].append([rot, float(onp.linalg.norm(wa[:3, :3] @ (z[:3, 3] - z_gt[:3, 3])))])
    return out


def _cached_scene(seed: int, args: argparse.Namespace) -> Any:
    """:func:`paper_tables.build_scene`, pickled under ``--scene-cache`` when given."""
    if not args.scene_cache:
        return build_scene(seed, args)
    path = Path(args.scene_cache) / f"scene_{seed}_{args.rooms}_{args.width}x{args.height}_{args.fps:g}.pkl"
    if path.exists():
        with open(path, "rb") as fh:
            return pickle.load(fh)
    scene = build_scene(seed, args)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(scene, fh)
    return scene


def _load() -> float:
    """1-minute load average (NaN where unknown)."""
    try:
        return float(open("/proc/loadavg").read().split()[0])
    except OSError:
        return float("nan")


def _stats(vals: List[Optional[float]], worst: str) -> str:
    v = onp.array([x for x in vals if x is not None and onp.isfinite(x)], float)
    if v.size == 0:
        return "X"
    w = v.max() if worst == "max" else v.min()
    return f"{v.mean():.3f} ± {v.std():.3f} (median {onp.median(v):.3f}, worst {w:.3f}; {v.size}/{len(vals)})"


def front_end_table(per: Dict[int, Dict[str, Dict[str, Any]]], names: List[str]) -> List[str]:
    """Markdown: one column per front end (mean, spread, worst over the worlds of ``per``,
    seed -> front end -> :func:`run_front_end`'s dict), then where the image front end's
    time goes."""
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    rows = [("keyframe ATE RMSE (m)", "ate", "max"), ("chamfer (m, mean over rooms)", "chamfer", "max"),
            ("Hydra room precision", "hydra_p", "min"), ("Hydra room recall", "hydra_r", "min"),
            ("HOV-SG room precision", "hovsg_p", "min"), ("HOV-SG room recall", "hovsg_r", "min"),
            ("registered-frame share (room batches)", "registered", "min"),
            ("registered-frame share (every reconstruction call)", "registered_all_calls", "min"),
            ("reconstruction calls on frames already held (windows, merges)", "rereconstructions", "max"),
            ("room ATE / room diagonal (median)", "room_ate_share", "max"),
            ("transition edges more than 10 degrees off", "edges_over_10deg", "max"),
            ("rooms in the map", "live_rooms", "min"), ("loop-closure merges accepted", "merges", "min"), ("failed rooms", "failed_rooms", "max"),
            ("frames/s (front end + mapper), wall", "fps", "min"),
            ("frames/s (front end + mapper), CPU time", "cpu_fps", "min"),
            ("load average during the run (1 min, at its end)", "load", "max")]
    for label, key, worst in rows:
        lines.append(f"| {label} | " + " | ".join(_stats([per[s][n].get(key) for s in per if n in per[s]], worst)
                                                  for n in names) + " |")
    lines.append("")
    lines.append("Entries: mean ± standard deviation (median, worst; worlds with a value / worlds). X: no value.")
    for n in names:
        runs = [per[s_][n] for s_ in per if n in per[s_] and per[s_][n].get("edge_errors")]
        if not runs:
            continue
        lines += ["", f"Transition edges of the `{n}` column against the ground truth, all worlds together "
                  "(each edge against the relative pose of its two rooms' own Sim(3) fits to the ground truth):", "",
                  "| link | edges | rotation error, median (deg) | worst (deg) | over 10 deg | translation error, "
                  "median (m) |", "|---|---|---|---|---|---|"]
        for kind in EDGE_KINDS:
            v = onp.asarray([x for r in runs for x in r["edge_errors"].get(kind, [])], float).reshape(-1, 2)
            v = v[onp.isfinite(v).all(axis=1)]  # an edge whose room fit is degenerate has no error
            if v.shape[0]:
                lines.append(f"| {kind} | {v.shape[0]} | {onp.median(v[:, 0]):.1f} | {v[:, 0].max():.1f} | "
                             f"{int((v[:, 0] > 10).sum())} | {onp.median(v[:, 1]):.2f} |")
    staged = [per[s_]["image"] for s_ in per if "image" in per[s_] and per[s_]["image"].get("stages")]
    if staged:
        frames = sum(r["frames"] for r in staged)
        keys = list(staged[0]["stages"])
        lines += ["", "Where the image front end's wall time goes (all worlds together; ms per stream frame):", "",
                  "| stage | ms per frame | share |", "|---|---|---|"]
        total = sum(r["seconds"] for r in staged)
        for k in keys:
            v = sum(r["stages"].get(k, 0.0) for r in staged)
            lines.append(f"| {k} | {1000 * v / frames:.0f} | {100 * v / total:.0f} % |")
        lines.append(f"| total | {1000 * total / frames:.0f} | 100 % |")
        counts: Dict[str, int] = {}
        for r in staged:
            for k, v in r.get("counts", {}).items():
                counts[k] = counts.get(k, 0) + v
        lines += ["", "sfm and densify are parts of reconstruct. How batch frames registered: "
                  + ", ".join(f"{k} {v}" for k, v in counts.items()) + " (fallback: batches reconstructed "
                  "by SfM over every frame)."]
    return lines


def _report(argv: Optional[List[str]], args: argparse.Namespace, per: Dict[int, Dict[str, Dict[str, Any]]],
            names: List[str]) -> str:
    load = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else ["?"] * 3
    lines = [f"Command: `python benchmarks/image_pipeline.py {' '.join(argv if argv is not None else sys.argv[1:])}`",
             f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores (shared), load average at the end "
             f"{' '.join(load)}; {len(per)} of {args.scenes} SIMULATED worlds of {args.rooms} rooms done, "
             f"{args.width}x{args.height}, {args.fps:g} fps. Image column: batch {IMAGE_BATCH}, "
             f"length cut {IMAGE_MAPPER['max_room_frames'] or 'off'}, pair frames {IMAGE_MAPPER['pair_frames']}, "
             f"weak-edge motion prior {'on' if IMAGE_MAPPER['weak_edge_prior'] else 'off'}, boundary window "
             f"{'on' if IMAGE_MAPPER['boundary_window'] else 'off'}; room metrics "
             "over spaces (rooms a length cut split counted as one).", ""]
    return "\n".join(lines + front_end_table(per, names))


def profile_batches(scene: Any, count: int, size: int = IMAGE_BATCH) -> List[str]:
    """Markdown: the reconstructor on ``count`` windows of ``size`` consecutive frames of
    one world, SfM on every frame with 8 densified frames (``all frames``) against the
    defaults (``keyframes``), alternating in one process; wall and CPU seconds per step."""
    from models.image.keyframes import KeyframeOptions
    from models.image.reconstructor import ImageFrontendConfig, reconstruct_room

    c = scene.seq.camera
    k4 = (c.fx, c.fy, c.cx, c.cy)
    configs = {"all frames": ImageFrontendConfig(intrinsics=k4, keyframes=KeyframeOptions(step=1),
                                                 densify_max_frames=8, densify_ends=3),
               "keyframes": ImageFrontendConfig(intrinsics=k4)}
    n = scene.images.shape[0]
    starts = onp.linspace(0, n - size, count).round().astype(int)
    warm = scene.images[starts[0]:starts[0] + size]
    for cfg in configs.values():  # compile the plane sweep once outside the timings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reconstruct_room(warm, onp.arange(size), cfg)
    rows: Dict[str, List[Dict[str, float]]] = {k: [] for k in configs}
    loads = []
    for s0 in starts:
        ids = onp.arange(s0, s0 + size)
        for name, cfg in configs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                recon, rep = reconstruct_room(scene.images[ids], ids, cfg)
            T = onp.asarray(recon.poses.as_matrix())
            ok = onp.isfinite(T).all(axis=(1, 2))
            entry = dict(rep.seconds or {}, wall=time.perf_counter() - t0, cpu=time.process_time() - c0,
                         registered=float(ok.mean()))
            gt = scene.walk.poses_c2w[ids]
            entry["ate"] = _sim3_rmse(T[ok, :3, 3], gt[ok, :3, 3]) if ok.sum() >= 3 else onp.nan
            rows[name].append(entry)
        loads.append(_load())
    keys = ["wall", "cpu", "features", "matching", "mapping", "pnp", "densify", "registered", "ate"]
    labels = {"wall": "wall s per batch", "cpu": "CPU s per batch", "features": "features (SIFT) s",
              "matching": "matching s", "mapping": "COLMAP mapping and BA s", "pnp": "PnP and rotation poses s",
              "densify": "plane sweep s", "registered": "registered share", "ate": "camera-path RMSE after Sim(3) (m)"}
    out = [f"Reconstructor on {count} windows of {size} consecutive frames of world {scene.seed} "
           f"({n} frames), medians over windows; both settings alternate in one process. Load average "
           f"{min(loads):.1f}-{max(loads):.1f}.", "",
           "| per batch | " + " | ".join(configs) + " | ratio |", "|---|---|---|---|"]
    for k in keys:
        med = [float(onp.nanmedian([r.get(k, 0.0) for r in rows[name]])) for name in configs]
        ratio = f"{med[1] / med[0]:.2f}" if med[0] > 0 and k not in ("registered", "ate") else ""
        nd = 3 if k in ("registered", "ate") else 2
        out.append(f"| {labels[k]} | " + " | ".join(f"{v:.{nd}f}" for v in med) + f" | {ratio} |")
    return out


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--rooms", type=int, default=3)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--fps", type=float, default=3.0)
    p.add_argument("--quick", action="store_true", help="2 worlds of 3 rooms, 320x240, 3 fps")
    p.add_argument("--front-ends", default="image,simulated")
    p.add_argument("--out", default=None, help="write the markdown report here too")
    p.add_argument("--scene-cache", default=None, help="keep rendered worlds here (pickles) for reruns")
    p.add_argument("--boundary-window", choices=("on", "off"), default="on" if IMAGE_BOUNDARY_WINDOW else "off",
                   help="image column with or without the boundary-window links (MapperConfig.boundary_window)")
    p.add_argument("--json", default=None, help="write the per-world results here too (rewritten after every world)")
    p.add_argument("--merge-json", nargs="+", default=None, metavar="FILE",
                   help="print the report of the worlds in these --json files (runs split over processes) and exit")
    p.add_argument("--profile-batches", type=int, default=0,
                   help="only profile the reconstructor on this many 24-frame windows of the first world")
    p.add_argument("--max-room-frames", type=int, default=IMAGE_MAPPER["max_room_frames"],
                   help="image column: length cut (MapperConfig.max_room_frames; 0: off)")
    p.add_argument("--pair-frames", type=int, default=IMAGE_MAPPER["pair_frames"],
                   help="image column: boundary frames per room for transition pairs")
    args = p.parse_args(argv)
    IMAGE_MAPPER.update(max_room_frames=args.max_room_frames, pair_frames=args.pair_frames,
                        boundary_window=args.boundary_window == "on")
    if args.quick:
        args.scenes, args.rooms = 2, 3
    args.revisits, args.texture_size, args.gt_points, args.openlex3d_density = 1, 256, 60_000, 20.0
    base = MapperConfig(persistence=max(3, round(1.3 * args.fps)), min_room_length=max(10, round(4.2 * args.fps)),
                        exit_persistence=max(2, round(0.8 * args.fps)), lift_objects=False)
    if args.profile_batches:
        text = "\n".join(profile_batches(_cached_scene(args.first_seed, args), args.profile_batches))
        print(text)
        if args.out:
            Path(args.out).write_text(text + "\n", encoding="utf-8")
        return 0
    names = args.front_ends.split(",")
    per: Dict[int, Dict[str, Dict[str, Any]]] = {}
    if args.merge_json:
        for path in args.merge_json:
            per.update({int(k): v for k, v in json.loads(Path(path).read_text(encoding="utf-8")).items()})
        per = dict(sorted(per.items()))
        args.scenes = len(per)
        names = [n for n in names if any(n in per[s_] for s_ in per)]
        text = _report(argv, args, per, names)
        if args.out:
            Path(args.out).write_text(text + "\n", encoding="utf-8")
        print(text)
        return 0
    for seed in range(args.first_seed, args.first_seed + args.scenes):
        scene = _cached_scene(seed, args)
        per[seed] = {}
        for name in names:
            r = run_front_end(scene, name, base)
            per[seed][name] = r
            print(f"seed {seed} {name}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                                     for k, v in r.items()), flush=True)
        # The report is rewritten after every world, so a stopped run keeps what it measured.
        text = _report(argv, args, per, names)
        if args.out:
            Path(args.out).write_text(text + "\n", encoding="utf-8")
        if args.json:
            Path(args.json).write_text(json.dumps(per, default=float), encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
