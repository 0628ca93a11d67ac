"""The quantized Gaussian codec (cokoslam.transport.gaussian_codec) on real submaps: bytes per
Gaussian and the PSNR each submap loses against its fp32 attributes, rendered at its own keyframes
with the agent's own poses (as `coko eval`'s render.agents_submaps), for a few bit-width settings.

Usage:
    .venv/bin/python benchmarks/bm_gaussian_codec.py runs/demo-2a \\
        --dataset ~/.cache/coko-slam/scenes/demo-2a-300f-320x240-s0 [--stride 1] [--json out.json]

Prints the machine, a table per setting (bytes per Gaussian, encode/decode time, mean PSNR of
fp32 and decoded renders and their difference over every rendered view), the per-submap table of
the default setting, and the entropy coders compared on the default setting's planes (stdlib lzma,
the codec's choice, vs zstd when `zstandard` is installed).
"""

from __future__ import annotations

import argparse
import json
import lzma
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the coko command: no spinning threads on a shared machine

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

SETTINGS = {  # name -> CodecSettings keyword arguments; "default" is CodecSettings()
    "default (p16 q10 s8 o8 c8)": {},
    "p14": {"position_bits": 14},
    "p12": {"position_bits": 12},
    "p18": {"position_bits": 18},
    "c6": {"color_bits": 6},
    "c10": {"color_bits": 10},
    "q8": {"quat_bits": 8},
    "q12": {"quat_bits": 12},
    "s6": {"scale_bits": 6},
    "o6": {"opacity_bits": 6},
    "p16 q8 s8 o6 c8": {"quat_bits": 8, "opacity_bits": 6},
    "p14 q8 s8 o6 c8": {"position_bits": 14, "quat_bits": 8, "opacity_bits": 6},
    "p14 q8 s6 o6 c6": {"position_bits": 14, "quat_bits": 8, "scale_bits": 6, "opacity_bits": 6, "color_bits": 6},
    "no Morton": {"morton": False},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="run folder with store/agent_*/submap_*.coko (and config.yaml)")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--resize", type=int, nargs=2, default=[320, 240])
    ap.add_argument("--stride", type=int, default=1, help="render every k-th keyframe of each submap")
    ap.add_argument("--only-default", action="store_true", help="measure the default setting only")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import torch

    from _machine import machine
    from cokoslam.agent.rendering import render_gaussians
    from cokoslam.config.loader import load_config
    from cokoslam.datasets import load_dataset
    from cokoslam.evaluation.image import psnr
    from cokoslam.gaussians.model import GaussianModel
    from cokoslam.geometry.se3 import invert
    from cokoslam.rasterizer import RasterSettings
    from cokoslam.transport.gaussian_codec import CodecSettings, decode_gaussians, encode_gaussians
    from cokoslam.transport.wire import decode

    threads = torch.get_num_threads()
    print(f"machine: {machine(threads)}")
    cfg = load_config(args.run / "config.yaml") if (args.run / "config.yaml").exists() else load_config()
    r = cfg.raster
    rcfg = RasterSettings(backend="auto", tile_size=r.tile_size, num_threads=r.num_threads, eps2d=r.eps2d)
    ds = load_dataset("auto", args.dataset, resize=list(args.resize))
    files = sorted(args.run.glob("store/agent_*/submap_*.coko"))
    if not files:
        raise SystemExit(f"no submaps under {args.run}/store")
    msgs = [(f, decode(f.read_bytes())) for f in files]
    gt = {}

    def frame_rgb(agent: int, frame: int) -> torch.Tensor:
        if (agent, frame) not in gt:
            gt[(agent, frame)] = torch.as_tensor(ds.agents[agent][frame].rgb, dtype=torch.float32) / 255.0
        return gt[(agent, frame)]

    @torch.no_grad()
    def render_psnrs(raw: dict, msg) -> list[float]:
        model = GaussianModel.from_raw({k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in raw.items()})
        out = []
        for j in range(0, len(msg.keyframe_ids), args.stride):
            viewmat = torch.as_tensor(invert(np.asarray(msg.keyframe_poses[j], np.float64)), dtype=torch.float32)
            o = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, msg.intrinsics, viewmat, rcfg)
            out.append(psnr(o.rgb.clamp(0, 1), frame_rgb(msg.agent_id, int(msg.keyframe_ids[j]))))
        return out

    t0 = time.perf_counter()
    base = [render_psnrs(m.gaussians, m) for _, m in msgs]
    n_total = sum(m.n_gaussians for _, m in msgs)
    views = sum(len(b) for b in base)
    print(f"{len(msgs)} submaps, {n_total:,} Gaussians, {views} views (every {args.stride}. keyframe); fp32 renders {time.perf_counter() - t0:.0f} s")

    results = {}
    names = list(SETTINGS)[:1] if args.only_default else list(SETTINGS)
    for name in names:
        s = CodecSettings(**SETTINGS[name])
        nbytes, t_enc, t_dec, per, diffs = 0, 0.0, 0.0, [], []
        for (f, m), b in zip(msgs, base):
            t = time.perf_counter()
            data = encode_gaussians(m.gaussians, s)
            t_enc += time.perf_counter() - t
            t = time.perf_counter()
            raw = decode_gaussians(data)
            t_dec += time.perf_counter() - t
            nbytes += len(data)
            p = render_psnrs(raw, m)
            diffs += list(np.array(p) - np.array(b))
            per.append({"submap": f"{f.parent.name}/{f.stem}", "gaussians": m.n_gaussians, "bytes": len(data),
                        "b_per_g": len(data) / max(m.n_gaussians, 1), "psnr_fp32": float(np.mean(b)), "psnr_codec": float(np.mean(p)),
                        "dpsnr": float(np.mean(np.array(p) - np.array(b))), "dpsnr_worst_view": float(np.min(np.array(p) - np.array(b)))})
        allb, diffs = np.concatenate(base), np.array(diffs)
        results[name] = {"settings": SETTINGS[name], "bytes": nbytes, "b_per_g": nbytes / n_total, "encode_s": t_enc, "decode_s": t_dec,
                         "psnr_fp32": float(allb.mean()), "dpsnr_mean_views": float(diffs.mean()),
                         "dpsnr_worst_submap": float(min(r["dpsnr"] for r in per)), "per_submap": per}
        print(f"  {name}: {nbytes / n_total:.2f} B/G, dPSNR {diffs.mean():+.3f} dB (worst submap {results[name]['dpsnr_worst_submap']:+.3f}), "
              f"encode {t_enc:.1f} s, decode {t_dec:.2f} s", flush=True)

    print("\n| setting | B / Gaussian | of fp32 (56 B) | PSNR loss, mean over views [dB] | worst submap [dB] | encode [s] | decode [s] |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, res in results.items():
        print(f"| {name} | {res['b_per_g']:.2f} | {res['b_per_g'] / 56:.1%} | {-res['dpsnr_mean_views']:.3f} | {-res['dpsnr_worst_submap']:.3f} | {res['encode_s']:.1f} | {res['decode_s']:.2f} |")
    default = results[names[0]]
    print(f"\nper submap, {names[0]}:\n")
    print("| submap | Gaussians | bytes | B / Gaussian | PSNR fp32 [dB] | PSNR codec [dB] | loss [dB] | worst view [dB] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in default["per_submap"]:
        print(f"| {r['submap']} | {r['gaussians']:,} | {r['bytes']:,} | {r['b_per_g']:.2f} | {r['psnr_fp32']:.2f} | {r['psnr_codec']:.2f} | {-r['dpsnr']:.3f} | {-r['dpsnr_worst_view']:.3f} |")

    # entropy coders on the default setting's planes (the codec itself uses lzma)
    from cokoslam.transport import gaussian_codec as gc

    planes = []
    for _, m in msgs:
        data = encode_gaussians(m.gaussians)
        planes.append(gc._inflate(memoryview(data)[gc._HEADER.size :], gc.inspect(data)["raw_bytes"]))
    coders = {"raw planes": (lambda b: b, None), "lzma (LZMA2 preset 6, the codec)": (lambda b: lzma.compress(b, format=lzma.FORMAT_RAW, filters=gc._FILTERS), None)}
    try:
        import zstandard

        for lvl in (3, 9, 19):
            coders[f"zstd level {lvl}"] = (lambda b, lvl=lvl: zstandard.ZstdCompressor(level=lvl).compress(b), None)
    except ImportError:
        print("(zstandard not installed: zstd not compared)")
    print("\n| entropy coder (default planes) | B / Gaussian | encode [s] |")
    print("|---|---:|---:|")
    coder_res = {}
    for cname, (fn, _) in coders.items():
        t = time.perf_counter()
        size = sum(len(fn(p)) for p in planes)
        dt = time.perf_counter() - t
        coder_res[cname] = {"b_per_g": (size + len(planes) * gc._HEADER.size) / n_total, "encode_s": dt}
        print(f"| {cname} | {coder_res[cname]['b_per_g']:.2f} | {dt:.2f} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": machine(threads), "views": views, "gaussians": n_total, "settings": results, "coders": coder_res}, indent=1))


if __name__ == "__main__":
    main()
