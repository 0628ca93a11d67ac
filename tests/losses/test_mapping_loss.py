"""cokoslam.losses.mapping_loss: the native value-and-gradient kernel against the torch reference."""

from __future__ import annotations

import pytest
import torch

from cokoslam.losses import mapping_loss, mapping_loss_torch

# (height, width): odd sizes, a single row/column, and images smaller than the 11x11 SSIM window.
SIZES = [(23, 37), (5, 7), (1, 9), (12, 1), (40, 64)]
TOL = {torch.float32: 1e-5, torch.float64: 1e-10}
WEIGHTS = (0.2, 0.9, 0.7)  # rho, lambda_c, lambda_d


def make_views(h: int, w: int, dtype: torch.dtype, seed: int = 0, invalid: float = 0.25):
    gen = torch.Generator().manual_seed(seed)
    rgb = torch.rand(h, w, 3, generator=gen, dtype=torch.float64)
    depth = 0.5 + 3 * torch.rand(h, w, generator=gen, dtype=torch.float64)
    rgb_gt = torch.rand(h, w, 3, generator=gen, dtype=torch.float64)
    depth_gt = 0.5 + 3 * torch.rand(h, w, generator=gen, dtype=torch.float64)
    depth_gt[torch.rand(h, w, generator=gen) < invalid] = 0.0
    return tuple(t.to(dtype) for t in (rgb, depth, rgb_gt, depth_gt))


def value_and_grads(backend: str, rgb, depth, rgb_gt, depth_gt, weights=WEIGHTS, num_threads: int = 0):
    rgb = rgb.detach().clone().requires_grad_()
    depth = depth.detach().clone().requires_grad_()
    loss = mapping_loss(rgb, depth, rgb_gt, depth_gt, *weights, backend=backend, num_threads=num_threads)
    loss.backward()
    return loss.detach(), rgb.grad, depth.grad


