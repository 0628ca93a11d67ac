"""What the merge's additions buy: the paper's registration beside ours, on the same submaps.

Our registration of `rd` submaps differs from the paper's in three ways: each submap's cloud fuses
the renders of up to 8 of its keyframes (`registration.rd_views`; the paper: the anchor view), a
registration is rejected when its matched points disagree in colour (`registration.color_check`;
the paper has no such test), and the coarse pose comes from SIFT matches between the two submaps'
rendered keyframes, FPFH + RANSAC only when those give too few inliers (`registration.keypoints`;
the paper: FPFH). An accepted pose is then polished at finer scales (`registration.polish_iterations`;
off in the paper row only). This replays one finished run's submaps through the server
(`benchmarks/bm_server.py`) with each combination and prints, per row: loops proposed and
accepted, accepted loops that are wrong (more than 10 cm or 5 degrees from the true relative pose),
each agent's relative pose error, and the PSNR of the merged map before refinement at the
keyframes (the refinement is skipped: it would hide where registration put the submaps) beside
the agents' own submaps.

Usage:
    .venv/bin/python benchmarks/bm_additions.py runs/demo-2a --dataset SCENE [--resize 320x240] [--rows ours,fpfh]
    (SCENE: the run's dataset, e.g. ~/.cache/coko-slam/scenes/demo-2a-300f-320x240-s0)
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

ROWS = {  # key: (what the row is, config overrides)
    "ours": ("ours: keypoints, up to 8 keyframe renders, colour check",
             ["registration.keypoints=true", "registration.rd_views=8", "registration.color_check=true"]),
    "fpfh": ("FPFH (no keypoints), up to 8 keyframe renders, colour check",
             ["registration.keypoints=false", "registration.rd_views=8", "registration.color_check=true"]),
    "keypoints-nocolour": ("keypoints, up to 8 keyframe renders, no colour check",
                           ["registration.keypoints=true", "registration.rd_views=8", "registration.color_check=false"]),
    "paper": ("the paper: FPFH, anchor view only, no colour check, no polish",
              ["registration.keypoints=false", "registration.rd_views=1", "registration.color_check=false",
               "registration.polish_iterations=0"]),
    "anchor-colour": ("FPFH, anchor view only, colour check",
                      ["registration.keypoints=false", "registration.rd_views=1", "registration.color_check=true"]),
    "views-nocolour": ("FPFH, up to 8 keyframe renders, no colour check",
                       ["registration.keypoints=false", "registration.rd_views=8", "registration.color_check=false"]),
}
WRONG_CM, WRONG_DEG = 10.0, 5.0


def _length(cm: float) -> str:
    return f"{cm / 100:.2f} m" if cm >= 100 else f"{cm:.2f} cm"


def replay(run: Path, dataset: Path, resize: str, overrides: list[str]) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve().parent / "bm_server.py"), str(run), "--dataset", str(dataset),
           "--resize", resize, "--json", "--set", "merge.refine_iterations=0"]
    for o in overrides:
        cmd += ["--set", o]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    if out.returncode != 0:
        raise SystemExit(f"bm_server.py failed ({' '.join(overrides)}):\n{out.stderr[-2000:]}")
    text = out.stdout
    return json.loads(text[text.index("{"):])  # Open3D prints warnings on stdout before the JSON


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished run folder (its agent_*/submaps/*.coko are replayed)")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--resize", default="320x240", help="frame size the agents mapped at (WxH)")
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated rows to run, of {', '.join(ROWS)} (default: all)")
    args = ap.parse_args()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        ap.error(f"--rows: unknown row(s) {', '.join(unknown)}; known: {', '.join(ROWS)}")
    print(f"machine: {machine(os.cpu_count() or 1)}")
    print(f"submaps of {args.run}, merged map before refinement\n")
    print("| registration | loops proposed / accepted | wrong accepted loops | relative pose error | "
          "merged map at the keyframes (coarse) / agents' submaps [dB] | registration [s] |")
    print("|---|---|---|---|---|---|")
    for name, overrides in (ROWS[r] for r in rows):
        r = replay(args.run, args.dataset, args.resize, overrides)
        accepted = [lp for lp in r["loops"] if lp["accepted"]]
        wrong = [lp for lp in accepted if lp.get("err_cm", 0) > WRONG_CM or lp.get("err_deg", 0) > WRONG_DEG]
        wrong_txt = f"{len(wrong)}" + (f" ({min(lp['err_cm'] for lp in wrong) / 100:.2f}-{max(lp['err_cm'] for lp in wrong) / 100:.2f} m off)"
                                       if wrong else "")
        rpe = "; ".join(f"agent {a}: {_length(e['trans_cm'])}, {e['rot_deg']:.2f}°" for a, e in r["relative_pose_error"].items())
        unmerged = r["unmerged_agents"]
        if unmerged:
            rpe = (rpe + "; " if rpe else "") + "unmerged: " + ", ".join(f"agent {a}" for a in unmerged)
        psnr = r["psnr"]
        print(f"| {name} | {r['loops_proposed']} / {len(accepted)} | {wrong_txt} | {rpe} | "
              f"{psnr['merged_coarse']:.2f} / {psnr['submaps_own_mean_merged']:.2f} ({psnr['views']} views) | "
              f"{r['timing_s']['registration']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
