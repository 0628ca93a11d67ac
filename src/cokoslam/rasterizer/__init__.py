"""Differentiable Gaussian rasterizer (DESIGN §3). The public entry point lives here."""

from cokoslam.rasterizer._backend import available_backends, native_module

__all__ = ["available_backends", "native_module"]
