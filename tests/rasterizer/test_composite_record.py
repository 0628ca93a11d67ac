"""The forward's record of what it gathered per tile (_CompositeRecord): a backward that replays it
gives the very bits of one that gathers again, at every SIMD level and for float64; a record the
backward cannot use (another kernel variant, or one lacking batches) falls back to gathering."""

from __future__ import annotations

import pytest
import torch

from cokoslam.rasterizer import RasterSettings
from cokoslam.rasterizer._cpu import _native_params
from tests.rasterizer.conftest import simd_kernels

SETTINGS = RasterSettings(background=(0.3, 0.6, 0.1), num_threads=2)


class Projected:
    """A scene projected and binned once, with the native forward and backward over those bins."""

    def __init__(self, native, scene) -> None:  # noqa: ANN001
        self.nm, self.scene = native, scene
        self.cam, self.params = _native_params(scene.camera, SETTINGS)
        n, dtype = scene.means.shape[0], scene.means.dtype
        self.means2d, self.conics = torch.empty(n, 2, dtype=dtype), torch.empty(n, 3, dtype=dtype)
        self.depths, self.radii = torch.empty(n, dtype=dtype), torch.empty(n, dtype=torch.int32)
        native._project(scene.means, scene.quats, scene.scales, self.cam, SETTINGS.eps2d, self.means2d, self.conics,
                        self.depths, self.radii, 2)
        self.bins = native._bin_tiles(self.means2d, self.conics, scene.opacities, self.depths, self.radii, self.params, 2)
        h, w = scene.camera.height, scene.camera.width
        gen = torch.Generator().manual_seed(5)
        self.cotangents = [torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype) for shape in ((h, w, 3), (h, w), (h, w))]

    def forward(self, record=None, settings: RasterSettings = SETTINGS):  # noqa: ANN001, ANN201
        s, (h, w), dtype = self.scene, (self.scene.camera.height, self.scene.camera.width), self.scene.means.dtype
        out = [torch.empty(h, w, 3, dtype=dtype), *(torch.empty(h, w, dtype=dtype) for _ in range(3)), torch.empty(h, w, dtype=torch.int32)]
        params = self.params if settings is SETTINGS else _native_params(s.camera, settings)[1]
        self.nm._rasterize_fwd(self.means2d, self.conics, s.opacities, s.colors, self.depths, self.radii, *self.bins, params, *out, 2,
                               record)
        return out

    def backward(self, out, record=None):  # noqa: ANN001, ANN201
        s, n, dtype = self.scene, self.scene.means.shape[0], self.scene.means.dtype
        grads = [torch.empty(n, 2, dtype=dtype), torch.empty(n, 3, dtype=dtype), torch.empty(n, dtype=dtype),
                 torch.empty(n, 3, dtype=dtype), torch.empty(n, dtype=dtype)]
        self.nm._rasterize_bwd(self.means2d, self.conics, s.opacities, s.colors, self.depths, self.radii, *self.bins, self.params,
                               out[3], out[4], *self.cotangents, True, *grads, 2, record)
        return grads


def _assert_bitwise(a: list[torch.Tensor], b: list[torch.Tensor]) -> None:
    for i, (x, y) in enumerate(zip(a, b)):
        assert torch.equal(x, y), f"output {i} differs"


# A deep scene: tiles of several hundred entries, walked in several batches.
@pytest.mark.parametrize("level", ["generic", "avx2", "avx512"])
@pytest.mark.parametrize(("n", "width", "height", "seed"), [(300, 64, 48, 2), (5000, 40, 30, 11)])
def test_replayed_backward_is_bitwise_the_gathering_one(make_scene, native, level, n, width, height, seed) -> None:  # noqa: ANN001
    scene = make_scene(n, width, height, seed)
    with simd_kernels(level):
        p = Projected(native, scene)
        record = native._CompositeRecord()
        out_recorded = p.forward(record)
        out = p.forward()
        _assert_bitwise(out_recorded, out)  # recording does not change the image
        assert record.nbytes > 0
        _assert_bitwise(p.backward(out, record), p.backward(out))


def test_float64_backward_replays_bitwise(make_scene, native) -> None:  # noqa: ANN001
    p = Projected(native, make_scene(5000, 40, 30, seed=11, dtype=torch.float64))
    record = native._CompositeRecord()
    out = p.forward(record)
    _assert_bitwise(p.backward(out, record), p.backward(out))


def test_a_record_of_another_kernel_variant_is_not_replayed(make_scene, native) -> None:  # noqa: ANN001
    """A forward at one SIMD level, the backward at another: the record's chunk lists do not fit
    the other kernel's chunks, so the backward gathers (and matches its own level's result)."""
    p = Projected(native, make_scene(5000, 40, 30, seed=11))
    with simd_kernels("avx2"):
        record = native._CompositeRecord()
        out = p.forward(record)
    with simd_kernels("generic"):
        _assert_bitwise(p.backward(out, record), p.backward(out))


def test_a_record_lacking_batches_falls_back_to_gathering(make_scene, native) -> None:  # noqa: ANN001
    """A record whose forward stopped its pixels early (at a transmittance of 0.9) lacks the batches
    this backward's pixels used: the backward must gather instead (and give the same bits)."""
    scene = make_scene(5000, 40, 30, seed=11)
    scene = scene._replace(opacities=scene.opacities * 0.3, scales=scene.scales * 0.5)
    p = Projected(native, scene)
    out = p.forward()
    assert int(out[4].max()) >= 256, "the scene must use a second batch somewhere"
    shallow = native._CompositeRecord()
    early = p.forward(shallow, RasterSettings(background=SETTINGS.background, num_threads=2, transmittance_min=0.9))
    # Tiles of 16 pixels (the image is 40 x 30: 3 x 2 tiles, the last ones partial).
    def tile_max(last: torch.Tensor) -> list[int]:
        return [int(last[y:y + 16, x:x + 16].max()) for y in (0, 16) for x in (0, 16, 32)]
    assert any(full >= 256 > shallow for full, shallow in zip(tile_max(out[4]), tile_max(early[4]))), \
        "some tile must need a batch the shallow forward never gathered"
    _assert_bitwise(p.backward(out, shallow), p.backward(out))


def test_a_record_of_other_bins_is_not_replayed(make_scene, native) -> None:  # noqa: ANN001
    p, other = Projected(native, make_scene(300, 64, 48, seed=2)), Projected(native, make_scene(400, 64, 48, seed=3))
    record = native._CompositeRecord()
    other.forward(record)
    out = p.forward()
    _assert_bitwise(p.backward(out, record), p.backward(out))


def test_render_gradients_are_the_same_without_the_record(make_scene, monkeypatch) -> None:  # noqa: ANN001
    """Through autograd (render): the record is made only when gradients will be needed, and the
    gradients are the ones gathering again gives (rasterizer._cpu.REPLAY_GATHER off)."""
    from cokoslam.rasterizer import _cpu, render

    scene = make_scene(5000, 40, 30, seed=11)

    def grads() -> list[torch.Tensor]:
        s = scene.with_grad()
        out = render(*s.gaussians, s.camera, SETTINGS, backend="cpu")
        (out.rgb.sum() + out.depth.sum() + 0.5 * out.alpha.sum()).backward()
        return [t.grad for t in s.gaussians]

    replayed = grads()
    monkeypatch.setattr(_cpu, "REPLAY_GATHER", False)
    _assert_bitwise(replayed, grads())
