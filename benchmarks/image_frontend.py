"""Image-only front-end on real frames: registration, pose and depth agreement, time.

Run from the repository root (needs the ``image`` extra and the public frames laid
beside the project in ``../shared/data``, or ``LEXISG_SHARED_DATA``):

    python benchmarks/image_frontend.py

Data: the five real 640 x 480 RGB-D frames of slambook2 ``ch5/rgbd`` (colour, metric
depth, camera-to-world poses; see ``SOURCES.md`` of the data folder). The depth and
poses are used only to score the result, never by the front-end, which sees the
colour images and the camera's intrinsics.

Prints one markdown table:

* registered frames;
* relative poses over all 10 frame pairs: rotation error and translation-direction
  error (median / max, degrees), and camera-centre error after a Sim(3) alignment
  (Umeyama, metres, and as a share of the 2.1 m path);
* depth after one scale (the median ratio on triangulated pixels): median relative
  error on triangulated and on densified pixels, and the densified coverage;
* the transition-edge check: rooms {0,1,2} and {2,3,4} reconstructed apart, the pair
  (1, 3) places the shared frame 2 in the first room (rotation and position error),
  and its ratio of room units against the median depth ratio on the shared frame and
  the true ratio (each room's metres per unit from the sensor's depth);
* wall time of one room call, cold (includes JAX compilation of the plane sweep) and
  warm, with and without densification.
"""

from __future__ import annotations

import os
import pathlib
import platform
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.image.reconstructor import (  # noqa: E402
    ImageFrontendConfig,
    ImageReconstructor,
    reconstruct_room,
)

K_SLAMBOOK = (518.0, 519.0, 325.5, 253.5)


def _load(folder: pathlib.Path):
    import cv2
    from scipy.spatial.transform import Rotation

    rgb = np.stack([cv2.cvtColor(cv2.imread(str(folder / "color" / f"{i}.png")), cv2.COLOR_BGR2RGB)
                    for i in range(1, 6)])
    depth = np.stack([cv2.imread(str(folder / "depth" / f"{i}.pgm"), -1) for i in range(1, 6)]) / 1000.0
    gt = np.loadtxt(folder / "pose.txt")
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.from_quat(gt[:, 3:]).as_matrix()
    T[:, :3, 3] = gt[:, :3]
    return rgb, depth, T


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _umeyama_error(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    S = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    R = u @ S @ vt
    s = np.trace(np.diag(d) @ S) / a.var(0).sum()
    return np.linalg.norm((s * a @ R.T) - b, axis=1)


def main() -> None:
    data = pathlib.Path(os.environ.get("LEXISG_SHARED_DATA", ROOT.parent / "shared" / "data"))
    folder = data / "slambook2" / "ch5" / "rgbd"
    if not (folder / "pose.txt").exists():
        print(f"slambook2 ch5 frames not present under {data.name}/; nothing to measure")
        return
    rgb, depth_gt, T_gt = _load(folder)
    cfg = ImageFrontendConfig(intrinsics=K_SLAMBOOK)
    rows = []
    t0 = time.perf_counter()
    recon, report = reconstruct_room(rgb, np.arange(5), cfg)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    reconstruct_room(rgb, np.arange(5), cfg)
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    reconstruct_room(rgb, np.arange(5), ImageFrontendConfig(intrinsics=K_SLAMBOOK, densify=False))
    sparse_only = time.perf_counter() - t0
    T = np.asarray(recon.poses.as_matrix(), np.float64)
    rows.append(("registered frames", f"{int(report.registered.sum())} / 5 (status {report.status})"))
    rot, tdir = [], []
    for i in range(5):
        for j in range(i + 1, 5):
            Te, Tg = np.linalg.inv(T[i]) @ T[j], np.linalg.inv(T_gt[i]) @ T_gt[j]
            rot.append(_angle(Te[:3, :3].T @ Tg[:3, :3]))
            a, b = Te[:3, 3], Tg[:3, 3]
            tdir.append(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))
    rows.append(("relative rotation error, median / max (deg)", f"{np.median(rot):.2f} / {max(rot):.2f}"))
    rows.append(("translation direction error, median / max (deg)", f"{np.median(tdir):.2f} / {max(tdir):.2f}"))
    err = _umeyama_error(T[:, :3, 3], T_gt[:, :3, 3])
    path = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1).sum()
    rows.append(("camera centres after Sim(3), RMSE (m, share of path)",
                 f"{np.sqrt(np.mean(err ** 2)):.3f} ({100 * np.sqrt(np.mean(err ** 2)) / path:.1f} %)"))
    d, c = np.asarray(recon.depth), np.asarray(recon.confidence)
    g = depth_gt  # depth maps at the input resolution
    sp, dn = (c >= 1.0) & (g > 0), (d > 0) & (c < 1.0) & (g > 0)
    s = np.median(g[sp] / d[sp])
    rel = lambda m: np.median(np.abs(d[m] * s - g[m]) / g[m])  # noqa: E731
    rows.append(("depth rel. error, triangulated pixels (median)", f"{100 * rel(sp):.1f} % ({int(sp.sum())} px)"))
    rows.append(("depth rel. error, densified pixels (median)", f"{100 * rel(dn):.1f} %"))
    rows.append(("densified coverage (pixels with depth)", f"{100 * np.mean(d > 0):.0f} %"))
    model = ImageReconstructor(cfg)
    ra = model.reconstruct(rgb[:3], np.arange(3))
    rb = model.reconstruct(rgb[2:], np.arange(2, 5))
    est = model.relative_pose(rgb[1:2], rgb[3:4])
    if bool(np.asarray(est.valid)[0]):
        Ta, Tb = np.asarray(ra.poses.as_matrix()), np.asarray(rb.poses.as_matrix())
        pred = Ta[1] @ np.asarray(est.T_pq.as_matrix())[0] @ np.linalg.inv(Tb[1]) @ Tb[0]
        sc = np.cbrt(np.linalg.det(pred[:3, :3]))
        da, db = np.asarray(ra.depth)[2], np.asarray(rb.depth)[0]
        both = (da > 0) & (db > 0)
        rows.append(("pair (1,3): shared frame 2, rotation / position error",
                     f"{_angle(pred[:3, :3] / sc @ Ta[2][:3, :3].T):.2f} deg / "
                     f"{100 * np.linalg.norm(pred[:3, 3] - Ta[2][:3, 3]) / np.linalg.norm(Ta[2][:3, 3]):.1f} % "
                     "of its distance"))
        g2 = depth_gt[2]
        metres = []
        for r, k in ((ra, 2), (rb, 0)):
            dk, ck = np.asarray(r.depth)[k], np.asarray(r.confidence)[k]
            tri = (ck >= 1.0) & (dk > 0) & (g2 > 0)
            metres.append(np.median(g2[tri] / dk[tri]))
        rows.append(("pair (1,3): unit ratio (room 1 units per room 2 unit): pair / depth ratio "
                     "on the shared frame / truth from sensor depth",
                     f"{sc:.3f} / {np.median(da[both] / db[both]):.3f} / {metres[1] / metres[0]:.3f}"))
    else:
        rows.append(("pair (1,3)", f"invalid: {model.last_pair_reasons[0]}"))
    rows.append(("one room call (5 frames, 640x480 in and out, plane sweep at 160x120): cold / warm / sparse only (s)",
                 f"{cold:.1f} / {warm:.1f} / {sparse_only:.1f}"))
    load = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else ["?"]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load average {' '.join(load)}\n")
    print("| measure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
