"""Degenerate inputs, input validation and backend selection."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from cokoslam.errors import BackendUnavailable
from cokoslam.rasterizer import Camera, RasterSettings, available_backends, render

BACKENDS = ["cpu", "torch"]
NAMES = ("means", "quats", "scales", "opacities", "colors")


def _all_grads(scene, backend: str):  # noqa: ANN001, ANN202
    scene = scene.with_grad()
    out = render(*scene.gaussians, scene.camera, RasterSettings(background=(0.1, 0.2, 0.3)), backend=backend)
    loss = out.rgb.sum() + out.depth.sum() + out.alpha.sum()
    return out, torch.autograd.grad(loss, list(scene.gaussians))


@pytest.mark.parametrize("backend", BACKENDS)
def test_no_gaussians(camera_for, backend: str) -> None:  # noqa: ANN001
    camera = camera_for(37, 29, torch.float32)
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)]
    params = [t.requires_grad_() for t in empty]
    out = render(*params, camera, RasterSettings(background=(0.1, 0.2, 0.3)), backend=backend)
    assert out.rgb.shape == (29, 37, 3)
    assert torch.allclose(out.rgb, torch.tensor([0.1, 0.2, 0.3]).expand(29, 37, 3))
    assert (out.depth == 0).all() and (out.alpha == 0).all()
    assert out.radii.shape == (0,) and out.visible.shape == (0,)
    grads = torch.autograd.grad(out.rgb.sum() + out.depth.sum(), params)
    assert [tuple(g.shape) for g in grads] == [(0, 3), (0, 4), (0, 3), (0,), (0, 3)]


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_gaussian(make_scene, backend: str) -> None:  # noqa: ANN001
    scene = make_scene(1, 37, 29, seed=1, dtype=torch.float64)
    out, grads = _all_grads(scene, backend)
    assert out.visible.tolist() == [True]
    assert all(bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0 for g in grads)


@pytest.mark.parametrize("backend", BACKENDS)
def test_all_culled(make_scene, backend: str) -> None:  # noqa: ANN001
    scene = make_scene(50, 37, 29, seed=2, dtype=torch.float64, posed=False)  # identity viewmat
    means = scene.means.clone()
    means[:25, 2] = -means[:25, 2].abs()  # behind the camera
    means[25:, 2] = means[25:, 2].abs() + 0.5
    means[25:, 0] += 100.0  # in front, far off to the side
    out, grads = _all_grads(scene._replace(means=means), backend)
    assert not bool(out.visible.any())
    assert torch.allclose(out.rgb, torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64).expand_as(out.rgb))
    assert all(bool((g == 0).all()) for g in grads)


@pytest.mark.parametrize("backend", BACKENDS)
def test_unnormalised_quaternions(make_scene, backend: str) -> None:  # noqa: ANN001
    """Only the direction of q matters, so the gradient w.r.t. q is orthogonal to q."""
    scene = make_scene(200, 37, 29, seed=3, dtype=torch.float64)
    unit = scene._replace(quats=scene.quats / scene.quats.norm(dim=-1, keepdim=True))
    big = scene._replace(quats=unit.quats * 7.5)
    out_unit, _ = _all_grads(unit, backend)
    out_big, grads = _all_grads(big, backend)
    assert torch.allclose(out_unit.rgb, out_big.rgb, atol=1e-12)
    v_quats = grads[1]
    assert float((v_quats * big.quats).sum(-1).abs().max()) < 1e-9 * float(v_quats.abs().max() * 7.5)


@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_quaternion_is_identity_with_zero_gradient(make_scene, backend: str) -> None:  # noqa: ANN001
    scene = make_scene(20, 37, 29, seed=4, dtype=torch.float64)
    zero = scene.quats.clone()
    zero[:5] = 0
    identity = zero.clone()
    identity[:5, 0] = 1
    out_zero, grads = _all_grads(scene._replace(quats=zero), backend)
    out_identity, _ = _all_grads(scene._replace(quats=identity), backend)
    assert bool(out_zero.visible[:5].any())
    assert torch.equal(out_zero.rgb, out_identity.rgb)
    assert bool((grads[1][:5] == 0).all())
    assert bool(torch.isfinite(grads[1]).all())


@pytest.mark.parametrize("scale", [1e-6, 1e3])
def test_extreme_scales(make_scene, render_scene, scale: float) -> None:  # noqa: ANN001
    scene = make_scene(100, 37, 29, seed=5)
    scene = scene._replace(scales=torch.full_like(scene.scales, scale))
    cpu, cpu_grads = _all_grads(scene, "cpu")
    ref, ref_grads = _all_grads(scene, "torch")
    assert torch.equal(cpu.radii, ref.radii)
    assert float((cpu.rgb - ref.rgb).detach().abs().max()) < 1e-5
    if scale < 1:  # footprints are the low-pass filter alone
        assert int(cpu.radii.max()) == 2
    else:  # footprints far larger than the image
        assert int(cpu.radii.max()) > 1000 and float(cpu.alpha.detach().max()) > 0.5
    for g_cpu, g_ref in zip(cpu_grads, ref_grads):
        assert bool(torch.isfinite(g_cpu).all())
        assert float((g_cpu - g_ref).abs().max()) <= 1e-3 * float(g_ref.abs().max()) + 1e-6


def _valid_inputs() -> dict[str, torch.Tensor]:
    return {
        "means": torch.tensor([[0.0, 0.0, 2.0]]),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        "scales": torch.tensor([[0.1, 0.1, 0.1]]),
        "opacities": torch.tensor([0.5]),
        "colors": torch.tensor([[1.0, 0.0, 0.0]]),
    }


CAMERA = Camera(torch.eye(4), 20.0, 20.0, 7.0, 5.0, 15, 11)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
@pytest.mark.parametrize("backend", BACKENDS)
def test_non_finite_inputs_are_named(name: str, bad: float, backend: str) -> None:
    inputs = _valid_inputs()
    inputs[name] = inputs[name].clone()
    inputs[name].view(-1)[0] = bad
    with pytest.raises(ValueError, match=rf"^{name} contains non-finite values"):
        render(*inputs.values(), CAMERA, backend=backend)


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("means", torch.zeros(1, 2), r"means must have shape \[N, 3\]"),
        ("quats", torch.zeros(1, 3), r"quats must have shape \[1, 4\]"),
        ("scales", torch.zeros(2, 3), r"scales must have shape \[1, 3\]"),
        ("opacities", torch.zeros(1, 1), r"opacities must have shape \[1\]"),
        ("colors", torch.zeros(1, 3, dtype=torch.float64), "colors has dtype torch.float64"),
        ("means", torch.zeros(1, 3, dtype=torch.int64), "means must be float32 or float64"),
        ("scales", torch.tensor([[0.1, -0.1, 0.1]]), "scales must be >= 0"),
        ("opacities", torch.tensor([1.5]), r"opacities must lie in \[0, 1\]"),
        ("colors", [[1.0, 0.0, 0.0]], "colors must be a torch.Tensor"),
    ],
)
def test_bad_inputs_raise_clear_errors(name: str, value, message: str) -> None:  # noqa: ANN001
    inputs = _valid_inputs()
    inputs[name] = value
    with pytest.raises(ValueError, match=message):
        render(*inputs.values(), CAMERA, backend="cpu")


def test_bad_camera_and_settings_raise() -> None:
    with pytest.raises(ValueError, match=r"viewmat must have shape \[4, 4\]"):
        Camera(torch.eye(3), 1.0, 1.0, 0.0, 0.0, 4, 4)
    with pytest.raises(ValueError, match="viewmat contains non-finite"):
        Camera(torch.full((4, 4), float("nan")), 1.0, 1.0, 0.0, 0.0, 4, 4)
    with pytest.raises(ValueError, match="width must be a positive int"):
        Camera(torch.eye(4), 1.0, 1.0, 0.0, 0.0, 0, 4)
    with pytest.raises(ValueError, match="near < far"):
        Camera(torch.eye(4), 1.0, 1.0, 0.0, 0.0, 4, 4, near=1.0, far=0.5)
    with pytest.raises(ValueError, match="focal lengths must be positive"):
        Camera(torch.eye(4), -1.0, 1.0, 0.0, 0.0, 4, 4)
    with pytest.raises(ValueError, match="alpha_min < alpha_max"):
        RasterSettings(alpha_min=0.5, alpha_max=0.4)
    with pytest.raises(ValueError, match="background must be 3 finite numbers"):
        RasterSettings(background=(0.0, 1.0))
    with pytest.raises(ValueError, match="tile_size"):
        RasterSettings(tile_size=0)
    with pytest.raises(ValueError, match="settings must be a RasterSettings"):
        render(*_valid_inputs().values(), CAMERA, settings={"tile_size": 16})  # type: ignore[arg-type]


def test_backend_selection() -> None:
    backends = available_backends()
    assert backends[-1] == "torch" and "cpu" in backends
    with pytest.raises(ValueError, match="backend must be one of"):
        render(*_valid_inputs().values(), CAMERA, backend="cuda")
    auto = render(*_valid_inputs().values(), CAMERA, backend="auto")
    cpu = render(*_valid_inputs().values(), CAMERA, backend="cpu")
    assert torch.equal(auto.rgb, cpu.rgb)  # CPU tensors + native module built -> cpu


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error raised on machines without CUDA")
def test_gsplat_backend_unavailable_names_the_extra() -> None:
    with pytest.raises(BackendUnavailable, match=r"pip install coko-slam\[cuda\]"):
        render(*_valid_inputs().values(), CAMERA, backend="gsplat")


def test_import_does_not_load_gsplat() -> None:
    code = "import sys, cokoslam.rasterizer; print('gsplat' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"
