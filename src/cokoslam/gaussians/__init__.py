"""3D Gaussians: the model (raw parameters + activations), map edits that keep optimiser state in sync."""

from cokoslam.gaussians.model import GaussianModel

__all__ = ["GaussianModel"]
