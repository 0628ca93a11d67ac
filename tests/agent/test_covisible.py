"""cd finalisation: which Gaussians the next anchor sees (and so the next submap maps again)."""

import numpy as np
import torch

from cokoslam.agent.submap import covisible_with, visible_from
from cokoslam.gaussians.model import GaussianModel
from cokoslam.rasterizer import RasterSettings
from cokoslam.types import Intrinsics


def test_covisible_keeps_what_the_next_anchor_cannot_see():
    intr = Intrinsics(fx=60.0, fy=60.0, cx=39.5, cy=29.5, width=80, height=60)
    rng = np.random.default_rng(0)
    # A wall 2 m in front of the camera (identity pose), a layer hidden 1 m behind it, one off to the side.
    xy = rng.uniform(-1.0, 1.0, (300, 2)) * np.array([1.2, 0.9])
    wall = np.c_[xy, np.full(300, 2.0)]
    hidden = np.c_[xy[:100] * 1.5, np.full(100, 3.0)]
    outside = np.array([[8.0, 0.0, 2.0]])
    means = np.concatenate([wall, hidden, outside])
    model = GaussianModel(dtype=torch.float32)
    n = len(means)
    model.add(torch.tensor(means, dtype=torch.float32), torch.full((n, 3), 0.5), torch.full((n, 3), 0.03), opacity=0.99)
    depth = np.full((intr.height, intr.width), 2.0)  # what the next anchor's camera observes
    depth[:, :5] = 0.0  # a strip without valid depth
    T = np.eye(4)
    frustum = visible_from(model, intr, T, RasterSettings()).numpy()
    seen = covisible_with(model, intr, T, depth, RasterSettings()).numpy()
    assert frustum[300:400].mean() > 0.5 and not frustum[400]  # the frustum test (the authors' rule) takes the hidden layer too
    assert not seen[300:].any()  # hidden behind the wall, or outside the image: kept for the next submap cannot map them
    assert seen[:300].mean() > 0.9  # the wall it observes goes
    u = 60.0 * wall[:, 0] / 2.0 + 39.5
    assert not seen[:300][u < 4.5].any()  # no valid depth there: kept
