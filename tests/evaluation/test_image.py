import math

import torch

from cokoslam.evaluation.image import depth_l1_cm, psnr, ssim


def test_psnr_known_value():
    a = torch.zeros(8, 8, 3)
    b = torch.full((8, 8, 3), 0.1)
    assert math.isclose(psnr(a, b), 20.0, rel_tol=1e-6)
    assert psnr(b, b) == float("inf")


def test_ssim_identity_and_degradation_and_gradient():
    torch.manual_seed(0)
    img = torch.rand(32, 40, 3)
    assert abs(ssim(img, img).item() - 1.0) < 1e-5
    noisy = (img + 0.2 * torch.randn_like(img)).clamp(0, 1)
    assert ssim(noisy, img).item() < 0.9
    x = noisy.clone().requires_grad_(True)
    (1 - ssim(x, img)).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_separable_ssim_equals_the_2d_window_definition_with_gradients():
    from cokoslam.evaluation.image import _ssim_terms, _ssim_terms_reference

    gen = torch.Generator().manual_seed(1)
    for shape, window, sigma, dtype in [((1, 3, 37, 53), 11, 1.5, torch.float64), ((2, 1, 12, 9), 7, 1.0, torch.float64),
                                        ((1, 3, 120, 160), 11, 1.5, torch.float32)]:
        x = torch.rand(shape, generator=gen, dtype=dtype).requires_grad_(True)
        y = torch.rand(shape, generator=gen, dtype=dtype)
        fast, fast_cs = _ssim_terms(x, y, window, sigma)
        ref, ref_cs = _ssim_terms_reference(x, y, window, sigma)
        tol = 1e-10 if dtype == torch.float64 else 2e-5
        torch.testing.assert_close(fast, ref, atol=tol, rtol=0)
        torch.testing.assert_close(fast_cs, ref_cs, atol=tol, rtol=0)
        (g_fast,) = torch.autograd.grad(fast.mean(), x)
        (g_ref,) = torch.autograd.grad(ref.mean(), x)
        torch.testing.assert_close(g_fast, g_ref, atol=tol * 1e-2 if dtype == torch.float64 else 1e-7, rtol=1e-3)


def test_depth_l1_masks_invalid():
    gt = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    pred = torch.tensor([[1.1, 5.0], [1.9, 5.0]])
    assert math.isclose(depth_l1_cm(pred, gt), 10.0, rel_tol=1e-5)
    assert math.isnan(depth_l1_cm(pred, torch.zeros(2, 2)))


# ----- MS-SSIM ----------------------------------------------------------------------------------
def test_ms_ssim_scales_fit_the_image():
    from cokoslam.evaluation.image import ms_ssim_scales

    assert ms_ssim_scales(161, 200) == 5 and ms_ssim_scales(160, 200) == 4  # 5 scales need > 160 px
    assert ms_ssim_scales(120, 160) == 4 and ms_ssim_scales(72, 96) == 3 and ms_ssim_scales(16, 16) == 1


def test_ms_ssim_at_one_scale_is_ssim_and_identity_is_one():
    from cokoslam.evaluation.image import ms_ssim

    torch.manual_seed(0)
    img = torch.rand(72, 96, 3)
    noisy = (img + 0.1 * torch.randn_like(img)).clamp(0, 1)
    assert math.isclose(ms_ssim(noisy, img, scales=1).item(), ssim(noisy, img).item(), rel_tol=1e-6)
    for scales in (None, 1, 3):
        assert abs(ms_ssim(img, img, scales=scales).item() - 1.0) < 1e-5


def test_ms_ssim_decreases_with_noise():
    from cokoslam.evaluation.image import ms_ssim

    torch.manual_seed(1)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 124, 164), 5, stride=1)[0].permute(1, 2, 0)  # smooth, 120x160
    noise = torch.randn_like(base)
    values = [ms_ssim((base + s * noise).clamp(0, 1), base).item() for s in (0.0, 0.02, 0.05, 0.1, 0.2, 0.4)]
    assert all(a > b for a, b in zip(values, values[1:])), values
    assert 0.0 <= values[-1] < 0.5


def test_ms_ssim_weights_a_blur_less_than_ssim():
    """Multi-scale: a slight blur leaves the coarse scales intact, so MS-SSIM punishes it less than
    single-scale SSIM does (the reason the papers report it)."""
    from cokoslam.evaluation.image import ms_ssim

    torch.manual_seed(2)
    img = torch.rand(120, 160, 3)
    blurred = torch.nn.functional.avg_pool2d(img.permute(2, 0, 1)[None], 3, stride=1, padding=1, count_include_pad=False)[0].permute(1, 2, 0)
    assert ms_ssim(blurred, img).item() > ssim(blurred, img).item()


def test_ms_ssim_rejects_bad_input():
    import pytest

    from cokoslam.evaluation.image import ms_ssim

    with pytest.raises(ValueError):
        ms_ssim(torch.rand(8, 8, 3), torch.rand(8, 9, 3))
    with pytest.raises(ValueError):
        ms_ssim(torch.rand(8, 8, 3), torch.rand(8, 8, 3), scales=6)
    with pytest.raises(ValueError):
        ms_ssim(torch.rand(8, 8, 3), torch.rand(8, 8, 3), scales=5)  # 8 px cannot be halved 4 times
