"""GaussianModel: activations, and add/remove that keep the Adam moments aligned with their rows."""

import pytest
import torch

from cokoslam.gaussians.model import GaussianModel, LearningRates, rgb_to_sh, sh_to_rgb

LR = LearningRates(means=0.01, quats=0.01, log_scales=0.01, opacity_logits=0.01, f_dc=0.01)


def make(n: int, seed: int = 0) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    model = GaussianModel()
    model.add(torch.rand(n, 3, generator=g), torch.rand(n, 3, generator=g), torch.full((n, 3), 0.02), opacity=0.5)
    return model


def test_activations_round_trip():
    model = make(5)
    assert len(model) == 5
    assert torch.allclose(model.opacities, torch.full((5,), 0.5))
    assert torch.allclose(model.scales, torch.full((5, 3), 0.02))
    assert torch.equal(model.quats, torch.tensor([[1.0, 0, 0, 0]]).repeat(5, 1))
    rgb = torch.rand(4, 3)
    assert torch.allclose(sh_to_rgb(rgb_to_sh(rgb)), rgb, atol=1e-6)


def step(model: GaussianModel) -> None:
    model.optimizer.zero_grad()
    loss = sum((p**2).sum() for p in model.params.values())
    loss.backward()
    model.optimizer.step()


def test_remove_slices_adam_moments_with_rows():
    model = make(6)
    opt = model.make_optimizer(LR)
    step(model)
    before = {n: opt.state[p]["exp_avg"].clone() for n, p in model.params.items()}
    keep = torch.tensor([True, False, True, True, False, True])
    model.remove(keep)
    assert len(model) == 4
    for n, p in model.params.items():
        st = opt.state[p]
        assert torch.equal(st["exp_avg"], before[n][keep]), n
        assert any(q is p for g in opt.param_groups for q in g["params"])
    step(model)  # the optimiser still works on the new tensors


def test_add_appends_zero_moments_and_keeps_old_ones():
    model = make(3)
    opt = model.make_optimizer(LR)
    step(model)
    old = opt.state[model.params["means"]]["exp_avg"].clone()
    model.add(torch.rand(2, 3), torch.rand(2, 3), torch.full((2, 3), 0.05), opacity=0.3)
    st = opt.state[model.params["means"]]
    assert len(model) == 5
    assert torch.equal(st["exp_avg"][:3], old) and torch.equal(st["exp_avg"][3:], torch.zeros(2, 3))
    assert torch.allclose(model.opacities[3:], torch.full((2,), 0.3))
    step(model)


def test_remove_rejects_bad_masks_and_from_raw_validates():
    model = make(3)
    with pytest.raises(ValueError):
        model.remove(torch.tensor([1, 0, 1]))
    raw = model.raw()
    again = GaussianModel.from_raw(raw)
    assert all(torch.equal(again.params[n], raw[n]) for n in raw)
    raw["quats"] = raw["quats"][:, :3]
    with pytest.raises(ValueError, match="quats"):
        GaussianModel.from_raw(raw)
