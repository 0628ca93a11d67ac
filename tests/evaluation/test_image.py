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


def test_depth_l1_masks_invalid():
    gt = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    pred = torch.tensor([[1.1, 5.0], [1.9, 5.0]])
    assert math.isclose(depth_l1_cm(pred, gt), 10.0, rel_tol=1e-5)
    assert math.isnan(depth_l1_cm(pred, torch.zeros(2, 2)))
