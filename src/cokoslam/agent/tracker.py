"""Per-frame camera tracking (DESIGN §4): odometry initialisation, then refinement against the submap.

Two refinements, run in this order when enabled:
- Gauss-Newton (`gn_iterations` > 0): Levenberg-Marquardt on the 6-DoF pose, each step one native
  pass that renders the frozen submap and accumulates J^T W J and J^T W r of a robust (Huber,
  L1-like) version of the loss below (rasterizer/pose_gn.py). A handful of passes, each costing
  about one forward+backward render, replace tens of Adam steps.
- Photometric Adam steps (`iterations` > 0), the reference method, described next.

The initial pose is chosen among candidates (odometry, constant velocity) by the frame-to-model
residual at each, so an odometry result that slid along a plane loses to the motion model.

The refinement optimises a small rigid correction D (quaternion + translation, Adam) applied in
the initial camera frame, against the current submap with its Gaussians frozen: the Gaussians are
moved into the initial camera frame once (no gradients for them), then every step transforms them
by D and renders with an identity viewmat, so autograd only flows into D. Loss per pixel:
    alpha^p * ( w * |rgb - rgb_gt|_1  +  (1 - w) * |depth - depth_gt| )
with depth terms only where the measured depth is valid and not an outlier. The pose with the
lowest loss seen is kept. No ground truth is read here.

Two savings that do not change the optimum: Gaussians that do not reach the image from the
initial pose are dropped before the loop (the correction is millimetres, so the visible set does
not change), and the loop stops early once the best loss has improved by less than
`converge_tol` (relative) over `converge_patience` steps.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from cokoslam.agent.odometry import RGBDOdometry, constant_velocity
from cokoslam.agent.rendering import render_gaussians
from cokoslam.config.params import schema_defaults
from cokoslam.config.schema import TrackingConfig
from cokoslam.geometry.se3 import invert
from cokoslam.geometry.torch_ops import pose_from_quat_trans, quat_multiply, transform_gaussians
from cokoslam.gaussians.model import GaussianModel
from cokoslam.rasterizer import Camera, RasterSettings
from cokoslam.rasterizer.pose_gn import PoseGNWeights, left_perturbation, pose_normal_equations, projected_radii
from cokoslam.types import Intrinsics

log = logging.getLogger(__name__)


@dataclass(frozen=True)
@schema_defaults(TrackingConfig)
class TrackerParams:
    """The tracking.* keys of the same names (defaults: config/schema.py TrackingConfig)."""

    iterations: int
    w_color: float
    lr_rotation: float
    lr_translation: float
    init_error_ratio: float
    extra_iterations_factor: int
    filter_outlier_depth: bool
    outlier_depth_factor: float
    alpha_power: float
    mask_invalid_depth: bool
    converge_tol: float
    converge_patience: int
    select_init: bool
    second_odometry_gate: float  # metres between the first odometry and constant velocity
    gn_iterations: int  # Levenberg-Marquardt steps on the pose (native normal equations), before the photometric steps
    gn_pixel_step: int  # every k-th row and column in those steps
    gn_fine_iterations: int  # then steps on every (k / 2)-th row and column
    gn_huber_color: float
    gn_huber_depth: float  # metres
    gn_depth_outlier: float  # metres: depth residuals above this are ignored
    gn_min_step: float  # stop when the step is below this (metres and radians)


@dataclass(frozen=True)
class TrackingResult:
    T_wc: np.ndarray  # [4, 4]
    init_source: str  # "odometry" | "constant_velocity" | "identity"
    initial_loss: float
    final_loss: float
    iterations: int


class Tracker:
    def __init__(self, params: TrackerParams, intrinsics: Intrinsics, odometry: RGBDOdometry | None, render_cfg: RasterSettings,
                 second_odometry: RGBDOdometry | None = None) -> None:
        self.p = params
        self.intr = intrinsics
        self.odometry = odometry
        self.second_odometry = second_odometry
        self.render_cfg = render_cfg
        self._recent_losses: deque[float] = deque(maxlen=20)

    def candidate_poses(self, poses: list[np.ndarray], prev_frame, frame) -> list[tuple[np.ndarray, str]]:
        """Initial-pose candidates, preferred first: odometry from the previous frame (when it
        succeeds), a second odometry method when the first failed or disagrees with constant
        velocity by more than `second_odometry_gate`, then constant velocity (or the previous pose)."""
        motion = constant_velocity(poses[-2], poses[-1]) if len(poses) >= 2 else None
        candidates: list[tuple[np.ndarray, str]] = []
        if self.odometry is not None:
            res = self.odometry.estimate(prev_frame.rgb, prev_frame.depth, frame.rgb, frame.depth)
            if res.ok:
                candidates.append((poses[-1] @ res.T_prev_cur, "odometry"))
            else:
                log.debug("frame %d: odometry failed (%s)", frame.index, res.reason)
            doubtful = not res.ok or (motion is not None and np.linalg.norm(candidates[0][0][:3, 3] - motion[:3, 3]) > self.p.second_odometry_gate)
            if self.second_odometry is not None and self.p.select_init and doubtful:
                res2 = self.second_odometry.estimate(prev_frame.rgb, prev_frame.depth, frame.rgb, frame.depth)
                if res2.ok:
                    candidates.append((poses[-1] @ res2.T_prev_cur, "odometry_2"))
        candidates.append((motion, "constant_velocity") if motion is not None else (poses[-1].copy(), "identity"))
        return candidates

    def select_initial_pose(self, model: GaussianModel, candidates: list[tuple[np.ndarray, str]], rgb, depth) -> tuple[np.ndarray, str]:
        """The candidate that best explains the frame against the current submap.

        Why: point-to-plane odometry can slide along a wall (translation parallel to a plane is
        unobservable from its geometry) and still report success; the frame-to-model residual
        sees the slide in the texture. Scores are residuals per unit of rendered alpha, so a pose
        that looks at empty map does not win by rendering nothing: a candidate whose coverage is
        below half of the best coverage is out.
        """
        if len(candidates) == 1 or len(model) == 0:
            return candidates[0]
        scored = [(self.score_pose(model, T, rgb, depth), T, source) for T, source in candidates]
        best_cover = max(cover for (_, cover), _, _ in scored)
        eligible = [(residual, T, source) for (residual, cover), T, source in scored if cover >= 0.5 * best_cover and np.isfinite(residual)]
        if not eligible:
            return candidates[0]
        residual, T, source = min(eligible, key=lambda e: e[0])
        return T, source

    @torch.no_grad()
    def score_pose(self, model: GaussianModel, T_wc: np.ndarray, rgb: np.ndarray, depth: np.ndarray) -> tuple[float, float]:
        """(residual per unit of weight, mean weight) of the tracking loss at T_wc."""
        dtype, device = model.dtype, model.device
        viewmat = torch.as_tensor(invert(T_wc), dtype=dtype, device=device)
        out = render_gaussians(model.means.detach(), model.quats.detach(), model.scales.detach(), model.opacities.detach(),
                               model.colors.detach(), self.intr, viewmat, self.render_cfg)
        gt_rgb = torch.as_tensor(rgb, dtype=dtype, device=device) / 255.0
        gt_depth = torch.as_tensor(depth, dtype=dtype, device=device)
        weighted, weight = self._residual(out, gt_rgb, gt_depth, gt_depth > 0)
        total = float(weight.sum())
        if total <= 0:
            return float("inf"), 0.0
        return float(weighted.sum()) / total, total / float(gt_depth.numel())

    def _residual(self, out, gt_rgb, gt_depth, depth_valid) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-pixel weighted loss and the per-pixel weight alpha^p."""
        weight = out.alpha.detach() ** self.p.alpha_power if self.p.alpha_power > 0 else torch.ones_like(out.alpha)
        color_err = (out.rgb - gt_rgb).abs().sum(-1)
        depth_err = (out.depth - gt_depth).abs()
        dmask = depth_valid
        if self.p.filter_outlier_depth and bool(dmask.any()):
            med = depth_err[dmask].detach().median()
            dmask = dmask & (depth_err.detach() < self.p.outlier_depth_factor * med.clamp_min(1e-6))
        cmask = depth_valid if self.p.mask_invalid_depth else torch.ones_like(depth_valid)
        per_pixel = self.p.w_color * color_err * cmask + (1.0 - self.p.w_color) * depth_err * dmask
        return weight * per_pixel, weight

    def _loss(self, model_cam: tuple, q: torch.Tensor, t: torch.Tensor, gt_rgb, gt_depth, depth_valid) -> torch.Tensor:
        means0, quats0, scales, opac, colors = model_cam
        D = pose_from_quat_trans(q, t)
        means, quats = means0 @ D[:3, :3].T + D[:3, 3], _rotate_quats(q, quats0)
        out = render_gaussians(means, quats, scales, opac, colors, self.intr, torch.eye(4, dtype=means.dtype, device=means.device), self.render_cfg)
        weighted, _ = self._residual(out, gt_rgb, gt_depth, depth_valid)
        return weighted.sum() / float(gt_depth.numel())

    def refine_gauss_newton(self, model: GaussianModel, T_init: np.ndarray, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        """Levenberg-Marquardt on the camera pose against the frozen submap: each step is one native
        pass that renders and accumulates the normal equations (rasterizer/pose_gn.py); a step is
        kept only when it lowers the robust cost, else the damping grows. Coarse to fine: up to
        `gn_iterations` steps on every gn_pixel_step-th row and column, then `gn_fine_iterations`
        on every (gn_pixel_step / 2)-th (costs on the two pixel sets are not compared: the fine
        phase starts with a pass of its own). Returns (T_wc, initial cost,
        final cost, passes)."""
        model = _on_cpu(model)  # the native kernel takes CPU tensors: a CPU copy of a CUDA submap
        dtype = model.dtype
        viewmat0 = torch.as_tensor(invert(T_init), dtype=dtype)
        settings = self.render_cfg
        with torch.no_grad():
            means0, quats0 = transform_gaussians(viewmat0, model.means.detach(), model.quats.detach())
        scales, opac, colors = model.scales.detach(), model.opacities.detach(), model.colors.detach()
        cam = Camera(viewmat=torch.eye(4, dtype=dtype), fx=self.intr.fx, fy=self.intr.fy, cx=self.intr.cx, cy=self.intr.cy,
                     width=self.intr.width, height=self.intr.height)
        # Gaussians that miss the image from the start stay out (the correction is millimetres).
        visible = projected_radii(means0, quats0, scales, cam, settings) > 0
        if not bool(visible.any()):
            return T_init, float("nan"), float("nan"), 0
        means0, quats0, scales, opac, colors = (x[visible] for x in (means0, quats0, scales, opac, colors))
        gt_rgb = torch.as_tensor(rgb, dtype=dtype) / 255.0
        gt_depth = torch.as_tensor(depth, dtype=dtype)

        def weights(step: int) -> PoseGNWeights:
            return PoseGNWeights(w_color=self.p.w_color, huber_color=self.p.gn_huber_color, huber_depth=self.p.gn_huber_depth,
                                 depth_outlier=self.p.gn_depth_outlier, alpha_power=self.p.alpha_power,
                                 color_needs_depth=self.p.mask_invalid_depth, pixel_step=step)

        def equations(D: np.ndarray, w: PoseGNWeights):
            Dt = torch.as_tensor(D, dtype=dtype)
            means = means0 @ Dt[:3, :3].T + Dt[:3, 3]
            return pose_normal_equations(means, quats0, scales, opac, colors, cam, settings, gt_rgb, gt_depth, w)

        D = np.eye(4)
        passes, initial, final = 0, float("nan"), float("nan")
        for pixel_step, steps in ((self.p.gn_pixel_step, self.p.gn_iterations), (max(1, self.p.gn_pixel_step // 2), self.p.gn_fine_iterations)):
            if steps <= 0:
                continue
            w = weights(pixel_step)
            ne = equations(D, w)
            passes += 1
            if passes == 1:
                initial = ne.cost
            damping = 1e-4
            for _ in range(steps):
                if ne.count < 6:
                    break
                H = ne.H + damping * np.diag(np.diag(ne.H) + 1e-12)
                try:
                    step = np.linalg.solve(H, -ne.g)
                except np.linalg.LinAlgError:
                    break
                D_new = left_perturbation(step) @ D
                ne_new = equations(D_new, w)
                passes += 1
                if ne_new.cost <= ne.cost:
                    D, ne, damping = D_new, ne_new, max(damping / 4, 1e-7)
                    if np.abs(step).max() < self.p.gn_min_step:
                        break
                else:
                    damping *= 8
            final = ne.cost
        if passes == 0 or not np.isfinite(initial):
            return T_init, float("nan"), float("nan"), passes
        D[:3, :3] = _orthonormalise(D[:3, :3])
        return invert(D @ invert(T_init)), initial, final, passes

    def refine(self, model: GaussianModel, T_init: np.ndarray, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        """Photometric refinement of T_init against `model`; returns (T_wc, initial loss, best loss, iterations)."""
        dtype, device = model.dtype, model.device
        viewmat0 = torch.as_tensor(invert(T_init), dtype=dtype, device=device)
        with torch.no_grad():
            means0, quats0 = transform_gaussians(viewmat0, model.means.detach(), model.quats.detach())
            frozen = (means0, quats0, model.scales.detach(), model.opacities.detach(), model.colors.detach())
            visible = render_gaussians(*frozen, self.intr, torch.eye(4, dtype=dtype, device=device), self.render_cfg).radii > 0
            if not bool(visible.any()):
                return T_init, float("nan"), float("nan"), 0
            frozen = tuple(x[visible] for x in frozen)
        gt_rgb = torch.as_tensor(rgb, dtype=dtype, device=device) / 255.0
        gt_depth = torch.as_tensor(depth, dtype=dtype, device=device)
        depth_valid = gt_depth > 0
        q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype, device=device, requires_grad=True)
        t = torch.zeros(3, dtype=dtype, device=device, requires_grad=True)
        opt = torch.optim.Adam([{"params": [q], "lr": self.p.lr_rotation}, {"params": [t], "lr": self.p.lr_translation}])

        iterations = self.p.iterations
        best = (float("inf"), q.detach().clone(), t.detach().clone())
        history: list[float] = []  # best loss after each step
        initial = float("nan")
        it = 0
        while it < iterations:
            opt.zero_grad(set_to_none=True)
            loss = self._loss(frozen, q, t, gt_rgb, gt_depth, depth_valid)
            value = float(loss.detach())
            if it == 0:
                initial = value
                if self._recent_losses and value > self.p.init_error_ratio * float(np.median(self._recent_losses)):
                    iterations = self.p.iterations * self.p.extra_iterations_factor  # unusually bad start
            if value < best[0]:
                best = (value, q.detach().clone(), t.detach().clone())
            loss.backward()
            opt.step()
            it += 1
            history.append(best[0])
            k = self.p.converge_patience
            if self.p.converge_tol > 0 and len(history) > k and history[-k - 1] - history[-1] <= self.p.converge_tol * history[-k - 1]:
                break
        if iterations == 0:
            return T_init, float("nan"), float("nan"), 0
        self._recent_losses.append(best[0])
        D = pose_from_quat_trans(best[1], best[2]).detach().cpu().numpy().astype(np.float64)
        D[:3, :3] = _orthonormalise(D[:3, :3])
        T_wc = invert(D @ invert(T_init))  # in float64: viewmat0 is the float32 copy the renderer used
        return T_wc, initial, best[0], it

    def track(self, model: GaussianModel, poses: list[np.ndarray], prev_frame, frame) -> TrackingResult:
        result = self._track(model, poses, prev_frame, frame)
        # Keep every pose exactly rigid: constant velocity multiplies three poses, so round-off in
        # one grows geometrically over frames of it (seen: 1e-6 to 4e-2 in 30 frames).
        result.T_wc[:3, :3] = _orthonormalise(result.T_wc[:3, :3])
        return result

    def _track(self, model: GaussianModel, poses: list[np.ndarray], prev_frame, frame) -> TrackingResult:
        candidates = self.candidate_poses(poses, prev_frame, frame)
        if self.p.select_init and len(candidates) > 1 and _agree(candidates, self.p.second_odometry_gate):
            T_init, source = candidates[0]  # within the gate: either start converges to the same pose
        elif self.p.select_init:
            T_init, source = self.select_initial_pose(model, candidates, frame.rgb, frame.depth)
        else:
            T_init, source = candidates[0]
        if len(model) == 0:
            return TrackingResult(T_init, source, float("nan"), float("nan"), 0)
        gn_passes, gn_initial, gn_final = 0, float("nan"), float("nan")
        if self.p.gn_iterations > 0:
            T_init, gn_initial, gn_final, gn_passes = self.refine_gauss_newton(model, T_init, frame.rgb, frame.depth)
            source += "+gn"
        if self.p.iterations == 0:
            return TrackingResult(T_init, source, gn_initial, gn_final, gn_passes)
        T_wc, initial, final, iters = self.refine(model, T_init, frame.rgb, frame.depth)
        return TrackingResult(T_wc, source, initial, final, iters)


def _agree(candidates: list[tuple[np.ndarray, str]], gate: float) -> bool:
    """All candidate positions within `gate` metres of the first's."""
    first = candidates[0][0][:3, 3]
    return all(np.linalg.norm(T[:3, 3] - first) <= gate for T, _ in candidates[1:])


def _on_cpu(model: GaussianModel) -> GaussianModel:
    """`model` itself when it is on CPU, else a CPU copy of its parameters (no optimiser state;
    nothing is written back): for the Gauss-Newton pass, whose native kernel is CPU-only."""
    if model.device.type == "cpu":
        return model
    return GaussianModel.from_raw({name: p.detach().cpu() for name, p in model.params.items()})


def _rotate_quats(q: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    qn = q / q.norm()
    return quat_multiply(qn.expand_as(quats), quats)


def _orthonormalise(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R
