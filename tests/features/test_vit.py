"""DinoViT on random weights: shapes, position-embedding interpolation, and a from-scratch forward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cokoslam.features.vit import DinoViT, ViTConfig

TINY = ViTConfig(dim=32, depth=2, heads=2, mlp_ratio=4, patch=14, native_grid=4)


def random_vit(cfg: ViTConfig = TINY, seed: int = 0) -> DinoViT:
    torch.manual_seed(seed)
    model = DinoViT(cfg).double().eval()
    with torch.no_grad():
        for p in model.parameters():  # non-trivial LayerScale, norms and embeddings, not the init defaults
            p.copy_(0.3 * torch.randn_like(p))
    return model


def keys_cubic_matrix(n_in: int, n_out: int, a: float = -0.75) -> np.ndarray:  # [n_out, n_in]
    """1-D bicubic resampling (Keys, half-pixel centres, clamped borders), written independently of torch."""

    def w(x: float) -> float:
        x = abs(x)
        if x <= 1:
            return (a + 2) * x**3 - (a + 3) * x**2 + 1
        if x < 2:
            return a * x**3 - 5 * a * x**2 + 8 * a * x - 4 * a
        return 0.0

    m = np.zeros((n_out, n_in))
    for o in range(n_out):
        src = (o + 0.5) * n_in / n_out - 0.5
        i0 = math.floor(src)
        t = src - i0
        for tap, weight in zip(range(i0 - 1, i0 + 3), (w(t + 1), w(t), w(1 - t), w(2 - t))):
            m[o, min(max(tap, 0), n_in - 1)] += weight
    return m


def reference_forward(model: DinoViT, images: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """The ViT computed op by op from the parameters (explicit softmax attention, hand-written norms)."""
    cfg = model.cfg
    p = {k: v.detach() for k, v in model.state_dict().items()}
    b, _, h, w = images.shape
    gh, gw = h // cfg.patch, w // cfg.patch
    # Patchify row-major: [B, gh*gw, 3*14*14], channel-major inside a patch like the conv weight.
    patches = images.reshape(b, 3, gh, cfg.patch, gw, cfg.patch).permute(0, 2, 4, 1, 3, 5).reshape(b, gh * gw, -1)
    tokens = patches @ p["patch_embed.weight"].reshape(cfg.dim, -1).T + p["patch_embed.bias"]
    x = torch.cat([p["cls_token"].expand(b, 1, cfg.dim), tokens], dim=1) + pos

    def layer_norm(t, name):
        mu = t.mean(-1, keepdim=True)
        var = ((t - mu) ** 2).mean(-1, keepdim=True)
        return (t - mu) / torch.sqrt(var + cfg.eps) * p[f"{name}.weight"] + p[f"{name}.bias"]

    def linear(t, name):
        return t @ p[f"{name}.weight"].T + p[f"{name}.bias"]

    dh = cfg.dim // cfg.heads
    for i in range(cfg.depth):
        y = layer_norm(x, f"blocks.{i}.norm1")
        q, k, v = (linear(y, f"blocks.{i}.attn.{n}").reshape(b, -1, cfg.heads, dh).transpose(1, 2) for n in "qkv")
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dh), dim=-1)
        y = linear((att @ v).transpose(1, 2).reshape(b, -1, cfg.dim), f"blocks.{i}.attn.proj")
        x = x + p[f"blocks.{i}.ls1"] * y
        y = linear(layer_norm(x, f"blocks.{i}.norm2"), f"blocks.{i}.mlp.fc1")
        y = 0.5 * y * (1 + torch.erf(y / math.sqrt(2)))
        x = x + p[f"blocks.{i}.ls2"] * linear(y, f"blocks.{i}.mlp.fc2")
    return layer_norm(x, "norm")


def test_native_grid_interpolation_is_identity():
    model = random_vit()
    assert torch.allclose(model.interpolate_pos_embed(4, 4), model.pos_embed, atol=1e-12)


def test_interpolated_pos_embed_matches_independent_bicubic():
    model = random_vit()
    g, d = TINY.native_grid, TINY.dim
    grid = model.pos_embed[0, 1:].detach().reshape(g, g, d).numpy()  # [G, G, D]
    for gh, gw in [(3, 5), (6, 2), (9, 7)]:
        mh, mw = keys_cubic_matrix(g, gh), keys_cubic_matrix(g, gw)
        expected = np.einsum("ai,ijd,bj->abd", mh, grid, mw).reshape(gh * gw, d)  # row-major patches
        got = model.interpolate_pos_embed(gh, gw).detach()
        assert got.shape == (1, 1 + gh * gw, d)
        assert torch.equal(got[0, 0], model.pos_embed[0, 0].detach())  # the CLS position is not resampled
        np.testing.assert_allclose(got[0, 1:].numpy(), expected, atol=1e-10)


@pytest.mark.parametrize("hw", [(56, 56), (42, 70), (84, 28)])
def test_forward_matches_reference(hw):
    model = random_vit()
    torch.manual_seed(1)
    images = torch.randn(2, 3, *hw, dtype=torch.float64)
    gh, gw = hw[0] // 14, hw[1] // 14
    with torch.no_grad():
        out = model(images)
        pos = model.interpolate_pos_embed(gh, gw)
    assert out.shape == (2, 1 + gh * gw, TINY.dim)
    expected = reference_forward(model, images, pos)
    torch.testing.assert_close(out, expected, atol=1e-10, rtol=1e-10)


def test_batch_items_are_independent():
    model = random_vit()
    images = torch.randn(3, 3, 42, 56, dtype=torch.float64)
    with torch.no_grad():
        together = model(images)
        alone = torch.cat([model(images[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(together, alone, atol=1e-12, rtol=1e-12)


def test_vits14_shapes():
    model = DinoViT().eval()  # default: DINOv2 ViT-S/14
    assert model.pos_embed.shape == (1, 1 + 37 * 37, 384)
    assert len(model.blocks) == 12 and model.blocks[0].attn.heads == 6
    assert model.blocks[0].mlp.fc1.out_features == 1536
    with torch.no_grad():
        out = model(torch.randn(1, 3, 168, 224))
    assert out.shape == (1, 1 + 12 * 16, 384)


def test_rejects_sizes_that_are_not_patch_multiples():
    model = random_vit()
    with pytest.raises(ValueError, match="multiple of the patch size"):
        model(torch.zeros(1, 3, 50, 56, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        model(torch.zeros(3, 56, 56, dtype=torch.float64))
