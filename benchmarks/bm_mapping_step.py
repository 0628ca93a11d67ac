"""One mapping iteration on the CPU: render + the mapper's loss + backward + Adam step, today vs new.

    python benchmarks/bm_mapping_step.py                  # 50k Gaussians at 320x240 and 640x480, 2 threads
    python benchmarks/bm_mapping_step.py --json           # rows as JSON (machine info in every row)
    OMP_WAIT_POLICY=passive python benchmarks/bm_mapping_step.py   # on a machine shared with busy processes

"today": the torch loss (cokoslam.losses.mapping_loss_torch, the mapper's former formula) and Adam
with the former settings (torch.optim.Adam(groups, eps=1e-15): the per-tensor loop on CPU).
"new": the native loss (cokoslam.losses.mapping_loss, backend="native") and the optimiser that
GaussianModel.make_optimizer builds now. Both run the cpu rasterizer backend on the same scene
(cokoslam.rasterizer.benchmark.make_room_scene, a perturbed copy of it as the model and its
rendering as the keyframe) with the mapper's loss weights and learning rates from the synthetic
config, plus the isotropy regulariser, as Mapper.optimise does. The two variants' steps alternate
(today, new, today, ...) so that a change in machine load hits both alike. Also timed alone: the
rasterizer forward+backward, the loss forward+backward (torch vs native) and the Adam step (former
vs new optimiser). Every timing: 2 warm-up runs, then the best and the median of 10.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

from cokoslam.config import load_config
from cokoslam.gaussians.model import PARAM_NAMES, GaussianModel, LearningRates, rgb_to_sh
from cokoslam.losses import mapping_loss, mapping_loss_torch
from cokoslam.rasterizer import RasterSettings, render
from cokoslam.rasterizer.benchmark import machine_info, make_room_scene

DEFAULT_RESOLUTIONS = ((320, 240), (640, 480))


def _times(fn: Callable[[], Any], repeats: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _stats(times: list[float]) -> dict[str, float]:
    return {"best_ms": min(times), "median_ms": statistics.median(times)}


def _old_optimizer(model: GaussianModel, lr: LearningRates) -> torch.optim.Adam:
    """Adam exactly as make_optimizer built it before this change."""
    groups = [{"params": [model.params[n]], "lr": getattr(lr, n), "name": n} for n in PARAM_NAMES]
    return torch.optim.Adam(groups, eps=1e-15)


def _scene(n: int, width: int, height: int, seed: int = 0):  # noqa: ANN202
    """The model (a perturbed room scene), the camera and the keyframe (the unperturbed rendering)."""
    means, quats, scales, opacities, colors, camera = make_room_scene(n, width, height, seed=seed)
    settings = RasterSettings()
    with torch.no_grad():
        out = render(means, quats, scales, opacities, colors, camera, settings, backend="cpu")
    gen = torch.Generator().manual_seed(seed + 1)
    rgb_gt = out.rgb.clamp(0, 1)
    depth_gt = torch.where(out.alpha > 0.5, out.depth / out.alpha.clamp_min(1e-6), torch.zeros_like(out.depth))
    depth_gt[torch.rand(depth_gt.shape, generator=gen) < 0.05] = 0.0  # sensor holes
    raw = {
        "means": means + 0.005 * torch.randn(means.shape, generator=gen),
        "quats": quats,
        "log_scales": torch.log(scales) + 0.1 * torch.randn(scales.shape, generator=gen),
        "opacity_logits": torch.logit(opacities) + 0.2 * torch.randn(opacities.shape, generator=gen),
        "f_dc": rgb_to_sh(colors) + 0.1 * torch.randn(colors.shape, generator=gen),
    }
    return raw, camera, rgb_gt.contiguous(), depth_gt.contiguous()


def measure(n: int, width: int, height: int, num_threads: int, repeats: int, warmup: int) -> list[dict[str, Any]]:
    torch.set_num_threads(num_threads)
    settings = RasterSettings(num_threads=num_threads)
    m = load_config("synthetic").mapping
    rho, lambda_c, lambda_d, lambda_reg = m.ssim_weight, m.lambda_color, m.lambda_depth, m.lambda_reg
    lr = LearningRates(m.lr_means, m.lr_quats, m.lr_scales, m.lr_opacities, m.lr_colors)
    raw, camera, rgb_gt, depth_gt = _scene(n, width, height)

    def torch_loss(rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return mapping_loss_torch(rgb, depth, rgb_gt, depth_gt, rho, lambda_c, lambda_d)

    def native_loss(rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return mapping_loss(rgb, depth, rgb_gt, depth_gt, rho, lambda_c, lambda_d, backend="native",
                            num_threads=num_threads)  # fmt: skip

    def make_step(loss_fn, new_optimizer: bool):  # noqa: ANN001, ANN202
        model = GaussianModel.from_raw(raw)
        model.set_requires_grad(True)
        opt = model.make_optimizer(lr) if new_optimizer else _old_optimizer(model, lr)

        def step() -> None:
            out = render(model.means, model.quats, model.scales, model.opacities, model.colors, camera, settings,
                         backend="cpu")  # fmt: skip
            s = model.scales
            loss = loss_fn(out.rgb, out.depth) + lambda_reg * (s - s.mean(dim=1, keepdim=True)).abs().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        return step, opt

    # Full iterations, today and new alternating.
    step_today, _ = make_step(torch_loss, new_optimizer=False)
    step_new, opt_new = make_step(native_loss, new_optimizer=True)
    for _ in range(warmup):
        step_today()
        step_new()
    today, new = [], []
    for _ in range(repeats):
        for fn, acc in ((step_today, today), (step_new, new)):
            t0 = time.perf_counter()
            fn()
            acc.append((time.perf_counter() - t0) * 1e3)
    adam_new = {k: v for k, v in opt_new.defaults.items() if k in ("fused", "foreach")}

    # The rasterizer alone: forward + backward with fixed random pixel weights.
    model = GaussianModel.from_raw(raw)
    model.set_requires_grad(True)
    gen = torch.Generator().manual_seed(2)
    w_rgb, w_depth = torch.rand(height, width, 3, generator=gen), torch.rand(height, width, generator=gen)

    def raster() -> None:
        out = render(model.means, model.quats, model.scales, model.opacities, model.colors, camera, settings,
                     backend="cpu")  # fmt: skip
        ((out.rgb * w_rgb).sum() + (out.depth * w_depth).sum()).backward()

    raster_ms = _times(raster, repeats, warmup)

    # The loss alone: forward + backward on a fixed rendering.
    with torch.no_grad():
        out = render(model.means, model.quats, model.scales, model.opacities, model.colors, camera, settings,
                     backend="cpu")  # fmt: skip
    rgb = out.rgb.detach().clone().requires_grad_()
    depth = out.depth.detach().clone().requires_grad_()

    def loss_timer(loss_fn):  # noqa: ANN001, ANN202
        def run() -> None:
            rgb.grad = depth.grad = None
            loss_fn(rgb, depth).backward()

        return run

    loss_torch_ms = _times(loss_timer(torch_loss), repeats, warmup)
    loss_native_ms = _times(loss_timer(native_loss), repeats, warmup)

    # The Adam step alone, with fixed gradients.
    def adam_timer(new_optimizer: bool):  # noqa: ANN202
        model = GaussianModel.from_raw(raw)
        opt = model.make_optimizer(lr) if new_optimizer else _old_optimizer(model, lr)
        g = torch.Generator().manual_seed(3)
        for p in model.params.values():
            p.grad = 1e-3 * torch.randn(p.shape, generator=g)
        return opt.step

    adam_old_ms = _times(adam_timer(False), repeats, warmup)
    adam_new_ms = _times(adam_timer(True), repeats, warmup)

    case = {"n": n, "width": width, "height": height, "threads": num_threads, "repeats": repeats, "warmup": warmup}
    rows = [
        {**case, "what": "mapping iteration", "today": _stats(today), "new": _stats(new)},
        {**case, "what": "rasterizer fwd+bwd", "today": _stats(raster_ms), "new": None},
        {**case, "what": "loss fwd+bwd", "today": _stats(loss_torch_ms), "new": _stats(loss_native_ms)},
        {**case, "what": "Adam step", "today": _stats(adam_old_ms), "new": _stats(adam_new_ms), "adam_new": adam_new},
    ]
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    def ms(s: dict[str, float] | None) -> str:
        return "same code" if s is None else f"{s['best_ms']:.2f} ({s['median_ms']:.2f})"

    def ratio(row: dict[str, Any]) -> str:
        if row["new"] is None:
            return "-"
        return f"{row['today']['best_ms'] / row['new']['best_ms']:.2f}x ({row['today']['median_ms'] / row['new']['median_ms']:.2f}x)"

    lines = []
    if rows:
        mi = rows[0]["machine"]
        lines.append(
            f"Machine: {mi['cpu']}, {mi['cores']} cores, threads: {rows[0]['threads']} (torch and native; "
            f"{mi['simd']} raster kernels), torch {mi['torch']}, Python {mi['python']}, "
            f"OMP_WAIT_POLICY={mi.get('omp_wait_policy', 'default')}"
        )
        adam = next((r["adam_new"] for r in rows if "adam_new" in r), {})
        lines.append(
            f"Times in ms, best (median) of {rows[0]['repeats']} after {rows[0]['warmup']} warm-ups. today: torch loss, "
            f"torch.optim.Adam(eps=1e-15); new: native loss, make_optimizer's Adam ({adam})."
        )
        lines.append("")
    lines.append("| N | image | measured | today | new | today / new |")
    lines.append("|---|---|---|---|---|---|")
    for r in rows:
        lines.append(
            f"| {r['n']:,} | {r['width']}x{r['height']} | {r['what']} | {ms(r['today'])} | {ms(r['new'])} | {ratio(r)} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    parser.add_argument("--threads", type=int, default=2, help="torch and native threads (default 2)")
    parser.add_argument("--gaussians", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=10, help="timed runs per measurement (after the warm-ups)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument(
        "--resolutions", default=",".join(f"{w}x{h}" for w, h in DEFAULT_RESOLUTIONS), help="e.g. 320x240,640x480"
    )
    args = parser.parse_args()
    if args.threads < 1:
        parser.error("--threads must be >= 1")
    resolutions = [tuple(int(v) for v in r.split("x")) for r in args.resolutions.split(",")]
    machine = machine_info(args.threads)
    rows = []
    for width, height in resolutions:
        for row in measure(args.gaussians, width, height, args.threads, args.repeats, args.warmup):
            row["machine"] = machine
            rows.append(row)
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))


if __name__ == "__main__":
    main()
