"""Backward pass: the hand-written cpu gradients against autograd through the torch reference."""

from __future__ import annotations

import pytest
import torch

from cokoslam.rasterizer import RasterSettings, render
from tests.rasterizer.conftest import simd_kernels

NAMES = ("means", "quats", "scales", "opacities", "colors")
SETTINGS = RasterSettings(background=(0.3, 0.6, 0.1))


def _grads(scene, backend: str, seed: int, settings: RasterSettings = SETTINGS, inputs=NAMES):  # noqa: ANN001, ANN202
    """Gradients of <random cotangents, (rgb, depth, alpha)> w.r.t. the named inputs."""
    scene = scene.with_grad()
    out = render(*scene.gaussians, scene.camera, settings, backend=backend)
    gen = torch.Generator().manual_seed(seed)
    # Drawn in float64 and cast, so that float32 and float64 runs get the same cotangents.
    outputs = (out.rgb, out.depth, out.alpha)
    cotangents = [torch.randn(t.shape, generator=gen, dtype=torch.float64).to(t.dtype) for t in outputs]
    tensors = [getattr(scene, name) for name in inputs]
    return torch.autograd.grad([out.rgb, out.depth, out.alpha], tensors, cotangents)


def _rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


@pytest.mark.parametrize(
    ("n", "width", "height", "seed"), [(1, 37, 29, 1), (7, 37, 29, 2), (300, 64, 48, 2), (600, 37, 29, 3)]
)
def test_cpu_gradients_match_torch_float64(make_scene, n, width, height, seed) -> None:  # noqa: ANN001
    scene = make_scene(n, width, height, seed, dtype=torch.float64)
    cpu = _grads(scene, "cpu", seed)
    ref = _grads(scene, "torch", seed)
    for name, g_cpu, g_ref in zip(NAMES, cpu, ref):
        assert g_cpu.shape == getattr(scene, name).shape
        assert float(g_ref.abs().max()) > 0, f"{name}: the scene gives no gradient to compare"
        assert _rel_err(g_cpu, g_ref) < 1e-4, name


def test_deep_tile_gradients_match_torch(make_scene) -> None:  # noqa: ANN001
    """Tile lists of ~800 entries, walked in several batches by the native backward."""
    scene = make_scene(6000, 40, 30, seed=11, dtype=torch.float64)
    scene = scene._replace(opacities=scene.opacities * 0.3, scales=scene.scales * 0.5)
    for name, g_cpu, g_ref in zip(NAMES, _grads(scene, "cpu", 11), _grads(scene, "torch", 11)):
        assert _rel_err(g_cpu, g_ref) < 1e-4, name


def test_cpu_float32_gradients_are_close_to_float64(make_scene) -> None:  # noqa: ANN001
    scene64 = make_scene(300, 64, 48, seed=4, dtype=torch.float64)
    scene32 = scene64._replace(**{name: getattr(scene64, name).float() for name in NAMES})
    g32 = _grads(scene32, "cpu", 4)
    g64 = _grads(scene64, "cpu", 4)
    for name, a, b in zip(NAMES, g32, g64):
        assert a.dtype == torch.float32
        assert _rel_err(a.double(), b) < 1e-3, name


def test_portable_kernels_gradients(make_scene, portable_kernels) -> None:  # noqa: ANN001
    """The portable build (rows of 4 pixels) against autograd, both in float32."""
    scene = make_scene(300, 64, 48, seed=5)
    portable = _grads(scene, "cpu", 5)
    ref = _grads(scene, "torch", 5)
    for name, a, b in zip(NAMES, portable, ref):
        assert _rel_err(a, b) < 2e-4, name


def test_vector_kernels_gradients(make_scene, vector_kernels) -> None:  # noqa: ANN001
    """The AVX2 and AVX-512 builds against autograd, both in float32."""
    scene = make_scene(300, 37, 29, seed=5)
    for name, a, b in zip(NAMES, _grads(scene, "cpu", 5), _grads(scene, "torch", 5)):
        assert _rel_err(a, b) < 2e-4, name


def test_avx512_gradients_are_the_avx2_gradients_up_to_summation_order(make_scene) -> None:  # noqa: ANN001
    """Each pixel's terms are the same; only the order of the per-lane sums differs (4x4 chunks, not 4x2)."""
    scene = make_scene(3000, 90, 70, seed=3)
    with simd_kernels("avx512"):
        wide = _grads(scene, "cpu", 3)
    with simd_kernels("avx2"):
        narrow = _grads(scene, "cpu", 3)
    errors = {name: _rel_err(a, b) for name, a, b in zip(NAMES, wide, narrow)}
    assert all(float(b.abs().max()) > 0 for b in narrow)
    # Measured (seeds 3-8): opacities and colours up to 2.3e-7; the geometry's sums cancel more,
    # up to 1.1e-4 (quats, seed 3).
    assert errors["opacities"] < 5e-7 and errors["colors"] < 5e-7, errors
    assert max(errors["means"], errors["quats"], errors["scales"]) < 2.5e-4, errors


def test_only_needed_gradients_are_computed(make_scene) -> None:  # noqa: ANN001
    """Tracking asks for means/quats only; colour-only mapping skips the geometric backward."""
    scene = make_scene(300, 64, 48, seed=6, dtype=torch.float64)
    full = dict(zip(NAMES, _grads(scene, "cpu", 6)))
    for subset in (("means", "quats"), ("colors",), ("opacities", "colors")):
        partial = _grads(scene, "cpu", 6, inputs=subset)
        for name, g in zip(subset, partial):
            assert torch.equal(g, full[name]), (subset, name)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_backward_is_bitwise_deterministic(make_scene, threads) -> None:  # noqa: ANN001
    """No floating-point atomics: the same bits run to run and for any thread count."""
    scene = make_scene(30_000, 160, 120, seed=7)  # big enough that every kernel uses all threads
    settings = RasterSettings(num_threads=threads)
    first = _grads(scene, "cpu", 7, settings)
    again = _grads(scene, "cpu", 7, settings)
    single = _grads(scene, "cpu", 7, RasterSettings(num_threads=1))
    for name, a, b, c in zip(NAMES, first, again, single):
        assert torch.equal(a, b) and torch.equal(a, c), name


@pytest.mark.gradcheck
def test_gradcheck_cpu(make_scene) -> None:  # noqa: ANN001
    scene = make_scene(6, 12, 9, seed=8, dtype=torch.float64)
    # Moderate opacities keep every pixel away from the early stop, a discontinuity.
    scene = scene._replace(opacities=torch.linspace(0.2, 0.7, 6, dtype=torch.float64))

    def fn(*gaussians: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = render(*gaussians, scene.camera, SETTINGS, backend="cpu")
        return out.rgb, out.depth, out.alpha

    assert render(*scene.gaussians, scene.camera, backend="cpu").visible.sum() >= 3
    inputs = tuple(t.detach().clone().requires_grad_() for t in scene.gaussians)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.gradcheck
def test_gradcheck_torch_reference(make_scene) -> None:  # noqa: ANN001
    scene = make_scene(4, 9, 7, seed=9, dtype=torch.float64)
    scene = scene._replace(opacities=torch.linspace(0.2, 0.6, 4, dtype=torch.float64))

    def fn(*gaussians: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = render(*gaussians, scene.camera, SETTINGS, backend="torch")
        return out.rgb, out.depth, out.alpha

    inputs = tuple(t.detach().clone().requires_grad_() for t in scene.gaussians)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
