"""The procedural room: deterministic, asymmetric, textured, colours independent of the view."""

from __future__ import annotations

import numpy as np

from cokoslam.geometry.se3 import look_at
from cokoslam.synth.render import Camera, Renderer
from cokoslam.synth.scene import build_scene


def test_scene_is_deterministic_per_seed():
    a, b, c = build_scene(0), build_scene(0), build_scene(1)
    assert a.describe() == b.describe()
    assert all(np.array_equal(va, vb) for (va, _), (vb, _) in zip(a.meshes, b.meshes))
    assert a.describe() != c.describe()


def test_room_has_no_symmetry():
    poly = build_scene(0).polygon
    centre = (poly.min(0) + poly.max(0)) / 2

    def same_outline(p, q):  # every vertex of p is a vertex of q
        return all(np.min(np.linalg.norm(q - v, axis=1)) < 1e-6 for v in p)

    mirror_x = poly * [-1, 1] + [2 * centre[0], 0]
    mirror_y = poly * [1, -1] + [0, 2 * centre[1]]
    half_turn = 2 * centre - poly
    assert not any(same_outline(m, poly) for m in (mirror_x, mirror_y, half_turn))
    assert len(build_scene(0).objects) >= 8


def test_colour_is_the_same_from_any_viewpoint():
    """Rays from two far-apart cameras to the same world points get the same colour."""
    scene = build_scene(0)
    renderer = Renderer(scene, Camera.for_size(64, 48))
    W, D = scene.polygon.max(0)
    _, _, hits = renderer.render(look_at(np.array([1.3, 1.3, 1.4]), np.array([W - 1, D / 2, 0.8])))
    targets = hits.points[:: 7].astype(np.float64)  # [N, 3] points seen from the first camera
    colours = []
    for eye in ([1.3, 1.3, 1.4], [W - 1.4, 1.5, 1.2]):
        d = targets - eye
        h = renderer.trace(np.c_[np.broadcast_to(eye, d.shape), d])
        colours.append((renderer.colour(h).astype(int), np.abs(h.depth - 1.0) < 1e-3))  # t = 1: reached the point
    (c0, ok0), (c1, ok1) = colours
    both = ok0 & ok1  # visible from both cameras
    assert both.sum() > 50
    assert np.abs(c0[both] - c1[both]).max() <= 2


def test_images_are_textured_everywhere(full_size):
    """Photometric tracking needs texture: almost no flat 16x16 blocks, and no pixel-level noise."""
    for agent in (0, 1):
        for i in (0, 5):
            grey = full_size.rgb(agent, i).astype(float).mean(-1)
            blocks = grey[:240, :320].reshape(15, 16, 20, 16).swapaxes(1, 2).reshape(300, -1)
            assert (blocks.std(1) > 2.0).mean() > 0.9
            # Aliasing-level detail would make neighbouring pixels differ as much as distant ones.
            near = np.abs(np.diff(grey, axis=1)).mean()
            far = np.abs(grey[:, 8:] - grey[:, :-8]).mean()
            assert near < 0.6 * far
