"""Pure-PyTorch twin of the native rasterizer: the definition of the math and the test oracle.

Readable rather than fast; autograd provides the backward. Each function mirrors one native op
(cpp/cokoslam/raster/): `_project` (project.cpp), `_bin_tiles` (bin.cpp), `_composite`
(rasterize_fwd.cpp). Conventions: docs/conventions.md.

Memory stays bounded: compositing runs over chunks of tiles, each holding at most
`_CHUNK_ELEMENTS` (pixel, Gaussian) pairs, and each chunk is checkpointed so that autograd keeps
only its inputs, recomputing the pairs during the backward.
"""

from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from cokoslam.geometry.torch_ops import quat_to_rotmat
from cokoslam.rasterizer.camera import Camera
from cokoslam.rasterizer.settings import RasterSettings, RenderOutput

_MAX_RADIUS = 2.0**30  # radii are clamped to this (int32 output), as in camera.hpp
_CHUNK_ELEMENTS = 1 << 20


def _project(
    means: torch.Tensor,  # [N, 3] world frame
    quats: torch.Tensor,  # [N, 4] wxyz
    scales: torch.Tensor,  # [N, 3] linear
    camera: Camera,
    eps2d: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """EWA projection. Returns means2d [N, 2], conics [N, 3] (a, b, c), depths [N], radii [N] int32.

    Culled Gaussians (z outside [near, far], det <= 0, or a square [mean2d +- radius] holding no
    pixel centre) get radius 0 and zeros elsewhere.
    """
    dtype = means.dtype
    viewmat = camera.viewmat.to(dtype)
    W, tvec = viewmat[:3, :3], viewmat[:3, 3]  # [3, 3], [3]
    mx, my, mz = means.unbind(-1)
    # Written out left to right like the C++ so both backends get bitwise-identical depths
    # (the depth sort must agree exactly).
    x = W[0, 0] * mx + W[0, 1] * my + W[0, 2] * mz + tvec[0]
    y = W[1, 0] * mx + W[1, 1] * my + W[1, 2] * mz + tvec[1]
    z = W[2, 0] * mx + W[2, 1] * my + W[2, 2] * mz + tvec[2]
    valid = (z >= camera.near) & (z <= camera.far)
    z_safe = torch.where(valid, z, torch.ones_like(z))  # keeps culled entries finite for autograd

    R = quat_to_rotmat(quats)  # [N, 3, 3]
    M = R * scales[:, None, :]  # R diag(s)
    cov3d = M @ M.transpose(1, 2)  # [N, 3, 3]
    V = W @ cov3d @ W.T  # camera frame

    # Jacobian of the perspective projection; x/z and y/z are clamped for off-screen centres.
    lim_xn, lim_xp, lim_yn, lim_yp = camera.jacobian_limits()
    ux = torch.clamp(x / z_safe, -lim_xn, lim_xp)
    uy = torch.clamp(y / z_safe, -lim_yn, lim_yp)
    zero = torch.zeros_like(z)
    J = torch.stack(
        [camera.fx / z_safe, zero, -camera.fx * ux / z_safe, zero, camera.fy / z_safe, -camera.fy * uy / z_safe],
        dim=-1,
    ).reshape(-1, 2, 3)
    cov2d = J @ V @ J.transpose(1, 2)  # [N, 2, 2]
    p = cov2d[:, 0, 0] + eps2d  # low-pass filter
    q = cov2d[:, 0, 1]
    s = cov2d[:, 1, 1] + eps2d
    det = p * s - q * q
    valid = valid & torch.isfinite(det) & (det > 0)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([s / det_safe, -q / det_safe, p / det_safe], dim=-1)

    with torch.no_grad():
        mid = 0.5 * (p + s)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0))
        radius = torch.clamp(torch.ceil(3 * torch.sqrt(lam)), max=_MAX_RADIUS)
        radius = torch.where(valid, radius, torch.zeros_like(radius))
    u = camera.fx * x / z_safe + camera.cx
    v = camera.fy * y / z_safe + camera.cy
    with torch.no_grad():
        on_screen = (u + radius >= 0) & (u - radius <= camera.width - 1)
        on_screen &= (v + radius >= 0) & (v - radius <= camera.height - 1)
        visible = valid & on_screen & (radius > 0)
    means2d = torch.where(visible[:, None], torch.stack([u, v], dim=-1), 0)
    conics = torch.where(visible[:, None], conics, 0)
    depths = torch.where(visible, z, 0)
    radii = torch.where(visible, radius, 0).to(torch.int32)
    return means2d, conics, depths, radii


