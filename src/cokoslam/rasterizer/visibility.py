"""Which Gaussians a camera sees: the `cd` transmission rule, shared by the agent (which drops them
from a finished submap) and the server (which takes the same surface from the next submap as a
merge target), so that both sides draw the line in the same place."""

from __future__ import annotations

import numpy as np
import torch

from cokoslam.gaussians.model import GaussianModel
from cokoslam.geometry.projection import project
from cokoslam.geometry.se3 import invert, transform_points
from cokoslam.rasterizer.pinhole import render_gaussians
from cokoslam.rasterizer.settings import RasterSettings
from cokoslam.types import Intrinsics

# A Gaussian is on the surface a camera observes when its centre is within this distance (or 3 of
# its standard deviations, whichever is larger) of that frame's depth along the ray.
COVISIBLE_MARGIN_M = 0.05


@torch.no_grad()
def visible_from(model: GaussianModel, intr: Intrinsics, T_wc: np.ndarray, render_cfg: RasterSettings) -> torch.Tensor:
    """[N] bool: Gaussians whose footprint lands in the image seen from T_wc (occlusion ignored)."""
    viewmat = torch.as_tensor(invert(T_wc), dtype=model.dtype, device=model.device)
    out = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, intr, viewmat, render_cfg)
    return out.radii > 0


@torch.no_grad()
def covisible_with(model: GaussianModel, intr: Intrinsics, T_wc: np.ndarray, depth: np.ndarray, render_cfg: RasterSettings,
                   margin: float = COVISIBLE_MARGIN_M) -> torch.Tensor:
    """[N] bool: Gaussians the camera at T_wc actually sees: in its image (`visible_from`) and on the
    surface its depth [H, W] observes at the centre's pixel, not hidden behind it.

    Why not the frustum alone (the authors' rule): it also drops what the next anchor cannot see
    (behind furniture, past its valid depth), which the next submap then never maps: measured on
    the ablation's cd cells, merged PSNR 21.9 dB against 33.5 dB for rd."""
    inside = visible_from(model, intr, T_wc, render_cfg).cpu().numpy()
    cam = transform_points(model.means.detach().double().cpu().numpy(), invert(T_wc))
    uv, z = project(cam, intr.K)
    sigma = 3.0 * model.scales.detach().double().cpu().numpy().max(1)
    on_surface = np.zeros(len(z), dtype=bool)
    idx = np.flatnonzero(inside & (z > 1e-3))
    if idx.size:
        u = np.floor(uv[idx, 0] + 0.5).astype(np.int64)
        v = np.floor(uv[idx, 1] + 0.5).astype(np.int64)
        ok = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
        idx, u, v = idx[ok], u[ok], v[ok]
        observed = depth[v, u]
        on_surface[idx] = (observed > 0) & (np.abs(z[idx] - observed) <= np.maximum(margin, sigma[idx]))
    return torch.from_numpy(on_surface).to(model.device)
