"""The server's merge refinement on a finished run's submaps: seconds and the merged map's quality
per refinement variant, at the run's own merged poses (no registration is repeated).

Each variant refines the same coarse map (the run's submaps merged at the anchor poses in its
server.json, free space carved, as the server does) against the same targets, then the refined map
is rendered and scored against the dataset's images at every merged keyframe (the refinement's
views; the targets it fitted are the submaps' renders, not these images) and at the dataset's
held-out test views (ground-truth poses, views the system never saw).

Variants: `shipped` (the run's config), `before` (this refinement as it was before the frustum
gather got its own backward and Adam became torch's fused one: autograd's x[index] and the
per-tensor Adam loop, the same steps), `gather` (shipped, with the rasterizer's backward gathering
each tile again instead of replaying the forward's record: rasterizer._cpu.REPLAY_GATHER off, the
same bits), and any `--variant "LABEL:K=V;K=V"` over RefineParams fields
(`coarse_fraction`, `min_passes`, `iterations`, `lr_scales`, ...). Several `--seeds` repeat every
variant with another random view order.

Usage:
    .venv/bin/python benchmarks/bm_refine.py runs/demo-2a
    .venv/bin/python benchmarks/bm_refine.py RUN --variants before,shipped --variant "coarse 0.5:coarse_fraction=0.5" --seeds 0,1
    .venv/bin/python benchmarks/bm_refine.py RUN --variants shipped,gather,shipped   # the record replayed vs gathering again
    .venv/bin/python benchmarks/bm_refine.py RUN --variants "" --stages 16,8,4   # the native stages' milliseconds only
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402


@contextlib.contextmanager
def refinement_before_fast_steps():
    """The refinement's step as it was before: autograd's x[index] for the frustum gather (its
    backward an accumulating index_put) and torch's per-tensor Adam loop."""
    import torch

    from cokoslam.server import refine as refine_module

    adam, gather = torch.optim.Adam, refine_module.gather_rows

    def per_tensor_adam(params, **kw):
        kw.pop("fused", None)
        return adam(params, **kw)

    torch.optim.Adam, refine_module.gather_rows = per_tensor_adam, (lambda x, index: x[index])
    try:
        yield
    finally:
        torch.optim.Adam, refine_module.gather_rows = adam, gather


def native_stage_ms(g: dict, views: list, tile_sizes: list[int], threads: int, frustum_margin: float) -> list[dict]:
    """Milliseconds of the rasterizer's native stages for every 10th refinement view of the coarse
    map (its frustum subset, random colours), at full and half resolution, per tile size: where a
    refinement step's render time goes (best of 3 per view, averaged over the views)."""
    import torch

    from cokoslam.rasterizer import RasterSettings
    from cokoslam.rasterizer._backend import native_module
    from cokoslam.rasterizer._cpu import _native_params
    from cokoslam.rasterizer.camera import Camera
    from cokoslam.server.refine import frustum_subset, half_resolution

    nm = native_module()
    means, max_scale = g["means"].astype(np.float64), np.exp(g["log_scales"].astype(np.float64)).max(1)
    rows = []
    for tile in tile_sizes:
        settings = RasterSettings(tile_size=tile)
        for half in (False, True):
            acc: dict[str, list[float]] = {}
            for v in views[::10]:
                sub = frustum_subset(means, max_scale, v, frustum_margin).numpy()
                v = half_resolution(v) if half else v
                K, n = v.intrinsics, len(sub)
                m, q = torch.from_numpy(g["means"][sub]), torch.from_numpy(g["quats"][sub])
                sc = torch.from_numpy(np.exp(g["log_scales"][sub]))
                o = torch.sigmoid(torch.from_numpy(g["opacity_logits"][sub])).contiguous()
                c = torch.rand(n, 3)
                cam, params = _native_params(Camera(v.viewmat, K.fx, K.fy, K.cx, K.cy, K.width, K.height), settings)
                h, w = K.height, K.width
                best: dict[str, float] = {}
                for _ in range(3):
                    m2, con, dep, rad = torch.empty(n, 2), torch.empty(n, 3), torch.empty(n), torch.empty(n, dtype=torch.int32)
                    out = [torch.empty(h, w, 3), torch.empty(h, w), torch.empty(h, w), torch.empty(h, w), torch.empty(h, w, dtype=torch.int32)]
                    grads = [torch.empty(n, 2), torch.empty(n, 3), torch.empty(n), torch.empty(n, 3), torch.empty(n)]
                    geo = [torch.empty(n, 3), torch.empty(n, 4), torch.empty(n, 3)]
                    t = [time.perf_counter()]
                    nm._project(m, q, sc, cam, settings.eps2d, m2, con, dep, rad, threads)
                    t.append(time.perf_counter())
                    bins = nm._bin_tiles(m2, con, o, dep, rad, params, threads)
                    t.append(time.perf_counter())
                    nm._rasterize_fwd(m2, con, o, c, dep, rad, *bins, params, *out, threads)
                    t.append(time.perf_counter())
                    nm._rasterize_bwd(m2, con, o, c, dep, rad, *bins, params, out[3], out[4], torch.rand(h, w, 3), torch.rand(h, w),
                                      torch.zeros(h, w), True, *grads, threads)
                    t.append(time.perf_counter())
                    nm._project_bwd(m, q, sc, rad, grads[0], grads[1], grads[4], cam, settings.eps2d, *geo, threads)
                    t.append(time.perf_counter())
                    for k, dt in zip(("project", "bin", "composite_fwd", "composite_bwd", "project_bwd"), np.diff(t)):
                        best[k] = min(best.get(k, np.inf), 1000 * dt)
                for k, ms in best.items():
                    acc.setdefault(k, []).append(ms)
                acc.setdefault("gaussians", []).append(n)
            rows.append({"tile": tile, "size": f"{K.width}x{K.height}", **{k: float(np.mean(x)) for k, x in acc.items()}})
    return rows