def _bin_tiles(
    means2d: torch.Tensor,  # [N, 2]
    depths: torch.Tensor,  # [N]
    radii: torch.Tensor,  # [N] int32
    width: int,
    height: int,
    tile_size: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-tile lists: tile_offsets [n_tiles + 1] int64, tile_gauss [n_isect] int64.

    A visible Gaussian joins every tile that holds a pixel centre of its square
    [mean2d +- radius]. Within a tile, entries are sorted by (depth, Gaussian index).
    """
    n_tx = (width + tile_size - 1) // tile_size
    n_ty = (height + tile_size - 1) // tile_size
    with torch.no_grad():
        ids = torch.nonzero(radii > 0).flatten()  # ascending index
        ids = ids[torch.sort(depths[ids], stable=True).indices]  # (depth, index) order
        r = radii[ids].to(means2d.dtype)
        mx, my = means2d[ids, 0], means2d[ids, 1]
        c0 = torch.ceil(mx - r).clamp(min=0).long() // tile_size
        c1 = torch.floor(mx + r).clamp(max=width - 1).long() // tile_size
        r0 = torch.ceil(my - r).clamp(min=0).long() // tile_size
        r1 = torch.floor(my + r).clamp(max=height - 1).long() // tile_size
        nx, ny = c1 - c0 + 1, r1 - r0 + 1
        counts = nx * ny
        entry_gauss = torch.repeat_interleave(ids, counts)
        # Position of each entry inside its Gaussian's tile rectangle, row-major.
        first = torch.cumsum(counts, 0) - counts
        local = torch.arange(int(counts.sum()), device=ids.device) - torch.repeat_interleave(first, counts)
        nx_e = torch.repeat_interleave(nx, counts)
        tx = torch.repeat_interleave(c0, counts) + local % nx_e
        ty = torch.repeat_interleave(r0, counts) + local // nx_e
        entry_tile = ty * n_tx + tx
        order = torch.sort(entry_tile, stable=True).indices  # keeps the depth order inside a tile
        tile_gauss = entry_gauss[order]
        tile_counts = torch.bincount(entry_tile, minlength=n_tx * n_ty)
        tile_offsets = torch.zeros(n_tx * n_ty + 1, dtype=torch.int64, device=ids.device)
        tile_offsets[1:] = torch.cumsum(tile_counts, 0)
    return tile_offsets, tile_gauss


def _composite_chunk(
    px: torch.Tensor,  # [B, P] pixel-centre x of each tile pixel
    py: torch.Tensor,  # [B, P]
    gauss: torch.Tensor,  # [B, K] Gaussian index per list entry (padding: any index)
    pad: torch.Tensor,  # [B, K] True for padding
    means2d: torch.Tensor,  # [N, 2]
    conics: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    depths: torch.Tensor,  # [N]
    radii: torch.Tensor,  # [N]
    background: torch.Tensor,  # [3]
    alpha_min: float,
    alpha_max: float,
    transmittance_min: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Front-to-back compositing of B tiles. Returns rgb [B, P, 3], depth [B, P], alpha [B, P]."""
    mx = means2d[gauss, 0][:, None, :]  # [B, 1, K]
    my = means2d[gauss, 1][:, None, :]
    a, b, c = (conics[gauss, i][:, None, :] for i in range(3))
    r = radii[gauss].to(means2d.dtype)[:, None, :]
    u, v = px[:, :, None], py[:, :, None]  # [B, P, 1]
    dx, dy = u - mx, v - my  # [B, P, K]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp(opacities[gauss][:, None, :] * torch.exp(-sigma), max=alpha_max)
    inside = (u >= mx - r) & (u <= mx + r) & (v >= my - r) & (v <= my + r) & ~pad[:, None, :]
    used = inside & (alpha >= alpha_min)
    alpha = torch.where(used, alpha, 0)
    # T after each entry; entries that are skipped multiply by exactly 1. T only decreases, so
    # "T after this entry > transmittance_min" holds for a prefix: the first entry that would
    # bring T to <= transmittance_min stops the pixel and is itself not counted.
    t_after = torch.cumprod(1 - alpha, dim=-1)
    counted = used & (t_after > transmittance_min)
    t_before = torch.cat([torch.ones_like(t_after[..., :1]), t_after[..., :-1]], dim=-1)
    w = torch.where(counted, alpha * t_before, 0)  # [B, P, K]
    t_final = torch.prod(torch.where(counted, 1 - alpha, 1), dim=-1)  # [B, P]
    rgb = torch.einsum("bpk,bkc->bpc", w, colors[gauss]) + t_final[..., None] * background
    depth = (w * depths[gauss][:, None, :]).sum(-1)
    return rgb, depth, w.sum(-1)


def _composite(
    means2d: torch.Tensor,  # [N, 2]
    conics: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    depths: torch.Tensor,  # [N]
    radii: torch.Tensor,  # [N] int32
    tile_offsets: torch.Tensor,  # [n_tiles + 1]
    tile_gauss: torch.Tensor,  # [n_isect]
    width: int,
    height: int,
    settings: RasterSettings,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """rgb [H, W, 3], depth [H, W], alpha [H, W] from the per-tile lists of `_bin_tiles`."""
    ts = settings.tile_size
    n_tx, n_ty = (width + ts - 1) // ts, (height + ts - 1) // ts
    dtype, device = means2d.dtype, means2d.device
    background = torch.tensor(settings.background, dtype=dtype, device=device)
    counts = (tile_offsets[1:] - tile_offsets[:-1]).tolist()
    local_y, local_x = torch.meshgrid(torch.arange(ts, device=device), torch.arange(ts, device=device), indexing="ij")
    local_x, local_y = local_x.reshape(-1).to(dtype), local_y.reshape(-1).to(dtype)  # [P]

    if tile_gauss.numel() == 0:
        # Nothing to composite. The zero terms keep the outputs on the autograd graph, so a
        # backward still runs (and gives zero gradients) when no Gaussian is visible.
        zero = sum(t.sum() for t in (means2d, conics, opacities, colors, depths)) * 0
        rgb = background.expand(height, width, 3) + zero
        return rgb, torch.zeros(height, width, dtype=dtype, device=device) + zero, torch.zeros_like(rgb[..., 0]) + zero

    # Chunks of tiles with similar list lengths (so padding wastes little) and a bounded number
    # of (pixel, entry) pairs.
    chunks: list[list[int]] = []
    chunk: list[int] = []
    for t in sorted(range(n_tx * n_ty), key=lambda t: counts[t]):
        if chunk and (len(chunk) + 1) * ts * ts * max(1, counts[t]) > _CHUNK_ELEMENTS:
            chunks.append(chunk)
            chunk = []
        chunk.append(t)
    chunks.append(chunk)

    consts = (settings.alpha_min, settings.alpha_max, settings.transmittance_min)
    results: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
    for chunk in chunks:
        tiles = torch.tensor(chunk, device=device)  # [B]
        k_max = max(1, max(counts[t] for t in chunk))
        slot = torch.arange(k_max, device=device)  # [K]
        pad = slot[None, :] >= (tile_offsets[tiles + 1] - tile_offsets[tiles])[:, None]  # [B, K]
        entry = (tile_offsets[tiles][:, None] + slot[None, :]).clamp(max=tile_gauss.numel() - 1)
        gauss = tile_gauss[entry]
        px = (tiles % n_tx * ts).to(dtype)[:, None] + local_x  # [B, P]
        py = (tiles // n_tx * ts).to(dtype)[:, None] + local_y
        args = (px, py, gauss, pad, means2d, conics, opacities, colors, depths, radii, background, *consts)
        if torch.is_grad_enabled():
            out = checkpoint(_composite_chunk, *args, use_reentrant=False)
        else:
            out = _composite_chunk(*args)
        for row, t in enumerate(chunk):
            results[t] = (out[0][row], out[1][row], out[2][row])

    def assemble(i: int, channels: int) -> torch.Tensor:
        tiles = torch.stack([results[t][i].reshape(ts, ts, channels) for t in range(n_tx * n_ty)])
        image = tiles.reshape(n_ty, n_tx, ts, ts, channels).permute(0, 2, 1, 3, 4)
        return image.reshape(n_ty * ts, n_tx * ts, channels)[:height, :width]

    return assemble(0, 3), assemble(1, 1)[..., 0], assemble(2, 1)[..., 0]


def render(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    camera: Camera,
    settings: RasterSettings,
) -> RenderOutput:
    """The whole pipeline in torch (backend="torch"); inputs are already checked."""
    means2d, conics, depths, radii = _project(means, quats, scales, camera, settings.eps2d)
    tile_offsets, tile_gauss = _bin_tiles(means2d, depths, radii, camera.width, camera.height, settings.tile_size)
    rgb, depth, alpha = _composite(
        means2d, conics, opacities, colors, depths, radii, tile_offsets, tile_gauss,
        camera.width, camera.height, settings,
    )
    return RenderOutput(rgb, depth, alpha, radii, radii > 0)
