"""Where the merged map loses at held-out views: per held-out test view of a finished run, PSNR over
all pixels and over the pixels the merged map covers (rendered alpha >= 0.9), the covered share,
and the view's distance from the nearest frame of its agent's path.

Usage:
    .venv/bin/python benchmarks/bm_held_out.py runs/demo-2a
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--min-alpha", type=float, default=0.9)
    args = ap.parse_args()
    import torch

    from cokoslam.agent.agent import render_config
    from cokoslam.agent.rendering import render_gaussians
    from cokoslam.config.loader import load_config
    from cokoslam.evaluation.image import psnr
    from cokoslam.evaluation.render_eval import _model_tensors
    from cokoslam.evaluation.run_eval import _held_out_views, _load_run_dataset, _merged_keyframes, read_gaussian_ply, read_server_json
    from cokoslam.geometry.se3 import invert

    cfg = load_config(args.run / "config.yaml")
    ds = _load_run_dataset(cfg, None, args.run)
    server = read_server_json(args.run)
    notes: list[str] = []
    merged = [int(a) for a in server["merged_agents"]]
    views = _held_out_views(_merged_keyframes(args.run, merged, ds, notes), ds, int(server["reference_agent"]), notes)
    if not views:
        raise SystemExit(f"{args.run}: no held-out views ({'; '.join(notes)})")
    model = _model_tensors(read_gaussian_ply(args.run / "map.ply"))
    settings = render_config(cfg)
    rows = []
    with torch.no_grad():
        for v in views:
            tv = ds.test_views[v.agent]
            frame = tv.frames[v.frame]
            out = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, tv.frames.intrinsics,
                                   torch.as_tensor(invert(v.T_wc), dtype=torch.float32), settings)
            gt = torch.as_tensor(frame.rgb, dtype=torch.float32) / 255.0
            rgb = out.rgb.clamp(0, 1)
            covered = out.alpha.reshape(rgb.shape[:2]) >= args.min_alpha
            mse = ((rgb - gt) ** 2).mean(-1)[covered].mean().item()
            path = ds.gt_world_from_agent[v.agent] @ ds.agents[v.agent].gt_poses
            off = float(np.linalg.norm(path[:, :3, 3] - tv.world_poses[v.frame][:3, 3], axis=1).min())
            rows.append((v.agent, v.frame, psnr(rgb, gt), -10 * np.log10(max(mse, 1e-12)), float(covered.float().mean()), off))
    r = np.array(rows)
    print(f"# held-out views of {args.run} ({len(r)} views); {machine(torch.get_num_threads())}\n")
    print("| agent | views | PSNR all pixels [dB] | PSNR covered pixels [dB] | covered share | off the path [m] |")
    print("|---|---|---|---|---|---|")
    for a in sorted(set(r[:, 0].astype(int))) + [None]:
        m = np.ones(len(r), bool) if a is None else r[:, 0] == a
        print(f"| {'all' if a is None else a} | {int(m.sum())} | {r[m, 2].mean():.2f} | {r[m, 3].mean():.2f} | {r[m, 4].mean():.3f} | {r[m, 5].mean():.2f} |")
    print(f"\ncorrelation of PSNR with the covered share: {np.corrcoef(r[:, 2], r[:, 4])[0, 1]:.2f}; "
          f"with the distance off the path: {np.corrcoef(r[:, 2], r[:, 5])[0, 1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