@contextlib.contextmanager
def backward_gathering_again():
    """The rasterizer's backward as it was before it replayed the forward's per-tile record."""
    from cokoslam.rasterizer import _cpu

    _cpu.REPLAY_GATHER = False
    try:
        yield
    finally:
        _cpu.REPLAY_GATHER = True


def parse_variant(text: str) -> tuple[str, dict[str, float]]:
    label, _, body = text.partition(":")
    if not body:
        raise SystemExit(f"--variant {text!r}: expected LABEL:K=V[;K=V]")
    out = {}
    for item in body.split(";"):
        key, eq, value = item.partition("=")
        if not eq:
            raise SystemExit(f"--variant {text!r}: {item!r} is not K=V")
        out[key.strip()] = float(value)
    return label.strip(), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished run folder (config.yaml, server.json, store/)")
    ap.add_argument("--dataset", type=Path, default=None, help="dataset folder (default: the run's config)")
    ap.add_argument("--variants", default="before,shipped", help="comma-separated built-in variants: before, gather, shipped ('' for none)")
    ap.add_argument("--variant", action="append", default=[], help='"LABEL:K=V;K=V" over RefineParams fields (repeatable)')
    ap.add_argument("--seeds", default="0", help="comma-separated view-order seeds, every variant run with each")
    ap.add_argument("--threads", type=int, default=2, help="torch / native threads (the demo's final merge uses every core)")
    ap.add_argument("--stages", default="", help="comma-separated tile sizes (e.g. 16,8,4): also time the rasterizer's native stages "
                    "on every 10th view at full and half resolution")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON at the end")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from cokoslam.config.loader import load_config
    from cokoslam.evaluation.render_eval import View, held_out_views, render_config, render_merged_map
    from cokoslam.evaluation.run_folder import load_run_dataset, read_server_json
    from cokoslam.evaluation.pose_eval import merged_keyframes
    from cokoslam.server.merge import merge_submaps
    from cokoslam.server.pipeline import server_params
    from cokoslam.server.refine import carve_free_space, refine, refine_targets
    from cokoslam.server.store import SubmapStore

    cfg = load_config(args.run / "config.yaml")
    ds = load_run_dataset(cfg, args.dataset, args.run)
    server = read_server_json(args.run)
    merged_agents = [int(a) for a in server["merged_agents"]]
    poses = {(s["agent"], s["submap"]): np.array(s["anchor_pose_merged"]) for s in server["submaps"] if s.get("anchor_pose_merged") is not None}
    msgs, _ = SubmapStore(args.run / "store").load()
    p = server_params(cfg)
    rcfg = render_config(cfg)
    merged = merge_submaps(msgs, poses, p.merge_min_opacity)
    views = refine_targets(msgs, merged.corrections, rcfg, p.refine.target_min_alpha)
    g = merged.gaussians
    if p.carve_margin_m > 0:
        keep = carve_free_space(g, merged.source, merged.included, views, p.carve_margin_m, p.carve_relative_margin, p.carve_dedupe)
        g = {k: v[keep] for k, v in g.items()}
    notes: list[str] = []
    keyframes = merged_keyframes(args.run, merged_agents, ds, notes)
    kf_views = [View(a, int(f), T) for a, (frames, ps) in keyframes.items() for f, T in zip(frames, ps)]
    test_views = held_out_views(keyframes, ds, int(server["reference_agent"]), notes)
    test_frames = {a: tv.frames for a, tv in (ds.test_views or {}).items()}

    variants: list[tuple[str, dict[str, float]]] = [(v, {}) for v in args.variants.split(",") if v]
    for v, _ in variants:
        if v not in ("before", "gather", "shipped"):
            raise SystemExit(f"--variants: unknown built-in variant {v!r} (before, gather, shipped)")
    variants += [parse_variant(v) for v in args.variant]
    fields = {f.name for f in dataclasses.fields(p.refine)}
    for label, kv in variants:
        unknown = set(kv) - fields
        if unknown:
            raise SystemExit(f"--variant {label!r}: not RefineParams fields: {sorted(unknown)} (fields: {sorted(fields)})")

    print(f"# merge refinement of {args.run}: {len(g['means']):,} Gaussians, {len(views)} keyframe views, "
          f"{len(test_views)} held-out views; {machine(args.threads)}", flush=True)
    if args.stages:
        stage_rows = native_stage_ms(g, views, [int(t) for t in args.stages.split(",")], args.threads, p.refine.frustum_margin)
        print("\n| tile | image | Gaussians in the frustum | project | bin | composite fwd | composite bwd | project bwd [ms] |")
        print("|---|---|---|---|---|---|---|---|")
        for r in stage_rows:
            print(f"| {r['tile']} | {r['size']} | {r['gaussians']:,.0f} | {r['project']:.1f} | {r['bin']:.1f} | {r['composite_fwd']:.1f} | "
                  f"{r['composite_bwd']:.1f} | {r['project_bwd']:.1f} |")
        print(flush=True)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        for label, kv in variants:
            ints = {k: int(v) for k, v in kv.items() if k in ("iterations", "seed", "eval_views")}
            params = dataclasses.replace(p.refine, seed=seed, eval_views=0, **{**kv, **ints})
            steps = {"before": refinement_before_fast_steps, "gather": backward_gathering_again}.get(label, contextlib.nullcontext)
            with steps():
                t0 = time.perf_counter()
                result = refine(g, views, params, rcfg)
                seconds = time.perf_counter() - t0
            train, _ = render_merged_map(result.gaussians, kf_views, ds, rcfg, max_views=10**9, progress=False)
            held = render_merged_map(result.gaussians, test_views, ds, rcfg, max_views=10**9, progress=False, sequences=test_frames)[0] if test_views else None
            row = {"variant": label, "seed": seed, "steps": result.iterations, "seconds": seconds,
                   "ms_per_step": 1000 * seconds / max(result.iterations, 1), "keyframe_psnr": train["psnr"],
                   "keyframe_depth_l1_cm": train["depth_l1_cm"], "held_out_psnr": None if held is None else held["psnr"],
                   "gaussians": int(len(result.gaussians["means"]))}
            rows.append(row)
            print(f"  {label} seed {seed}: {row['steps']} steps, {seconds:.1f} s, keyframes {row['keyframe_psnr']:.2f} dB, "
                  f"held out {'-' if held is None else format(held['psnr'], '.2f')} dB", flush=True)

    if not rows:
        return 0
    base = {r["seed"]: r for r in rows if r["variant"] == "shipped"}
    print("\n| variant | seed | steps | refine [s] | ms / step | vs shipped | keyframe PSNR [dB] | keyframe depth L1 [cm] | held-out PSNR [dB] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        b = base.get(r["seed"])
        ratio = f"{r['seconds'] / b['seconds']:.2f}x" if b else "-"
        held = "-" if r["held_out_psnr"] is None else f"{r['held_out_psnr']:.2f}"
        print(f"| {r['variant']} | {r['seed']} | {r['steps']} | {r['seconds']:.1f} | {r['ms_per_step']:.0f} | {ratio} | "
              f"{r['keyframe_psnr']:.2f} | {r['keyframe_depth_l1_cm']:.2f} | {held} |")
    if notes:
        print("\nnotes: " + "; ".join(notes))
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
