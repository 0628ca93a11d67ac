"""How many cores Open3D's registration steps take under OMP_NUM_THREADS=1, with and without
cokoslam.threads' limit.

Each case runs in a fresh process started with OMP_NUM_THREADS=1 (what the launcher gives the
server beside two one-core agents on 2 cores): once importing Open3D directly (oneTBB's default,
what the server did before cokoslam.threads), once through `cokoslam.threads.open3d()`. The steps
are the server's registration's Open3D calls (normals, FPFH, RANSAC on the features, point-to-plane
ICP) on a synthetic bumpy surface of 40k points, with torch imported first, as in the server. Per
step: wall and CPU milliseconds (best of --repeats) and their ratio, the cores it kept busy.

Usage:
    .venv/bin/python benchmarks/bm_open3d_threads.py [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402

CHILD = r'''
import json, sys, time
import numpy as np
import torch  # noqa: F401 - imported first, as in the server
if sys.argv[1] == "limited":
    from cokoslam.threads import open3d
    o3d = open3d()
else:
    import open3d as o3d
repeats = int(sys.argv[2])
rng = np.random.default_rng(0)
uv = rng.uniform(-2.0, 2.0, (40000, 2))
points = np.c_[uv, 0.3 * np.sin(3 * uv[:, 0]) * np.cos(2 * uv[:, 1])]
reg = o3d.pipelines.registration
source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points + [0.1, 0.05, 0.02]))
normals = o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30)
fpfh_param = o3d.geometry.KDTreeSearchParamHybrid(radius=0.25, max_nn=100)
def steps():
    yield "normals", lambda: (source.estimate_normals(normals), target.estimate_normals(normals))
    yield "FPFH", lambda: reg.compute_fpfh_feature(source, fpfh_param)
    fs, ft = reg.compute_fpfh_feature(source, fpfh_param), reg.compute_fpfh_feature(target, fpfh_param)
    yield "RANSAC", lambda: reg.registration_ransac_based_on_feature_matching(
        source, target, fs, ft, True, 0.05, reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(20000, 0.999))
    yield "ICP", lambda: reg.registration_icp(source, target, 0.05, np.eye(4), reg.TransformationEstimationPointToPlane(),
                                             reg.ICPConvergenceCriteria(max_iteration=50))
rows = {}
for name, fn in steps():
    best = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if best is None or wall < best[0]:
            best = (wall, cpu)
    rows[name] = {"wall_ms": 1e3 * best[0], "cpu_ms": 1e3 * best[1]}
print(json.dumps({"max_threads": o3d.utility.get_max_threads(), "steps": rows}))
'''


def run_case(mode: str, repeats: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    out = subprocess.run([sys.executable, "-c", CHILD, mode, str(repeats)], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cases = {"Open3D's default": run_case("default", args.repeats), "cokoslam.threads.open3d()": run_case("limited", args.repeats)}
    if args.json:
        print(json.dumps({"machine": machine(1), "cases": cases}, indent=2))
        return 0
    print(f"machine: {machine(1)}\nevery process with OMP_NUM_THREADS=1; ms, best of {args.repeats}; cores = CPU time / wall time\n")
    names = list(next(iter(cases.values()))["steps"])
    print("| step | " + " | ".join(f"{c} (limit {r['max_threads']}): wall / CPU ms, cores" for c, r in cases.items()) + " | wall, limited / default |")
    print("|---|" + "---|" * (len(cases) + 1))
    (_, default), (_, limited) = cases.items()
    for n in names:
        cells = [f"{r['steps'][n]['wall_ms']:.1f} / {r['steps'][n]['cpu_ms']:.1f}, {r['steps'][n]['cpu_ms'] / r['steps'][n]['wall_ms']:.2f}"
                 for r in cases.values()]
        ratio = limited["steps"][n]["wall_ms"] / default["steps"][n]["wall_ms"]
        print(f"| {n} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
