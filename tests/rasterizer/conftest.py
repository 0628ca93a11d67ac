"""Shared scene builders for the rasterizer tests (seeded, small, fast)."""

from __future__ import annotations

import contextlib

import math
from typing import NamedTuple

import pytest
import torch

from cokoslam.rasterizer import Camera, RasterSettings, render
from cokoslam.rasterizer._backend import native_module


class Scene(NamedTuple):
    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4]
    scales: torch.Tensor  # [N, 3]
    opacities: torch.Tensor  # [N]
    colors: torch.Tensor  # [N, 3]
    camera: Camera

    @property
    def gaussians(self) -> tuple[torch.Tensor, ...]:
        return (self.means, self.quats, self.scales, self.opacities, self.colors)

    def with_grad(self) -> "Scene":
        return self._replace(**{f: getattr(self, f).detach().clone().requires_grad_() for f in self._fields[:5]})


def rotation(axis: tuple[float, float, float], angle: float) -> torch.Tensor:
    """[3, 3] rotation about `axis` (Rodrigues), float64."""
    k = torch.tensor(axis, dtype=torch.float64)
    k = k / k.norm()
    K = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def make_camera(width: int, height: int, dtype: torch.dtype, posed: bool = True, **kw: float) -> Camera:
    """A pinhole camera with focal length ~0.9 width; `posed` gives a non-trivial world-to-camera viewmat."""
    viewmat = torch.eye(4, dtype=torch.float64)
    if posed:
        viewmat[:3, :3] = rotation((0.3, -1.0, 0.2), 0.4)
        viewmat[:3, 3] = torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64)
    f = 0.9 * width
    return Camera(
        viewmat.to(dtype), fx=f, fy=f * 1.05, cx=(width - 1) / 2 + 0.3, cy=(height - 1) / 2 - 0.2,
        width=width, height=height, **kw,
    )  # fmt: skip


def _make_scene(
    n: int, width: int, height: int, seed: int = 0, dtype: torch.dtype = torch.float32, posed: bool = True
) -> Scene:
    """Random Gaussians in front of the camera: some behind it, some off-screen, some overlapping.

    Centres are placed in the camera frame (depth 0.5-6 m, spread 1.5x the field of view, 10 %
    behind the camera) and mapped to the world with the inverse viewmat.
    """
    gen = torch.Generator().manual_seed(seed)
    camera = make_camera(width, height, dtype, posed)
    z = 0.5 + 5.5 * torch.rand(n, generator=gen, dtype=torch.float64)
    z = torch.where(torch.rand(n, generator=gen, dtype=torch.float64) < 0.1, -z, z)
    x = (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5) * 1.5 * width / camera.fx * z.abs()
    y = (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5) * 1.5 * height / camera.fy * z.abs()
    p_cam = torch.stack([x, y, z], -1)
    V = camera.viewmat.to(torch.float64)
    means = (p_cam - V[:3, 3]) @ V[:3, :3]  # R^T (p - t)
    quats = torch.randn(n, 4, generator=gen, dtype=torch.float64) * 1.7
    scales = torch.exp(torch.empty(n, 3, dtype=torch.float64).uniform_(math.log(0.005), math.log(0.3), generator=gen))
    opacities = 0.05 + 0.9 * torch.rand(n, generator=gen, dtype=torch.float64)
    colors = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    return Scene(*(t.to(dtype) for t in (means, quats, scales, opacities, colors)), camera)


def _render_scene(scene: Scene, backend: str, settings: RasterSettings | None = None):  # noqa: ANN202
    return render(*scene.gaussians, scene.camera, settings, backend=backend)


@pytest.fixture(scope="session")
def make_scene():  # noqa: ANN201
    """make_scene(n, width, height, seed=0, dtype=float32, posed=True) -> Scene."""
    return _make_scene


@pytest.fixture(scope="session")
def render_scene():  # noqa: ANN201
    """render_scene(scene, backend, settings=None) -> RenderOutput."""
    return _render_scene


@pytest.fixture(scope="session")
def camera_for():  # noqa: ANN201
    """camera_for(width, height, dtype, posed=True, **kw) -> Camera."""
    return make_camera


@pytest.fixture(scope="session")
def native():  # noqa: ANN201
    """The native module (the cpu backend is part of every build)."""
    return native_module()


@contextlib.contextmanager
def simd_kernels(level: str):  # noqa: ANN201
    """Runs the block with the compositing kernels capped at `level` (skips the test where the CPU
    lacks it), then restores the default: the best the CPU has."""
    native = native_module()
    native._set_simd_level(level)
    try:
        if native._simd_variant() != level:
            pytest.skip(f"this CPU has no {level} kernels")
        yield native
    finally:
        native._set_simd_level("avx512")


@pytest.fixture(params=["avx2", "avx512"])
def vector_kernels(request):  # noqa: ANN001, ANN201
    """Runs a test with the AVX2 or the AVX-512 compositing kernels, whichever the CPU has."""
    with simd_kernels(request.param):
        yield request.param


@pytest.fixture
def portable_kernels():  # noqa: ANN201
    """Runs a test with the portable (SSE2) compositing kernels, then restores the default."""
    with simd_kernels("generic") as native:
        yield native
