"""Forward pass: the cpu backend against the torch reference, and the conventions it must follow."""

from __future__ import annotations

import math

import pytest
import torch

from cokoslam.rasterizer import Camera, RasterSettings, render
from cokoslam.rasterizer.benchmark import make_room_scene
from tests.rasterizer.conftest import simd_kernels

CASES = [  # (N, width, height, seed)
    (1, 37, 29, 1),  # seed 1: the single Gaussian is visible
    (7, 37, 29, 2),
    (300, 64, 48, 2),
    (300, 100, 75, 3),
    (2000, 100, 75, 4),
    (2000, 37, 29, 5),
]


def _max_diffs(a, b) -> dict[str, float]:  # noqa: ANN001
    return {k: float((getattr(a, k) - getattr(b, k)).abs().max()) for k in ("rgb", "depth", "alpha")}


@pytest.mark.parametrize(("n", "width", "height", "seed"), CASES)
def test_cpu_matches_torch_float32(make_scene, render_scene, n, width, height, seed) -> None:  # noqa: ANN001
    scene = make_scene(n, width, height, seed)
    settings = RasterSettings(background=(0.2, 0.5, 0.9))
    with torch.no_grad():
        cpu = render_scene(scene, "cpu", settings)
        ref = render_scene(scene, "torch", settings)
    assert cpu.rgb.shape == (height, width, 3) and cpu.depth.shape == (height, width)
    assert cpu.rgb.dtype == torch.float32 and cpu.radii.dtype == torch.int32
    assert torch.equal(cpu.radii, ref.radii)
    assert torch.equal(cpu.visible, ref.visible)
    diffs = _max_diffs(cpu, ref)
    assert max(diffs.values()) < 1e-5, diffs
    if n >= 300:  # the scenes really exercise culling and compositing
        assert 0 < int(cpu.visible.sum()) < n
        assert float(cpu.alpha.max()) > 0.9


@pytest.mark.parametrize(("n", "width", "height", "seed"), CASES[1:4])
def test_cpu_matches_torch_float64(make_scene, render_scene, n, width, height, seed) -> None:  # noqa: ANN001
    scene = make_scene(n, width, height, seed, dtype=torch.float64)
    with torch.no_grad():
        cpu, ref = render_scene(scene, "cpu"), render_scene(scene, "torch")
    assert cpu.rgb.dtype == torch.float64
    assert torch.equal(cpu.radii, ref.radii)
    assert max(_max_diffs(cpu, ref).values()) < 1e-12


def test_portable_kernels_match_torch(make_scene, render_scene, portable_kernels) -> None:  # noqa: ANN001
    """The non-AVX2 build of the loops (what CPUs without AVX2 run) is exact as well."""
    scene = make_scene(2000, 64, 48, seed=7)
    with torch.no_grad():
        cpu, ref = render_scene(scene, "cpu"), render_scene(scene, "torch")
    assert portable_kernels._simd_variant() == "generic"
    assert max(_max_diffs(cpu, ref).values()) < 1e-5


@pytest.mark.parametrize(("width", "height"), [(64, 48), (37, 29)])
def test_vector_kernels_match_torch(make_scene, render_scene, vector_kernels, width, height) -> None:  # noqa: ANN001
    """The AVX2 (4x2-pixel chunks) and AVX-512 (4x4) builds, whichever the CPU has; 37x29 pixels
    leave partial chunks at the right and bottom edges."""
    scene = make_scene(2000, width, height, seed=7)
    with torch.no_grad():
        cpu, ref = render_scene(scene, "cpu"), render_scene(scene, "torch")
    assert max(_max_diffs(cpu, ref).values()) < 1e-5


def test_avx512_image_is_bitwise_the_avx2_image(make_scene, render_scene) -> None:  # noqa: ANN001
    """Both builds compute each pixel with the same operations (fused alike), so the images are equal."""
    scene = make_scene(3000, 90, 70, seed=3)
    with torch.no_grad():
        with simd_kernels("avx512"):
            wide = render_scene(scene, "cpu")
        with simd_kernels("avx2"):
            narrow = render_scene(scene, "cpu")
    for key in ("rgb", "depth", "alpha"):
        assert torch.equal(getattr(wide, key), getattr(narrow, key)), key


