"""gsplat backend against the cpu backend (needs an NVIDIA GPU and `pip install coko-slam[cuda]`).

The two are not bit-identical: gsplat binds Gaussians to whole 16x16 tiles where we cut each
footprint at its 3-sigma pixel square, computes radii its own way, and runs float32 CUDA math.
Those differences only touch pixels where a Gaussian's alpha is below ~0.011, so images agree
to a few 1e-3 at worst and far better on average; gradients agree in direction.
"""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest
import torch

from cokoslam.rasterizer import RasterSettings, render
from cokoslam.rasterizer.benchmark import make_room_scene

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU"),
    pytest.mark.skipif(importlib.util.find_spec("gsplat") is None, reason="needs gsplat: pip install coko-slam[cuda]"),
]

SETTINGS = RasterSettings(background=(0.2, 0.4, 0.6))


def _scene(device: str):  # noqa: ANN202
    *gaussians, camera = make_room_scene(20_000, 160, 120)
    cam = dataclasses.replace(camera, viewmat=camera.viewmat.to(device))
    return [t.to(device) for t in gaussians], cam


def test_forward_parity() -> None:
    g_cpu, cam_cpu = _scene("cpu")
    g_gpu, cam_gpu = _scene("cuda")
    with torch.no_grad():
        cpu = render(*g_cpu, cam_cpu, SETTINGS, backend="cpu")
        gpu = render(*g_gpu, cam_gpu, SETTINGS, backend="gsplat")
    assert float(cpu.alpha.mean()) > 0.5
    for name, max_tol, mean_tol in (("rgb", 0.02, 1e-3), ("alpha", 0.02, 1e-3), ("depth", 0.1, 5e-3)):
        diff = (getattr(cpu, name) - getattr(gpu, name).cpu()).abs()
        assert float(diff.max()) < max_tol, name
        assert float(diff.mean()) < mean_tol, name
    same_visibility = (cpu.visible == gpu.visible.cpu()).float().mean()
    assert float(same_visibility) > 0.99
    both = cpu.visible & gpu.visible.cpu()
    assert float((cpu.radii[both] - gpu.radii.cpu()[both]).abs().float().mean()) < 1.0


def test_gradient_parity() -> None:
    grads = {}
    for device, backend in (("cpu", "cpu"), ("cuda", "gsplat")):
        gaussians, cam = _scene(device)
        params = [t.detach().requires_grad_() for t in gaussians]
        out = render(*params, cam, SETTINGS, backend=backend)
        gen = torch.Generator().manual_seed(0)
        cot = [torch.randn(t.shape, generator=gen).to(device) for t in (out.rgb, out.depth, out.alpha)]
        grads[backend] = [g.cpu() for g in torch.autograd.grad([out.rgb, out.depth, out.alpha], params, cot)]
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), grads["cpu"], grads["gsplat"]):
        cosine = torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0)
        assert float(cosine) > 0.95, name
