"""Submap mapping (DESIGN §4): seeding, isotropic initial scales, the paper's loss, compaction, pruning.

    L = lambda_c [(1 - rho) L1(colour) + rho (1 - SSIM)] + lambda_d L1(depth) + lambda_r L_reg

L1 terms are means over pixels with valid measured depth; SSIM is over the whole image; L_reg is
the isotropy regulariser mean |s - mean_axes(s)|. Every iteration renders the current keyframe and
up to `keyframes_per_iteration - 1` other keyframes of the submap (0 = all of them, the reference),
and takes one Adam step on the mean loss. Colours are optimised (the reference froze them by
accident). GaussianSPA runs inside its window and removes the Gaussians it zeroed at the window's
end; Gaussians with opacity below `prune_opacity` are pruned at the end of the call.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree

from cokoslam.agent.compaction import CompactionSchedule, GaussianSPA
from cokoslam.agent.rendering import render_gaussians
from cokoslam.config.params import schema_defaults
from cokoslam.config.schema import CompactionConfig, MappingConfig
from cokoslam.gaussians.model import GaussianModel, LearningRates
from cokoslam.geometry.projection import backproject_pixels
from cokoslam.geometry.se3 import invert, transform_points
from cokoslam.losses import mapping_loss
from cokoslam.rasterizer import RasterSettings
from cokoslam.types import Intrinsics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
@schema_defaults(MappingConfig)
class MapperParams:
    """The mapping.* keys of the same names (defaults: config/schema.py MappingConfig) and the
    learning rates (mapping.lr_*, grouped)."""

    lr: LearningRates
    iterations: int
    new_submap_iterations: int
    new_submap_points: int
    new_submap_gradient_points: int
    keyframe_seed_fraction: float
    keyframe_seed_edges: bool
    seed_alpha_threshold: float
    seed_depth_outlier_factor: float
    seed_depth_factor: float
    init_opacity: float
    init_scale_factor: float
    prune_opacity: float
    ssim_weight: float
    lambda_color: float
    lambda_depth: float
    lambda_reg: float
    keyframes_per_iteration: int


@dataclass(frozen=True)
@schema_defaults(CompactionConfig)
class CompactionParams:
    """The compaction.* keys of the same names (defaults: config/schema.py CompactionConfig).
    phase: "mapping" = in every mapping call (the paper), "finalize" = once per submap, or "both"."""

    delta: float
    kappa: float
    epsilon: float
    start: float
    end: float
    phase: str
    finalize_iterations: int
    finalize_kappa: float
    finalize_start: float
    finalize_end: float
    finalize_keyframes_per_iteration: int | None


@dataclass
class Keyframe:
    """A keyframe as the mapper needs it: images as tensors, pose, and its descriptor."""

    frame_index: int
    rgb: torch.Tensor  # [H, W, 3] in [0, 1]
    depth: torch.Tensor  # [H, W] metres
    T_wc: np.ndarray  # [4, 4]
    feature: np.ndarray | None = None
    viewmat: torch.Tensor = field(init=False)  # [4, 4] world-to-camera

    def __post_init__(self) -> None:
        self.viewmat = torch.as_tensor(invert(self.T_wc), dtype=self.rgb.dtype, device=self.rgb.device)


@dataclass(frozen=True)
class MappingStats:
    seeded: int
    removed_by_compaction: int
    pruned: int
    gaussians: int
    final_loss: float
    iterations: int


class Mapper:
    def __init__(self, params: MapperParams, intrinsics: Intrinsics, render_cfg: RasterSettings, compaction: CompactionParams | None, seed: int = 0) -> None:
        self.p = params
        self.intr = intrinsics
        self.render_cfg = render_cfg
        self.compaction = compaction
        self._rng = np.random.default_rng(seed)
        self._K = intrinsics.K

    # ----- seeding ----------------------------------------------------------------------------
    def _backproject(self, kf: Keyframe, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points and colours [M, 3] of flat pixel indices (depth pushed slightly behind)."""
        h, w = kf.depth.shape
        v, u = np.divmod(pixels, w)
        z = kf.depth.cpu().numpy().reshape(-1)[pixels].astype(np.float64) * self.p.seed_depth_factor
        world = transform_points(backproject_pixels(u, v, z, self._K), kf.T_wc)
        colors = kf.rgb.cpu().numpy().reshape(-1, 3)[pixels]
        return world, colors

    @staticmethod
    def _gray(kf: Keyframe) -> np.ndarray:
        """[H, W] uint8 grey image of the keyframe's colour."""
        return cv2.cvtColor((kf.rgb.cpu().numpy() * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)

    @staticmethod
    def _edge_mask(gray: np.ndarray) -> np.ndarray:
        """[H*W] bool: Canny edges of a grey image, dilated by a 2x2 kernel (the reference's edge seeds)."""
        edges = cv2.dilate(cv2.Canny(gray, 100, 200, apertureSize=3, L2gradient=True), np.ones((2, 2), np.uint8))
        return edges.reshape(-1) > 0

    def new_submap_pixels(self, kf: Keyframe) -> np.ndarray:
        """Random + gradient-weighted + edge pixels with valid depth (flat indices, unique)."""
        depth = kf.depth.cpu().numpy()
        valid = (depth.reshape(-1) > 0)
        n_pix = valid.size
        gray = self._gray(kf)
        chosen = [self._rng.choice(n_pix, size=min(self.p.new_submap_points, n_pix), replace=False)]
        if self.p.new_submap_gradient_points > 0:
            gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
            gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
            mag = np.sqrt(gx * gx + gy * gy).reshape(-1).astype(np.float64)
            if mag.sum() > 0:
                chosen.append(self._rng.choice(n_pix, size=self.p.new_submap_gradient_points, replace=True, p=mag / mag.sum()))
        chosen.append(np.flatnonzero(self._edge_mask(gray)))
        pixels = np.unique(np.concatenate(chosen))
        return pixels[valid[pixels]]

    @torch.no_grad()
    def keyframe_pixels(self, model: GaussianModel, kf: Keyframe) -> np.ndarray:
        """Pixels the submap does not explain: low alpha, or the measured surface in front of the rendered one.
        With mapping.keyframe_seed_fraction < 1 only that random fraction of them (plus, with
        keyframe_seed_edges, all of them on image edges)."""
        out = self._render(model, kf)
        alpha = out.alpha.cpu().numpy().reshape(-1)
        gt = kf.depth.cpu().numpy().reshape(-1)
        valid = gt > 0
        rendered = out.depth.cpu().numpy().reshape(-1) / np.maximum(alpha, 1e-6)
        err = np.abs(rendered - gt)
        med = np.median(err[valid]) if valid.any() else 0.0
        behind = (rendered > gt) & (err > self.p.seed_depth_outlier_factor * med)
        pixels = np.flatnonzero(((alpha < self.p.seed_alpha_threshold) | behind) & valid)
        if self.p.keyframe_seed_fraction < 1.0 and len(pixels):
            edge = self._edge_mask(self._gray(kf))[pixels] if self.p.keyframe_seed_edges else np.zeros(len(pixels), bool)
            rest = pixels[~edge]
            keep = round(self.p.keyframe_seed_fraction * len(rest))
            pixels = np.sort(np.concatenate([pixels[edge], self._rng.choice(rest, size=keep, replace=False)]))
        return pixels

    def seed(self, model: GaussianModel, kf: Keyframe, pixels: np.ndarray) -> int:
        """Add Gaussians at back-projected pixels; isotropic scale from the 3-NN distance."""
        if len(pixels) == 0:
            return 0
        points, colors = self._backproject(kf, pixels)
        existing = model.means.detach().cpu().numpy().astype(np.float64)
        all_points = np.concatenate([existing, points], 0) if len(existing) else points
        k = min(4, len(all_points))
        if k > 1:
            dist, _ = cKDTree(all_points).query(points, k=k)
            mean_sq = np.mean(dist[:, 1:] ** 2, axis=1)  # the first neighbour is the point itself
        else:
            mean_sq = np.full(len(points), 1e-4)
        scale = np.sqrt(self.p.init_scale_factor * np.clip(mean_sq, 1e-7, None))
        dtype, device = model.dtype, model.device
        model.add(
            torch.as_tensor(points, dtype=dtype, device=device),
            torch.as_tensor(colors, dtype=dtype, device=device),
            torch.as_tensor(np.repeat(scale[:, None], 3, 1), dtype=dtype, device=device),
            self.p.init_opacity,
        )
        return len(points)

    # ----- optimisation -----------------------------------------------------------------------
    def _render(self, model: GaussianModel, kf: Keyframe):
        return render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, self.intr, kf.viewmat, self.render_cfg)

    def view_loss(self, model: GaussianModel, kf: Keyframe) -> torch.Tensor:
        out = self._render(model, kf)
        return mapping_loss(out.rgb, out.depth, kf.rgb, kf.depth, self.p.ssim_weight, self.p.lambda_color,
                            self.p.lambda_depth, num_threads=self.render_cfg.num_threads)

    def regulariser(self, model: GaussianModel) -> torch.Tensor:
        s = model.scales
        return (s - s.mean(dim=1, keepdim=True)).abs().mean()

    def optimise(self, model: GaussianModel, keyframes: list[Keyframe], iterations: int, compaction: CompactionParams | None = None,
                 current_in_every_step: bool = True, lr: LearningRates | None = None, views_per_step: int | None = None) -> MappingStats:
        """Optimise over `keyframes`; with `current_in_every_step`, `keyframes[-1]` (the current
        keyframe) is in every step and the others are sampled, else all are sampled alike.
        `views_per_step` (default mapping.keyframes_per_iteration; 0 = all) keyframes are rendered
        per step. `compaction` runs GaussianSPA inside this call's window."""
        per_step = self.p.keyframes_per_iteration if views_per_step is None else views_per_step
        if current_in_every_step:
            current, others = [keyframes[-1]], keyframes[:-1]
            n_other = len(others) if per_step <= 0 else min(len(others), per_step - 1)
        else:
            current, others = [], keyframes
            n_other = len(others) if per_step <= 0 else min(len(others), per_step)
        model.set_requires_grad(True)
        opt = model.make_optimizer(self.p.lr if lr is None else lr)
        spa, sched = None, None
        if compaction is not None and iterations > 0:
            c = compaction
            spa = GaussianSPA(c.delta, c.kappa, c.epsilon)
            sched = CompactionSchedule.for_iterations(iterations, c.start, c.end)
        removed = 0
        last = float("nan")
        for it in range(iterations):
            if len(model) == 0:
                break
            if spa is not None and it == sched.start:
                spa.begin(model.opacities.detach())
            views = current + ([others[i] for i in self._rng.choice(len(others), n_other, replace=False)] if n_other else [])
            loss = sum(self.view_loss(model, kf) for kf in views) / len(views)
            loss = loss + self.p.lambda_reg * self.regulariser(model)
            in_window = spa is not None and sched.start <= it < sched.end and spa.active
            if in_window:
                loss = loss + spa.penalty(model.opacities)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            last = float(loss.detach())
            if in_window:
                spa.step(model.opacities.detach())
                if spa.converged or it == sched.end - 1:
                    keep = ~spa.zero_mask()
                    removed += int((~keep).sum())
                    if removed:
                        model.remove(keep)
                    spa.finish()  # penalty off for the remaining (recovery) iterations
        model.set_requires_grad(False)
        with torch.no_grad():
            keep = model.opacities >= self.p.prune_opacity
        pruned = int((~keep).sum())
        if pruned:
            model.remove(keep)
        model.optimizer = None
        return MappingStats(0, removed, pruned, len(model), last, iterations)

    def compact_submap(self, model: GaussianModel, keyframes: list[Keyframe]) -> MappingStats:
        """GaussianSPA once over the finished submap: every keyframe is a view, the sparsity target is
        `finalize_kappa` of the submap, and the steps after the window's end let the kept Gaussians
        take over from the removed ones. Why: per mapping call the paper's kappa acts on the freshly
        seeded Gaussians of one view, which the next keyframes need; over the whole submap the
        redundant ones (seen better from elsewhere) are the ones that go."""
        c = self.compaction
        if c is None or c.phase not in ("finalize", "both") or c.finalize_iterations <= 0 or len(model) == 0:
            return MappingStats(0, 0, 0, len(model), float("nan"), 0)
        phase = dataclasses.replace(c, kappa=c.finalize_kappa, start=c.finalize_start, end=c.finalize_end)
        return self.optimise(model, keyframes, c.finalize_iterations, phase, current_in_every_step=False,
                             views_per_step=c.finalize_keyframes_per_iteration)

    def map(self, model: GaussianModel, keyframes: list[Keyframe], new_submap: bool) -> MappingStats:
        """Seed from the current keyframe (`keyframes[-1]`), then optimise over the submap's keyframes."""
        kf = keyframes[-1]
        pixels = self.new_submap_pixels(kf) if new_submap else self.keyframe_pixels(model, kf)
        seeded = self.seed(model, kf, pixels)
        compaction = self.compaction if self.compaction is not None and self.compaction.phase in ("mapping", "both") else None
        stats = self.optimise(model, keyframes, self.p.new_submap_iterations if new_submap else self.p.iterations, compaction)
        return MappingStats(seeded, stats.removed_by_compaction, stats.pruned, stats.gaussians, stats.final_loss, stats.iterations)
