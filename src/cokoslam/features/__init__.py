"""Global image descriptors (DINOv2 ViT-S/14, EfficientNet-Lite0) for keyframing and loop detection.

Importing this package is cheap: torch, OpenCV and the weight loaders are imported on first use of
the names below.

    from cokoslam.features import build_descriptor
    describe = build_descriptor("dinov2")           # weights resolved offline, see weights.py
    d = describe(rgb, key=(agent_id, frame_index))  # [384] float32, unit norm, cached per frame
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "build_descriptor": "cokoslam.features.descriptors",
    "DescriptorExtractor": "cokoslam.features.descriptors",
    "DescriptorCache": "cokoslam.features.descriptors",
    "DEFAULT_POOLING": "cokoslam.features.descriptors",
    "CALIBRATED_THRESHOLDS": "cokoslam.features.descriptors",
    "resolve_dinov2_weights": "cokoslam.features.weights",
    "load_dinov2": "cokoslam.features.weights",
    "DinoViT": "cokoslam.features.vit",
    "ViTConfig": "cokoslam.features.vit",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
