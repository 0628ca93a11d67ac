"""Is the DINOv2 descriptor cheaper in bf16 or int8? Speed against what the keyframe rule would decide.

The agent computes a DINOv2 descriptor of every frame (about 0.12 s a frame on one core, the
largest stage after mapping and tracking; BENCHMARKS.md "Agent throughput"). Two CPU speed-ups:
bf16 matrix products under autocast (`keyframing.descriptor_precision: bfloat16`; fast where the
CPU has bf16 instructions, AVX512-BF16 or AMX) and dynamic int8 quantisation of the ViT's linear
layers (torch.ao, per-tensor or per-channel weights). DINOv2's similarities are compressed (consecutive frames 0.005 apart in cosine
distance, the keyframe threshold 0.02; docs/descriptors.md), so what matters is not the
descriptor's error alone but whether the keyframe rule still picks the same frames. For the
first FRAMES frames of agent 0 of the demo scene, each variant reports: ms a frame (one thread, the
best of two passes), the smallest cosine to the fp32 descriptor of the same frame, the largest
change of any pairwise similarity, the median consecutive-frame distance, and the keyframes and
submaps the agent's Keyframer (calibrated thresholds) picks, with how many keyframes match fp32's.

Usage:
    .venv/bin/python benchmarks/bm_descriptor_precision.py [--frames 150] [--scene ~/.cache/coko-slam/scenes/demo-2a-300f-320x240-s0]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402


def keyframes(features: np.ndarray, alpha: float, beta: float) -> tuple[list[int], int]:
    """The frames the agent's Keyframer (default min/max keyframes per submap) makes keyframes, and its submaps."""
    from cokoslam.agent.keyframer import Keyframer

    kf = Keyframer("feature", alpha, beta, 10, 30, 5, 50)
    picked, submaps = [], 0
    for i, f in enumerate(features):
        decision = kf.decide(i, f).decision
        kf.accept(i, f, decision)
        if decision != "skip":
            picked.append(i)
            submaps += decision == "new_submap"
    return picked, submaps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=Path("~/.cache/coko-slam/scenes/demo-2a-300f-320x240-s0").expanduser())
    ap.add_argument("--frames", type=int, default=150)
    args = ap.parse_args()

    import cv2
    import torch

    from cokoslam.features.descriptors import CALIBRATED_THRESHOLDS, build_descriptor, cpu_multiplies_bf16

    torch.set_num_threads(1)
    paths = sorted((args.scene / "agent_0" / "results").glob("frame*.jpg"))[: args.frames]
    if not paths:
        raise SystemExit(f"no frames under {args.scene / 'agent_0' / 'results'} (make the scene with `coko demo` or `coko synth`)")
    images = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
    alpha, beta = CALIBRATED_THRESHOLDS["dinov2"]
    print(machine(1))
    print(f"{len(images)} frames of {args.scene.name} agent 0; keyframe rule alpha {alpha}, beta {beta}\n")

    def variant(name: str):
        extractor = build_descriptor("dinov2", num_threads=1, cache=False, precision="bfloat16" if name == "bf16" else "float32")
        if name.startswith("int8"):
            from torch.ao.quantization import per_channel_dynamic_qconfig, quantize_dynamic

            spec = {torch.nn.Linear} if name == "int8 per-tensor" else {torch.nn.Linear: per_channel_dynamic_qconfig}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.ao.quantization is deprecated in favour of torchao
                extractor._backbone = quantize_dynamic(extractor._backbone, spec, dtype=torch.qint8)
        return extractor

    results = {}
    print(f"bf16 instructions on this CPU: {cpu_multiplies_bf16()}")
    for name in ("fp32", "bf16", "int8 per-tensor", "int8 per-channel"):
        extractor = variant(name)
        best = float("inf")
        for _ in range(2):
            t0 = time.perf_counter()
            feats = np.stack([extractor(im) for im in images])
            best = min(best, (time.perf_counter() - t0) / len(images))
        results[name] = (best, feats)
    ref = results["fp32"][1]
    ref_kf, _ = keyframes(ref, alpha, beta)
    print("| descriptor | ms / frame | speed-up | max distance to fp32 | pairwise similarity change: median / max | median consecutive distance | "
          "keyframes | submaps | keyframes as fp32's (within one frame) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, (sec, feats) in results.items():
        picked, submaps = keyframes(feats, alpha, beta)
        consecutive = 1.0 - (feats[:-1] * feats[1:]).sum(1)
        change = np.abs(ref @ ref.T - feats @ feats.T)
        near = sum(1 for k in ref_kf if any(abs(k - p) <= 1 for p in picked))
        print(f"| {name} | {1000 * sec:.1f} | {results['fp32'][0] / sec:.2f}x | {float(1.0 - (feats * ref).sum(1).min()):.1e} | "
              f"{float(np.median(change)):.4f} / {float(change.max()):.4f} | {float(np.median(consecutive)):.4f} | {len(picked)} | {submaps} | "
              f"{len(set(picked) & set(ref_kf))} ({near}) of {len(ref_kf)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
