"""Global descriptor benchmark: speed, similarity vs camera motion, and keyframe/submap thresholds.

For each descriptor variant (dinov2-cls, dinov2-mean, efficientnet) on one RGB-D sequence with
ground-truth poses (default: the 211-frame ICL-NUIM living-room excerpt in ../shared/data):

- ms per frame with 2 and 1 torch threads (pre-processing included, cache off);
- mean cosine similarity at frame gaps 1/10/50/150;
- Pearson correlation between similarity and minus the camera-centre distance (all pairs);
- the distribution of cosine distance (1 - cos) between consecutive frames;
- the keyframe rule "keyframe when 1 - max cos to every keyframe of the current submap >= alpha"
  simulated for a grid of alphas, the alpha that gives about one keyframe every 5 / 7 / 10 frames,
  and, at the recommended alpha, the new-submap threshold beta (1 - cos to the submap's first
  frame > beta, at least `--min-keyframes` keyframes) that gives about 10-20 keyframes per submap.

Usage:
    .venv/bin/python benchmarks/bm_descriptors.py                      # ICL excerpt, markdown to stdout
    .venv/bin/python benchmarks/bm_descriptors.py --data PATH --kind auto --agent 0 --output out.md
    .venv/bin/python benchmarks/bm_descriptors.py --save d.npz   # later: --load d.npz (no networks)
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cokoslam.datasets import load_dataset
from cokoslam.features.descriptors import build_descriptor

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "icl_livingroom1_micro"
VARIANTS = {"dinov2-cls": ("dinov2", "cls"), "dinov2-mean": ("dinov2", "mean"), "efficientnet": ("efficientnet", None)}
GAPS = (1, 10, 50, 150)
ALPHAS = (0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.08, 0.12)
TARGET_FRAMES_PER_KF = (5.0, 7.0, 10.0)
KF_PER_SUBMAP = (10, 15, 20)
BETAS = (0.03, 0.05, 0.08, 0.12, 0.2, 0.3)


@dataclass
class VariantResult:
    name: str
    weights: str
    ms_2threads: float
    ms_1thread: float
    descriptors: np.ndarray  # [N, dim]


# --------------------------------------------------------------------------- keyframe rule
# All rules work on the cosine-similarity matrix S = D @ D.T [N, N] of unit descriptors.


def simulate_keyframes(S: np.ndarray, alpha: float, beta: float | None = None, min_keyframes: int = 10,
                       start: int = 0, stop_at_new_submap: bool = False) -> tuple[list[list[int]], bool]:
    """Keyframe and new-submap decisions over frames start..N-1.

    New submap (checked first, as in the reference code): 1 - cos(frame, submap's first frame) > beta
    and the submap already holds >= min_keyframes keyframes; the frame becomes its first keyframe.
    Keyframe: 1 - max cos(frame, keyframes of the current submap) >= alpha.
    Returns the keyframes of each submap and whether a new-submap test fired.
    """
    submaps = [[start]]
    fired = False
    for i in range(start + 1, len(S)):
        current = submaps[-1]
        if beta is not None and 1.0 - S[i, current[0]] > beta and len(current) >= min_keyframes:
            fired = True
            if stop_at_new_submap:
                break
            submaps.append([i])
            continue
        if 1.0 - S[i, current].max() >= alpha:
            current.append(i)
    return submaps, fired


def frames_per_keyframe(S: np.ndarray, alpha: float) -> float:
    return len(S) / len(simulate_keyframes(S, alpha)[0][0])


def alpha_for_rate(S: np.ndarray, frames_per_kf: float) -> float:
    """Bisection (log scale) on alpha so the single-submap rule keeps one keyframe per `frames_per_kf` frames."""
    lo, hi = 1e-5, 1.0
    for _ in range(30):
        mid = float(np.sqrt(lo * hi))
        if frames_per_keyframe(S, mid) < frames_per_kf:
            lo = mid
        else:
            hi = mid
    return float(np.sqrt(lo * hi))


def keyframes_per_submap(S: np.ndarray, alpha: float, beta: float, min_keyframes: int) -> tuple[float, float]:
    """Median keyframe count of a submap started at every frame (robust on a short sequence), over
    the starts whose submap closed before the end, and the fraction of starts that never closed."""
    counts = []
    for s in range(len(S)):
        submaps, fired = simulate_keyframes(S, alpha, beta, min_keyframes, start=s, stop_at_new_submap=True)
        if fired:
            counts.append(len(submaps[0]))
    open_fraction = 1.0 - len(counts) / len(S)
    return (float(np.median(counts)) if counts else float("nan")), open_fraction


def betas_for_keyframes(S: np.ndarray, alpha: float, ks: tuple[int, ...]) -> tuple[list[float], int]:
    """For each k, the median over start frames of the beta that closes a submap at k keyframes.

    A submap started at frame s holds k keyframes when the new-submap test (1 - cos to frame s > beta)
    first fires after its k-th keyframe: beta >= M_k, the largest distance to s up to the k-th
    keyframe (k >= min_keyframes, so the minimum-count rule plays no part). Only start frames whose
    submap got past max(ks) keyframes before the sequence ended count, the same ones for every k;
    returns the medians and how many start frames that was.
    """
    rows = []
    for s in range(len(S)):
        keyframes = simulate_keyframes(S, alpha, start=s)[0][0]
        if len(keyframes) > max(ks):
            rows.append([float(np.max(1.0 - S[s, s : keyframes[k - 1] + 1])) for k in ks])
    if not rows:
        return [float("nan")] * len(ks), 0
    return [float(v) for v in np.median(np.array(rows), axis=0)], len(rows)


# --------------------------------------------------------------------------- measurement


def time_descriptor(describe, images: list[np.ndarray], frames: int) -> float:
    """Median ms per frame: the median, unlike the mean, shrugs off other jobs briefly taking a core."""
    subset = images[:frames]
    for rgb in subset[:5]:  # warm-up: first calls allocate and pick kernels
        describe(rgb)
    times = []
    for rgb in subset:
        start = time.perf_counter()
        describe(rgb)
        times.append(time.perf_counter() - start)
    return 1000.0 * float(np.median(times))


def run_variant(name: str, images: list[np.ndarray], timing_frames: int, input_size: int) -> VariantResult:
    kind, pooling = VARIANTS[name]
    timings = {}
    descriptors = None
    for threads in (2, 1):
        describe = build_descriptor(kind, pooling=pooling, num_threads=threads, cache=False, input_size=input_size)
        timings[threads] = time_descriptor(describe, images, timing_frames)
        if descriptors is None:  # descriptors do not depend on the thread count: compute them once
            descriptors = np.stack([describe(rgb) for rgb in images])  # [N, dim]
    return VariantResult(name, describe.weights, timings[2], timings[1], descriptors)


def camera_centres(poses: np.ndarray) -> np.ndarray:  # [N, 4, 4] c2w -> [N, 3]
    return poses[:, :3, 3]


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


def report(results: list[VariantResult], poses: np.ndarray | None, min_keyframes: int, source: str) -> str:
    n = len(results[0].descriptors)
    lines = [f"Sequence ({n} frames): {source}.", ""]
    if poses is not None:
        centres = camera_centres(poses)
        step = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        lines += [f"Camera motion per frame: median {100 * np.median(step):.2f} cm, mean {100 * step.mean():.2f} cm.", ""]
    iu = np.triu_indices(n, 1)

    gap_heads = " / ".join(str(g) for g in GAPS)
    lines += [
        f"| descriptor | ms/frame 2 thr | ms/frame 1 thr | mean cos at gap {gap_heads} | corr(cos, -distance) |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        S = r.descriptors @ r.descriptors.T
        gaps = " / ".join(f"{np.mean(np.diag(S, g)):.3f}" if g < n else "-" for g in GAPS)
        corr = "-"
        if poses is not None:
            dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
            corr = f"{pearson(S[iu], -dist[iu]):.3f}"
        lines.append(f"| {r.name} | {r.ms_2threads:.1f} | {r.ms_1thread:.1f} | {gaps} | {corr} |")

    lines += ["", "Cosine distance 1 - cos between consecutive frames:", "",
              "| descriptor | min | p10 | median | p90 | max |", "|---|---|---|---|---|---|"]
    for r in results:
        d = 1.0 - np.sum(r.descriptors[1:] * r.descriptors[:-1], axis=1)
        q = np.percentile(d, [0, 10, 50, 90, 100])
        lines.append(f"| {r.name} | " + " | ".join(f"{v:.4f}" for v in q) + " |")

    lines += ["", "Keyframe rule on one submap (1 - max cos >= alpha): frames per keyframe:", "",
              "| descriptor | " + " | ".join(f"a={a:g}" for a in ALPHAS) + " |", "|---|" + "---|" * len(ALPHAS)]
    for r in results:
        S = r.descriptors @ r.descriptors.T
        lines.append(f"| {r.name} | " + " | ".join(f"{frames_per_keyframe(S, a):.1f}" for a in ALPHAS) + " |")

    heads = " | ".join(f"alpha 1 KF / {t:g} frames" for t in TARGET_FRAMES_PER_KF)
    beta_heads = " | ".join(f"beta {k} KFs" for k in KF_PER_SUBMAP)
    lines += ["", "Recommended thresholds. alpha: keyframe rate on one submap. beta: at the 1-KF-per-7-frames "
              "alpha, the median (over start frames) new-submap threshold that closes a submap at k keyframes; "
              f"n = start frames whose submap reached {max(KF_PER_SUBMAP)} keyframes before the sequence ended:", "",
              f"| descriptor | {heads} | {beta_heads} | n |", "|---|" + "---|" * (len(TARGET_FRAMES_PER_KF) + len(KF_PER_SUBMAP) + 1)]
    for r in results:
        S = r.descriptors @ r.descriptors.T
        alphas = [alpha_for_rate(S, t) for t in TARGET_FRAMES_PER_KF]
        betas, n_starts = betas_for_keyframes(S, alphas[1], KF_PER_SUBMAP)
        lines.append(f"| {r.name} | " + " | ".join(f"{a:.4f}" for a in alphas) + " | "
                     + " | ".join(f"{b:.3f}" for b in betas) + f" | {n_starts} |")

    lines += ["", "New-submap threshold beta at the 1-KF-per-7-frames alpha: median keyframes per submap over "
              "submaps started at every frame / % of those starts that closed before the sequence ended / "
              "submaps in one run from frame 0:", "",
              "| descriptor | " + " | ".join(f"b={b:g}" for b in BETAS) + " |", "|---|" + "---|" * len(BETAS)]
    for r in results:
        S = r.descriptors @ r.descriptors.T
        alpha = alpha_for_rate(S, 7.0)
        cells = []
        for beta in BETAS:
            median, open_fraction = keyframes_per_submap(S, alpha, beta, min_keyframes)
            n_submaps = len(simulate_keyframes(S, alpha, beta, min_keyframes)[0])
            cells.append(f"{median:.0f} / {100 * (1 - open_fraction):.0f} % / {n_submaps}")
        lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
    lines += ["", "Weights: " + "; ".join(f"{r.name}: {r.weights}" for r in results)]
    return "\n".join(lines)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="dataset folder (default: ICL excerpt)")
    parser.add_argument("--kind", default="auto", help="dataset kind for cokoslam.datasets.load_dataset")
    parser.add_argument("--agent", type=int, default=0)
    parser.add_argument("--stride", type=int, default=1)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--input-size", type=int, default=224)
    parser.add_argument("--timing-frames", type=int, default=60, help="frames timed per thread setting")
    parser.add_argument("--min-keyframes", type=int, default=10)
    parser.add_argument("--output", type=Path, help="also write the markdown report here")
    parser.add_argument("--save", type=Path, help="save descriptors, timings and poses to this .npz")
    parser.add_argument("--load", type=Path, help="report from a --save file instead of running the networks")
    return parser.parse_args(argv)


def save_results(path: Path, results: list[VariantResult], poses: np.ndarray | None, source: str) -> None:
    """Everything `report` needs, so thresholds can be re-derived later without the networks."""
    arrays = {f"{r.name}/descriptors": r.descriptors for r in results}
    arrays |= {f"{r.name}/ms": np.array([r.ms_2threads, r.ms_1thread]) for r in results}
    arrays |= {f"{r.name}/weights": np.array(r.weights) for r in results}
    if poses is not None:
        arrays["poses"] = poses
    np.savez(path, source=np.array(source), **arrays)


def load_results(path: Path) -> tuple[list[VariantResult], np.ndarray | None, str]:
    data = np.load(path)
    names = sorted({k.split("/")[0] for k in data.files if "/" in k}, key=list(VARIANTS).index)
    results = [VariantResult(n, str(data[f"{n}/weights"]), *map(float, data[f"{n}/ms"]), data[f"{n}/descriptors"])
               for n in names]
    return results, (data["poses"] if "poses" in data.files else None), str(data["source"])


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.load is not None:  # re-analyse saved descriptors without running the networks
        results, poses, source = load_results(args.load)
    else:
        if not args.data.is_dir():
            print(f"no dataset at {args.data}", file=sys.stderr)
            return 2
        sequence = load_dataset(args.kind, args.data, stride=args.stride).agents[args.agent]
        images = [sequence[i].rgb for i in range(len(sequence))]
        poses = sequence.gt_poses
        source = f"{args.data.name} agent {args.agent}, input longer side {args.input_size} px"
        results = []
        for name in args.variants:
            results.append(run_variant(name, images, args.timing_frames, args.input_size))
            print(f"{name}: {results[-1].ms_2threads:.1f} ms/frame (2 threads)", file=sys.stderr)
        load = ", ".join(f"{v:.2f}" for v in os.getloadavg())  # timings are only as good as the machine was idle
        source += f"; torch {torch.__version__}, {os.cpu_count()} CPUs, load average after timing {load}"
        if args.save is not None:
            save_results(args.save, results, poses, source)
    text = report(results, poses, args.min_keyframes, source)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
