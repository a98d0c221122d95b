#!/usr/bin/env python3
"""rollscan against the libraries a user would assemble, on the same inputs in the same run.

    scripts/bench/setup-venv.sh .venv-bench
    cargo build --release
    .venv-bench/bin/python scripts/bench/peers.py [--repeat 7] [--points 220000]

1. `rollscan simulate` records the default rig's frame set (3 cameras x 12 frames, 1280x1024);
   `rollscan replay` decodes it into a cloud, thinned evenly to --points points.
2. `rollscan bench --peers DIR` times rollscan on those inputs (one JSON object).
3. The peers on the same inputs: the phase decode in numpy (frames read with OpenCV;
   per level S = sum I sin d, C = sum I cos d, phase = atan2(-S, C), modulation, temporal
   unwrapping of the three levels; the same arithmetic as rollscan's decoder without its
   noise estimate and checks), the same with OpenCV's cv2.phase/cv2.magnitude on float32;
   k nearest neighbours with scipy's cKDTree (k + 1 including the point itself, all cores);
   normals with Open3D (KNN search of k, PCA per point); the convex hull with Qhull
   (scipy.spatial.ConvexHull).
Prints a table of medians and bests and the ratio peer / rollscan (above 1: rollscan faster).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "release" / "rollscan"


def timed(repeat, f):
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append((time.perf_counter() - t0) * 1e3)
    t.sort()
    return {"median_ms": t[len(t) // 2], "best_ms": t[0]}


def run(*args):
    r = subprocess.run([str(BIN), *args], capture_output=True, text=True)
    if r.returncode not in (0, 3):
        sys.exit(f"rollscan {' '.join(args)} failed:\n{r.stderr}")
    return r.stdout


def levels_of(manifest):
    import tomllib

    m = tomllib.loads(manifest.read_text())
    return [(lv["periods"], lv["steps"]) for lv in m["patterns"]["levels"]]


def numpy_decode(frames, levels):
    """Wrapped phase and modulation per level, then temporal unwrapping to the finest level."""
    phases, mods = [], []
    i = 0
    for periods, steps in levels:
        d = 2 * np.pi * np.arange(steps) / steps
        stack = frames[i : i + steps]
        i += steps
        s = np.tensordot(np.sin(d), stack, axes=1)
        c = np.tensordot(np.cos(d), stack, axes=1)
        phases.append(np.arctan2(-s, c))
        mods.append((2.0 / steps) * np.sqrt(s * s + c * c))
    a = np.mod(phases[0], 2 * np.pi)
    for k in range(1, len(levels)):
        ratio = levels[k][0] / levels[k - 1][0]
        pred = a * ratio
        a = phases[k] + 2 * np.pi * np.round((pred - phases[k]) / (2 * np.pi))
    return a, mods[-1]


def opencv_decode(frames, levels):
    import cv2

    phases, mods = [], []
    i = 0
    for periods, steps in levels:
        d = 2 * np.pi * np.arange(steps) / steps
        s = np.zeros(frames.shape[1:], np.float32)
        c = np.zeros(frames.shape[1:], np.float32)
        for n in range(steps):
            cv2.scaleAdd(frames[i + n], float(np.sin(d[n])), s, s)
            cv2.scaleAdd(frames[i + n], float(np.cos(d[n])), c, c)
        i += steps
        phases.append(cv2.phase(c, -s))
        mods.append(cv2.magnitude(s, c) * (2.0 / steps))
    a = phases[0]
    for k in range(1, len(levels)):
        ratio = levels[k][0] / levels[k - 1][0]
        pred = a * ratio
        a = phases[k] + 2 * np.pi * np.round((pred - phases[k]) / (2 * np.pi))
    return a, mods[-1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--points", type=int, default=220_000)
    args = ap.parse_args()
    if not BIN.exists():
        sys.exit(f"{BIN} is missing: cargo build --release first")
    import cv2
    import open3d as o3d
    from plyfile import PlyData, PlyElement
    from scipy.spatial import ConvexHull, cKDTree

    with tempfile.TemporaryDirectory(prefix="rollscan-peers-") as tmp:
        tmp = Path(tmp)
        run("simulate", "--out", str(tmp / "set"))
        run("replay", str(tmp / "set"), "--out", str(tmp / "spool"))
        scan = next((tmp / "spool").glob("*/cloud.ply"))
        v = PlyData.read(str(scan))["vertex"].data
        xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
        keep = (np.arange(min(args.points, len(xyz))) * len(xyz)) // min(args.points, len(xyz))
        xyz = xyz[keep]
        el = np.empty(len(xyz), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
        el["x"], el["y"], el["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        PlyData([PlyElement.describe(el, "vertex")], text=False).write(str(tmp / "cloud.ply"))

        ours = json.loads(run("bench", "--peers", str(tmp), "--repeat", str(args.repeat)))
        k = ours["k"]

        cam = ours["camera"]
        files = sorted((tmp / "set" / cam).glob("*.png"))
        levels = levels_of(tmp / "set" / "frameset.toml")
        rows = []

        def read():
            return np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]).astype(
                np.float32
            )

        frames = read()
        cv2.setNumThreads(1)
        peer = {
            "numpy decode, one camera (1 thread)": (
                timed(args.repeat, lambda: numpy_decode(frames, levels)),
                ours["decode_one_camera_1_thread"],
            ),
            "OpenCV decode, one camera (1 thread)": (
                timed(args.repeat, lambda: opencv_decode(frames, levels)),
                ours["decode_one_camera_1_thread"],
            ),
        }
        cv2.setNumThreads(os.cpu_count() or 1)
        tree_holder = {}

        def knn():
            tree_holder["t"] = cKDTree(xyz)
            tree_holder["t"].query(xyz, k=k + 1, workers=-1)

        peer[f"scipy cKDTree build + {k}-NN query, {len(xyz)} points"] = (
            timed(args.repeat, knn),
            ours["knn"],
        )
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))

        def o3d_normals():
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=k))

        peer[f"Open3D normals (KNN {k}, its own tree), {len(xyz)} points"] = (
            timed(args.repeat, o3d_normals),
            {
                "median_ms": ours["knn"]["median_ms"] + ours["normals"]["median_ms"],
                "best_ms": ours["knn"]["best_ms"] + ours["normals"]["best_ms"],
            },
        )
        hull = {}

        def qhull():
            hull["h"] = ConvexHull(xyz.astype(np.float64))

        peer[f"Qhull convex hull, {len(xyz)} points"] = (
            timed(min(args.repeat, 3), qhull),
            ours["hull"],
        )

        print(
            f"rollscan bench --peers on {len(xyz)} points, camera {cam} "
            f"({ours['frames_per_camera']} frames), SIMD {ours['simd']}, {ours['threads']} threads; "
            f"median (best) of {args.repeat} runs, ms"
        )
        print(
            f"rollscan's whole 3-camera decode + triangulation: "
            f"{ours['decode_triangulate_all_cameras']['median_ms']:.1f} "
            f"({ours['decode_triangulate_all_cameras']['best_ms']:.1f}); hull faces "
            f"rollscan {ours['hull_faces']}, Qhull {len(hull['h'].simplices)}"
        )
        print()
        print("| peer | peer ms | rollscan ms | peer / rollscan |")
        print("|---|---|---|---|")
        for name, (p, o) in peer.items():
            print(
                f"| {name} | {p['median_ms']:.1f} ({p['best_ms']:.1f}) | "
                f"{o['median_ms']:.1f} ({o['best_ms']:.1f}) | "
                f"{p['median_ms'] / o['median_ms']:.2f} |"
            )


if __name__ == "__main__":
    main()
