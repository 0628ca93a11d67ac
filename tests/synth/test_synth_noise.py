"""The optional Kinect-like depth noise."""

from __future__ import annotations

import numpy as np

from cokoslam.geometry.se3 import look_at
from cokoslam.synth import generate_dataset
from cokoslam.synth.render import Camera, Renderer, depth_noise
from cokoslam.synth.scene import build_scene


def test_noise_model_statistics():
    scene = build_scene(0)
    renderer = Renderer(scene, Camera.for_size(160, 120))
    W, D = scene.polygon.max(0)
    _, clean, hits = renderer.render(look_at(np.array([1.3, 1.4, 1.4]), np.array([W - 1, D / 2, 0.8])))
    noisy = depth_noise(clean, hits.cos_incidence, np.random.default_rng(0))
    kept = noisy > 0
    assert 0.8 < kept.mean() < 0.999  # some dropout and holes, most pixels kept
    # Dropout at grazing incidence, only the small holes when facing the surface.
    flat = np.full((120, 160), 2.0, np.float32)
    assert (depth_noise(flat, np.full(flat.shape, 0.03), np.random.default_rng(1)) == 0).all()
    facing = depth_noise(flat, np.ones(flat.shape), np.random.default_rng(1))
    assert (facing == 0).mean() < 0.05
    z = clean[kept].astype(float)
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    ratio = ((noisy[kept] - z) / sigma).std()
    assert 0.9 < ratio < 1.1


def test_noisy_dataset_is_flagged_and_differs(tmp_path, small, read_dataset):
    root = generate_dataset(tmp_path / "noisy", agents=2, frames=40, width=96, height=72, depth_noise=True,
                            progress=False).out_dir
    noisy = read_dataset(root)
    assert noisy.manifest["depth_noise"] is True
    np.testing.assert_array_equal(noisy.poses[0], small.poses[0])  # same paths, only depth changes
    d_noisy, d_clean = noisy.depth(0, 5), small.depth(0, 5)
    both = (d_noisy > 0) & (d_clean > 0)
    assert 0 < np.abs(d_noisy - d_clean)[both].mean() < 0.05
    np.testing.assert_array_equal(noisy.rgb(0, 5), small.rgb(0, 5))