def test_room_scene_matches_torch() -> None:
    """The benchmark's SLAM-like scene (dense, overlapping surfels) at a small size."""
    *gaussians, camera = make_room_scene(3000, 80, 60)
    with torch.no_grad():
        cpu = render(*gaussians, camera, backend="cpu")
        ref = render(*gaussians, camera, backend="torch")
    assert float(cpu.alpha.mean()) > 0.3
    assert torch.equal(cpu.radii, ref.radii)
    assert max(_max_diffs(cpu, ref).values()) < 1e-5


def test_deep_tiles_match_torch(make_scene, render_scene) -> None:  # noqa: ANN001
    """Tile lists of ~800 entries: the native kernels walk them in several batches."""
    scene = make_scene(6000, 40, 30, seed=11)
    scene = scene._replace(opacities=scene.opacities * 0.3, scales=scene.scales * 0.5)
    with torch.no_grad():
        cpu, ref = render_scene(scene, "cpu"), render_scene(scene, "torch")
    assert 0.5 < float(cpu.alpha.mean()) < 0.99  # some pixels saturate, some do not
    assert torch.equal(cpu.radii, ref.radii)
    assert max(_max_diffs(cpu, ref).values()) < 1e-5


@pytest.mark.parametrize("tile_size", [5, 8, 16, 32, 48])
def test_image_does_not_depend_on_tile_size(make_scene, render_scene, tile_size) -> None:  # noqa: ANN001
    """Tiles of 5 pixels leave partial chunks (4x2, 4x4 pixels) in every tile; tiles of 48 pixels
    are gathered in two column windows."""
    scene = make_scene(500, 64, 48, seed=8)
    with torch.no_grad():
        base = render_scene(scene, "cpu")
        cpu = render_scene(scene, "cpu", RasterSettings(tile_size=tile_size))
        ref = render_scene(scene, "torch", RasterSettings(tile_size=tile_size))
    assert max(_max_diffs(cpu, base).values()) < 1e-6
    assert max(_max_diffs(ref, base).values()) < 1e-5


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_forward_is_bitwise_deterministic(make_scene, render_scene, threads) -> None:  # noqa: ANN001
    """Same bits run to run, and for any thread count (tiles are independent)."""
    scene = make_scene(30_000, 160, 120, seed=9)  # big enough that every kernel uses all threads
    settings = RasterSettings(num_threads=threads)
    with torch.no_grad():
        first = render_scene(scene, "cpu", settings)
        again = render_scene(scene, "cpu", settings)
        single = render_scene(scene, "cpu", RasterSettings(num_threads=1))
    for out in (again, single):
        for name in ("rgb", "depth", "alpha", "radii"):
            assert torch.equal(getattr(first, name), getattr(out, name)), name


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_single_gaussian_follows_conventions(backend: str) -> None:
    """Pixel centres at integer coordinates, u = fx x / z + cx; depth = sum w z (not normalised)."""
    width, height, fx, fy, cx, cy = 40, 30, 50.0, 60.0, 19.0, 14.5
    camera = Camera(torch.eye(4, dtype=torch.float64), fx, fy, cx, cy, width, height)
    z, sigma, opacity = 2.0, 0.05, 0.8
    f64 = {"dtype": torch.float64}
    means = torch.tensor([[0.0, 0.0, z], [0.4, -0.25, z]], **f64)  # on the optical axis, and off it
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0]], **f64)
    scales = torch.full((2, 3), sigma, **f64)
    colors = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], **f64)
    settings = RasterSettings(background=(0.0, 0.0, 1.0))
    out = render(means[:1], quats[:1], scales[:1], torch.tensor([opacity], **f64), colors[:1], camera, settings,
                 backend=backend)  # fmt: skip
    # On the axis J = diag(fx / z, fy / z): the 2D covariance is diagonal.
    var_u, var_v = (fx * sigma / z) ** 2 + 0.3, (fy * sigma / z) ** 2 + 0.3
    assert int(out.radii[0]) == math.ceil(3 * math.sqrt(max(var_u, var_v)))
    expected_alpha = opacity * math.exp(-0.5 * 0.5**2 / var_v)  # pixels (19, 14) and (19, 15): dy = -+0.5
    for row in (14, 15):
        assert float(out.alpha[row, 19]) == pytest.approx(expected_alpha, rel=1e-12)
        assert float(out.depth[row, 19]) == pytest.approx(expected_alpha * z, rel=1e-12)
        assert float(out.rgb[row, 19, 0]) == pytest.approx(expected_alpha, rel=1e-12)
        assert float(out.rgb[row, 19, 2]) == pytest.approx(1.0, rel=1e-12)  # alpha * 1 + (1 - alpha) * 1
    assert float(out.rgb[0, 0, 2]) == 1.0 and float(out.alpha[0, 0]) == 0.0
    # Off the axis the footprint is centred at u = fx x / z + cx = 29, v = fy y / z + cy = 7.
    out = render(means[1:], quats[1:], scales[1:], torch.tensor([opacity], **f64), colors[1:], camera, settings,
                 backend=backend)  # fmt: skip
    peak = int(out.alpha.argmax())
    assert (peak // width, peak % width) == (7, 29)
    assert float(out.alpha[7, 29]) == pytest.approx(opacity, rel=1e-12)


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_alpha_cap_skip_and_early_stop(backend: str) -> None:
    """alpha <= alpha_max; alphas < alpha_min are skipped; the Gaussian that would bring T to
    <= transmittance_min stops the pixel and neither it nor any later Gaussian is counted."""
    camera = Camera(torch.eye(4, dtype=torch.float64), 20.0, 20.0, 5.0, 5.0, 11, 11)
    f64 = {"dtype": torch.float64}
    means = torch.tensor([[0.0, 0.0, d] for d in (1.0, 2.0, 3.0, 4.0, 5.0)], **f64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 5, **f64)
    scales = torch.full((5, 3), 0.5, **f64)  # exp(-sigma) == 1 at the centre pixel (5, 5)
    colors = torch.eye(3, **f64)[[0, 1, 2, 0, 1]]
    # Front to back: 0.99 (capped from 1), 0.002 (< 1/255, skipped), 0.9 (T: 0.01 -> 0.001),
    # 0.95 (would leave T = 5e-5: stop), 0.05 (after the stop: not counted).
    opacities = torch.tensor([1.0, 0.002, 0.9, 0.95, 0.05], **f64)
    out = render(means, quats, scales, opacities, colors, camera, backend=backend)
    assert float(out.alpha[5, 5]) == pytest.approx(0.99 + 0.01 * 0.9, rel=1e-12)
    assert float(out.depth[5, 5]) == pytest.approx(0.99 * 1.0 + 0.01 * 0.9 * 3.0, rel=1e-12)
    assert out.rgb[5, 5].tolist() == pytest.approx([0.99, 0.0, 0.009], abs=1e-12)
    # Without the early stop every Gaussian but the skipped one counts.
    no_stop = RasterSettings(transmittance_min=0.0)
    out = render(means, quats, scales, opacities, colors, camera, no_stop, backend=backend)
    assert float(out.alpha[5, 5]) == pytest.approx(0.99 + 0.01 * 0.9 + 0.001 * 0.95 + 0.00005 * 0.05, rel=1e-12)


@pytest.mark.parametrize("backend", ["cpu", "torch"])
def test_near_far_and_offscreen_culling(backend: str) -> None:
    camera = Camera(torch.eye(4), 30.0, 30.0, 15.0, 10.0, 31, 21, near=0.5, far=10.0)
    means = torch.tensor([[0.0, 0, 0.4], [0.0, 0, 0.5], [0.0, 0, 10.0], [0.0, 0, 10.5], [0.0, 0, -2.0], [50.0, 0, 2.0]])
    n = means.shape[0]
    out = render(means, torch.tensor([[1.0, 0, 0, 0]] * n), torch.full((n, 3), 0.01), torch.full((n,), 0.5),
                 torch.rand(n, 3), camera, backend=backend)  # fmt: skip
    assert out.visible.tolist() == [False, True, True, False, False, False]
    assert (out.radii[~out.visible] == 0).all()
