"""backend="cpu": autograd over the native C++/OpenMP kernels (cpp/cokoslam/raster/).

Forward: _project -> _bin_tiles -> _rasterize_fwd. Backward: _rasterize_bwd -> _project_bwd,
both hand-written. When gradients will be needed, _rasterize_fwd fills a _CompositeRecord of what it
gathered per tile, and _rasterize_bwd replays it instead of gathering again (the same bits).
Tensors cross into C++ zero-copy (contiguous CPU tensors through DLPack).
"""

from __future__ import annotations

from typing import Any

import torch

from cokoslam.rasterizer._backend import native_module
from cokoslam.rasterizer.camera import Camera
from cokoslam.rasterizer.settings import RasterSettings, RenderOutput


def _native_params(camera: Camera, settings: RasterSettings) -> tuple[Any, Any]:
    nm = native_module()
    viewmat = camera.viewmat.detach().to(device="cpu", dtype=torch.float64).contiguous()
    cam = nm._make_camera(
        viewmat, camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height, camera.near, camera.far
    )
    params = nm._make_composite_params(
        camera.width,
        camera.height,
        settings.tile_size,
        settings.alpha_min,
        settings.alpha_max,
        settings.transmittance_min,
        *settings.background,
    )
    return cam, params


# Whether the backward replays the forward's per-tile gather (_CompositeRecord); the same bits
# either way. Off only to measure the difference (benchmarks/bm_replay.py).
REPLAY_GATHER = True


class _RenderFunction(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        means: torch.Tensor,  # [N, 3]
        quats: torch.Tensor,  # [N, 4]
        scales: torch.Tensor,  # [N, 3]
        opacities: torch.Tensor,  # [N]
        colors: torch.Tensor,  # [N, 3]
        camera: Camera,
        settings: RasterSettings,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        nm = native_module()
        cam, params = _native_params(camera, settings)
        threads = settings.num_threads
        n, h, w = means.shape[0], camera.height, camera.width
        dtype = means.dtype
        m, q, s, o, c = (t.detach().contiguous() for t in (means, quats, scales, opacities, colors))

        means2d = torch.empty(n, 2, dtype=dtype)
        conics = torch.empty(n, 3, dtype=dtype)
        depths = torch.empty(n, dtype=dtype)
        radii = torch.empty(n, dtype=torch.int32)
        nm._project(m, q, s, cam, settings.eps2d, means2d, conics, depths, radii, threads)
        bins = nm._bin_tiles(means2d, conics, o, depths, radii, params, threads)  # numpy arrays

        rgb = torch.empty(h, w, 3, dtype=dtype)
        depth = torch.empty(h, w, dtype=dtype)
        alpha = torch.empty(h, w, dtype=dtype)
        final_t = torch.empty(h, w, dtype=dtype)
        last = torch.empty(h, w, dtype=torch.int32)
        # With gradients to come, the kernel keeps what it gathered per tile, so that the backward
        # replays it instead of gathering again (a few MB per view; freed with the graph).
        record = nm._CompositeRecord() if REPLAY_GATHER and any(ctx.needs_input_grad[:5]) else None
        nm._rasterize_fwd(
            means2d, conics, o, c, depths, radii, *bins, params, rgb, depth, alpha, final_t, last, threads, record
        )

        ctx.save_for_backward(means, quats, scales, opacities, colors, means2d, conics, depths, radii, final_t, last)
        ctx.native = (cam, params, bins, settings.eps2d, threads, record)
        ctx.mark_non_differentiable(radii)
        return rgb, depth, alpha, radii

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: Any,
        v_rgb: torch.Tensor,  # [H, W, 3]
        v_depth: torch.Tensor,  # [H, W]
        v_alpha: torch.Tensor,  # [H, W]
        _v_radii: torch.Tensor | None,
    ) -> tuple[torch.Tensor | None, ...]:
        nm = native_module()
        means, quats, scales, opacities, colors, means2d, conics, depths, radii, final_t, last = ctx.saved_tensors
        cam, params, bins, eps2d, threads, record = ctx.native
        need = ctx.needs_input_grad[:5]
        # Tracking needs only means/quats; colour-only mapping skips the geometric gradients.
        need_geometry = any(need[:3])
        n, dtype = means.shape[0], means.dtype
        m, q, s, o, c = (t.detach().contiguous() for t in (means, quats, scales, opacities, colors))

        v_means2d = torch.empty(n, 2, dtype=dtype)
        v_conics = torch.empty(n, 3, dtype=dtype)
        v_opacities = torch.empty(n, dtype=dtype)
        v_colors = torch.empty(n, 3, dtype=dtype)
        v_depths = torch.empty(n, dtype=dtype)
        nm._rasterize_bwd(
            means2d, conics, o, c, depths, radii, *bins, params, final_t, last,
            v_rgb.contiguous(), v_depth.contiguous(), v_alpha.contiguous(), need_geometry,
            v_means2d, v_conics, v_opacities, v_colors, v_depths, threads, record,
        )  # fmt: skip
        v_means = v_quats = v_scales = None
        if need_geometry:
            v_means = torch.empty(n, 3, dtype=dtype)
            v_quats = torch.empty(n, 4, dtype=dtype)
            v_scales = torch.empty(n, 3, dtype=dtype)
            nm._project_bwd(
                m, q, s, radii, v_means2d, v_conics, v_depths, cam, eps2d, v_means, v_quats, v_scales, threads
            )
        return (
            v_means if need[0] else None,
            v_quats if need[1] else None,
            v_scales if need[2] else None,
            v_opacities if need[3] else None,
            v_colors if need[4] else None,
            None,
            None,
        )


def render(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    camera: Camera,
    settings: RasterSettings,
) -> RenderOutput:
    """backend="cpu"; inputs are already checked (CPU tensors, one float dtype)."""
    rgb, depth, alpha, radii = _RenderFunction.apply(means, quats, scales, opacities, colors, camera, settings)
    return RenderOutput(rgb, depth, alpha, radii, radii > 0)
