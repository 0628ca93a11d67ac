"""Training losses with native CPU kernels (value and gradient in one call) and torch reference twins."""

from __future__ import annotations

from cokoslam.losses.mapping import BACKENDS, mapping_loss, mapping_loss_torch

__all__ = ["BACKENDS", "mapping_loss", "mapping_loss_torch"]