def assert_matches_reference(views, dtype: torch.dtype, weights=WEIGHTS) -> None:
    tol = TOL[dtype]
    ref = value_and_grads("torch", *views, weights=weights)
    nat = value_and_grads("native", *views, weights=weights)
    assert nat[0].dtype == dtype and nat[0].shape == ()
    torch.testing.assert_close(nat[0], ref[0], rtol=tol, atol=0.0)
    for got, want in zip(nat[1:], ref[1:]):
        assert got.dtype == dtype and got.shape == want.shape
        # Gradients of L1 and SSIM partly cancel in some pixels: compare relative to the largest.
        torch.testing.assert_close(got, want, rtol=tol, atol=tol * float(want.abs().max()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[1]}x{s[0]}")
def test_native_matches_torch_reference(size, dtype) -> None:  # noqa: ANN001
    assert_matches_reference(make_views(*size, dtype, seed=size[0] * 100 + size[1]), dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("weights", [(0.0, 1.0, 1.0), (1.0, 0.5, 2.0), (0.4, 0.0, 1.0)], ids=str)
def test_native_matches_torch_reference_weights(weights, dtype) -> None:  # noqa: ANN001
    assert_matches_reference(make_views(17, 29, dtype, seed=3), dtype, weights)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("invalid", [0.0, 0.9, 1.0], ids=lambda f: f"invalid{f}")
def test_masks(invalid, dtype) -> None:  # noqa: ANN001
    """All depth valid, mostly invalid, none valid (n clamps to 1: only the SSIM term remains)."""
    assert_matches_reference(make_views(19, 26, dtype, seed=5, invalid=invalid), dtype)


def test_sign_is_zero_at_zero() -> None:
    """|x| at x = 0 has gradient 0, as torch's abs: identical images give zero L1 gradients."""
    rgb, depth, _, _ = make_views(16, 16, torch.float64, seed=7, invalid=0.0)
    nat = value_and_grads("native", rgb, depth, rgb.clone(), depth.clone(), weights=(0.0, 1.0, 1.0))
    ref = value_and_grads("torch", rgb, depth, rgb.clone(), depth.clone(), weights=(0.0, 1.0, 1.0))
    assert float(nat[0]) == 0.0
    assert torch.equal(nat[1], ref[1]) and torch.equal(nat[2], ref[2])
    assert not nat[1].any() and not nat[2].any()


@pytest.mark.gradcheck
def test_gradcheck_native() -> None:
    rgb, depth, rgb_gt, depth_gt = make_views(9, 13, torch.float64, seed=11)
    rgb, depth = rgb.requires_grad_(), depth.requires_grad_()

    def fn(a: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return mapping_loss(a, d, rgb_gt, depth_gt, *WEIGHTS, backend="native")

    assert torch.autograd.gradcheck(fn, (rgb, depth), eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_thread_count_does_not_change_the_result(dtype) -> None:  # noqa: ANN001
    views = make_views(120, 160, dtype, seed=13)
    one = value_and_grads("native", *views, num_threads=1)
    two = value_and_grads("native", *views, num_threads=2)
    for a, b in zip(one, two):
        assert torch.equal(a, b)


def test_backward_scales_by_grad_output() -> None:
    """Two views and a weight, as the mapper combines them: gradients add up and scale."""
    va = make_views(10, 12, torch.float64, seed=1)
    vb = make_views(10, 12, torch.float64, seed=2)
    grads = {}
    for backend in ("torch", "native"):
        rgb = va[0].clone().requires_grad_()
        loss = 2.5 * (mapping_loss(rgb, va[1], *va[2:], *WEIGHTS, backend=backend)
                      + mapping_loss(rgb, vb[1], *vb[2:], *WEIGHTS, backend=backend)) / 2  # fmt: skip
        loss.backward()
        grads[backend] = rgb.grad
    torch.testing.assert_close(grads["native"], grads["torch"], rtol=1e-10, atol=1e-14)


def test_auto_backend_choice() -> None:
    rgb, depth, rgb_gt, depth_gt = make_views(8, 10, torch.float32, seed=4)
    rgb.requires_grad_()
    auto = mapping_loss(rgb, depth, rgb_gt, depth_gt, *WEIGHTS)
    assert type(auto.grad_fn).__name__.startswith("_NativeMappingLoss")
    # Targets that require grad: only the torch reference differentiates them.
    gt = rgb_gt.clone().requires_grad_()
    auto = mapping_loss(rgb, depth, gt, depth_gt, *WEIGHTS)
    assert not type(auto.grad_fn).__name__.startswith("_NativeMappingLoss")
    auto.backward()
    assert gt.grad is not None
    with pytest.raises(ValueError, match="targets"):
        mapping_loss(rgb, depth, gt, depth_gt, *WEIGHTS, backend="native")
    # Mixed dtypes go to torch under "auto" and are refused by "native".
    assert not type(mapping_loss(rgb, depth.double(), rgb_gt, depth_gt, *WEIGHTS).grad_fn).__name__.startswith(
        "_NativeMappingLoss"
    )
    with pytest.raises(ValueError, match="dtype"):
        mapping_loss(rgb, depth.double(), rgb_gt, depth_gt, *WEIGHTS, backend="native")


def test_no_grad_and_argument_checks() -> None:
    views = make_views(14, 11, torch.float64, seed=9)
    with torch.no_grad():
        value = mapping_loss(*views, *WEIGHTS, backend="native")
    torch.testing.assert_close(value, mapping_loss_torch(*views, *WEIGHTS), rtol=1e-12, atol=0.0)
    rgb, depth, rgb_gt, depth_gt = views
    with pytest.raises(ValueError, match="backend"):
        mapping_loss(*views, *WEIGHTS, backend="gsplat")
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        mapping_loss(rgb[..., :2], depth, rgb_gt[..., :2], depth_gt, *WEIGHTS)
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        mapping_loss(rgb, depth[:-1], rgb_gt, depth_gt, *WEIGHTS)
    # Non-contiguous inputs are fine (copied to contiguous for the kernel).
    nat = mapping_loss(rgb.transpose(0, 1), depth.t(), rgb_gt.transpose(0, 1), depth_gt.t(), *WEIGHTS, backend="native")
    ref = mapping_loss_torch(rgb.transpose(0, 1), depth.t(), rgb_gt.transpose(0, 1), depth_gt.t(), *WEIGHTS)
    torch.testing.assert_close(nat, ref, rtol=1e-12, atol=0.0)
