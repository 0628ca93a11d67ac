"""The agent's door to the rasterizer: `cokoslam.rasterizer.pinhole`, shared with the server and the evaluation."""

from cokoslam.rasterizer.pinhole import camera_for, render_gaussians

__all__ = ["camera_for", "render_gaussians"]
