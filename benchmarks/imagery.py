"""Benchmark: can vision work on the synthetic frames? SIFT keypoints, ratio-test
matches and RANSAC fundamental-matrix inliers between frames k = 1, 5 and 15 apart
within a room, over many worlds, plus render speed and a contact sheet.

Usage::

    PYTHONPATH=. python benchmarks/imagery.py          # 10 worlds, 30 anchors each
    PYTHONPATH=. python benchmarks/imagery.py --seeds 3 --anchors 10
    PYTHONPATH=. python benchmarks/imagery.py --sheet benchmarks/results/imagery_contact_sheet.png

Per world (``make_world(WorldConfig(seed=s, plan=FloorPlanConfig(n_rooms=5)))``,
the default walkthrough at 30 frames/s, 320x240, 90 deg HFoV): ``--anchors``
frames ``i`` spread evenly over the walkthrough among those whose frames ``i + 15``
are in the same room; for each, frames ``i + 1``, ``i + 5`` and ``i + 15``. SIFT is
OpenCV's (default parameters), matches pass Lowe's ratio test at 0.8, the
fundamental matrix is fitted by RANSAC (1 px, confidence 0.999). Render speed: the
median time to render one frame (RGB, z-depth, instance, class) over all renders of
the run; the load average is printed with it (the machine may be shared).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import cv2
import numpy as np

from lexisg_jax.synthetic.camera import PinholeCamera
from lexisg_jax.synthetic.floorplan import FloorPlanConfig
from lexisg_jax.synthetic.render import Renderer
from lexisg_jax.synthetic.walkthrough import WalkthroughConfig, plan_walkthrough
from lexisg_jax.synthetic.world import WorldConfig, make_world

KS = (1, 5, 15)


def pair_stats(sift, a: np.ndarray, b: np.ndarray, ratio: float = 0.8):
    """(keypoints of a, ratio-test matches, RANSAC F inliers) of two RGB images."""
    ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (a, b))
    ka, da = sift.detectAndCompute(ga, None)
    kb, db = sift.detectAndCompute(gb, None)
    if da is None or db is None or len(ka) < 2 or len(kb) < 2:
        return len(ka), 0, 0
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 8:
        return len(ka), len(good), 0
    pa = np.float32([ka[m.queryIdx].pt for m in good])
    pb = np.float32([kb[m.trainIdx].pt for m in good])
    _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    return len(ka), len(good), int(mask.sum()) if mask is not None else 0


def anchors(room_ids: np.ndarray, count: int, kmax: int = max(KS)) -> np.ndarray:
    ok = np.flatnonzero(room_ids[: len(room_ids) - kmax] == room_ids[kmax:])
    ok = np.array([i for i in ok if np.all(room_ids[i : i + kmax + 1] == room_ids[i])])
    return ok[np.linspace(0, len(ok) - 1, count).round().astype(int)] if len(ok) else ok


def contact_sheet(world, walk, cam, path: str, n: int = 16) -> None:
    r = Renderer(world)
    idx = np.linspace(0, walk.num_frames - 1, n).round().astype(int)
    tiles = [r.render(cam, walk.poses_c2w[i]).rgb for i in idx]
    cols = 4
    rows = [np.concatenate(tiles[k : k + cols], axis=1) for k in range(0, n, cols)]
    cv2.imwrite(path, cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
    print(f"contact sheet: {path} (frames {idx.tolist()} of {walk.num_frames})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--anchors", type=int, default=30)
    ap.add_argument("--rooms", type=int, default=5)
    ap.add_argument("--sheet", default=None, help="write the 16-frame contact sheet of world 0 here")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create()
    cam = PinholeCamera.from_fov(320, 240, 90.0)
    kp, matches, inliers = [], {k: [] for k in KS}, {k: [] for k in KS}
    render_times, cpu_times = [], []
    load0 = os.getloadavg()
    for seed in range(args.seeds):
        world = make_world(WorldConfig(seed=seed, plan=FloorPlanConfig(n_rooms=args.rooms)))
        walk = plan_walkthrough(world, WalkthroughConfig(seed=seed))
        if seed == 0 and args.sheet:
            contact_sheet(world, walk, cam, args.sheet)
        r = Renderer(world)
        r.render(cam, walk.poses_c2w[0])
        w_inl = []
        for i in anchors(walk.room_ids, args.anchors):
            imgs = {}
            for k in (0,) + KS:
                t, c = time.perf_counter(), time.process_time()
                imgs[k] = r.render(cam, walk.poses_c2w[i + k]).rgb
                render_times.append(time.perf_counter() - t)
                cpu_times.append(time.process_time() - c)
            for k in KS:
                n, m, f = pair_stats(sift, imgs[0], imgs[k])
                matches[k].append(m)
                inliers[k].append(f)
                if k == 1:
                    kp.append(n)
            w_inl.append(inliers[5][-1])
        print(f"world {seed}: {walk.num_frames} frames, median inliers k=5 {np.median(w_inl):.0f}, "
              f"min {np.min(w_inl)}, below 50: {np.mean(np.array(w_inl) < 50) * 100:.1f} %", flush=True)
    load1 = os.getloadavg()
    med = statistics.median(render_times)
    print(f"\n{args.seeds} worlds x {args.anchors} anchors, 320x240; load average {load0[0]:.1f} -> {load1[0]:.1f} "
          f"({os.cpu_count()} CPUs)")
    print("| measurement | median | p10 | min |")
    print("| --- | --- | --- | --- |")
    print(f"| SIFT keypoints per frame | {np.median(kp):.0f} | {np.percentile(kp, 10):.0f} | {np.min(kp)} |")
    for k in KS:
        print(f"| ratio-test matches, k = {k} | {np.median(matches[k]):.0f} | {np.percentile(matches[k], 10):.0f} | "
              f"{np.min(matches[k])} |")
        print(f"| RANSAC F inliers, k = {k} | {np.median(inliers[k]):.0f} | {np.percentile(inliers[k], 10):.0f} | "
              f"{np.min(inliers[k])} |")
    below = np.mean(np.array(inliers[5]) < 50) * 100
    print(f"in-room anchors below 50 inliers at k = 5: {below:.1f} % of {len(inliers[5])}")
    print(f"render (RGB + depth + instance + class): median {med * 1e3:.1f} ms/frame = {1 / med:.1f} frames/s "
          f"over {len(render_times)} renders; CPU time of this process: median "
          f"{statistics.median(cpu_times) * 1e3:.1f} ms/frame = {1 / statistics.median(cpu_times):.1f} frames/s")


if __name__ == "__main__":
    main()
