"""Sole importer of the compiled `_native` module, backend availability and selection."""

from __future__ import annotations

import functools
import importlib
import importlib.util
import logging
import os
from types import ModuleType

import torch

from cokoslam.errors import BackendUnavailable

_log = logging.getLogger(__name__)

BACKENDS = ("auto", "cpu", "torch", "gsplat")
DEVICES = ("auto", "cpu", "cuda")


@functools.cache
def native_module() -> ModuleType:
    """The compiled CPU kernels. Raises BackendUnavailable when the extension was not built."""
    try:
        module = importlib.import_module("cokoslam.rasterizer._native")
    except ImportError as exc:  # pragma: no cover - depends on the build
        raise BackendUnavailable(
            f"the native CPU kernels are not built ({exc}); reinstall with `pip install .` "
            "or run `make test`, which builds them"
        ) from exc
    # COKO_SIMD caps the compositing kernels' instruction set (generic, avx2 or avx512; default:
    # the best this CPU has), to compare variants or to rule one out.
    level = os.environ.get("COKO_SIMD")
    if level:
        try:
            module._set_simd_level(level)
        except ValueError as exc:
            raise ValueError(f"COKO_SIMD={level!r}: {exc}") from None
    return module


def _gsplat_usable() -> bool:
    if importlib.util.find_spec("gsplat") is None:
        return False
    return torch.cuda.is_available()


def _native_usable() -> bool:
    try:
        native_module()
    except BackendUnavailable:
        return False
    return True


def available_backends() -> list[str]:
    """Backends usable on this machine, fastest first ("torch" is always there)."""
    backends = []
    if _gsplat_usable():
        backends.append("gsplat")
    if _native_usable():
        backends.append("cpu")
    backends.append("torch")
    return backends


def resolve_backend(backend: str, device: torch.device) -> str:
    """The concrete backend for `backend` and tensors on `device`.

    "auto": gsplat for CUDA tensors when gsplat is installed; else cpu for CPU tensors when the
    native module is built; else torch (which runs on any device). Naming a backend that cannot
    run raises BackendUnavailable or ValueError; it never falls back silently.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        if device.type == "cuda" and _gsplat_usable():
            return "gsplat"
        if device.type == "cpu" and _native_usable():
            return "cpu"
        if device.type == "cuda":
            _log.warning("gsplat is not installed: rendering CUDA tensors with the slow torch backend")
        return "torch"
    if backend == "cpu":
        native_module()  # raises BackendUnavailable with the build hint
        if device.type != "cpu":
            raise ValueError(f"the cpu backend needs CPU tensors, got tensors on {device}")
    return backend


def _cuda_missing() -> str | None:
    """Why the CUDA path (CUDA tensors rendered by gsplat) cannot run here, or None when it can."""
    if not torch.cuda.is_available():
        return "torch.cuda.is_available() is False (no CUDA GPU or driver, or a CPU-only torch build)"
    try:
        import gsplat  # noqa: F401
    except Exception as exc:  # ImportError, or a gsplat build that fails to load
        first_line = (str(exc).splitlines() or [""])[0]
        return f"gsplat does not import ({type(exc).__name__}: {first_line}; pip install coko-slam[cuda])"
    return None


def resolve_device(requested: str, backend: str = "auto", key: str = "agent.device") -> torch.device:
    """The torch device for a device setting ("auto" | "cpu" | "cuda") named `key` in the config.

    "auto": CUDA when torch sees a GPU and gsplat imports (unless `backend` is "cpu", whose native
    kernels take CPU tensors only), else CPU. "cuda": CUDA, or a ValueError saying what is missing.
    "cpu": CPU.
    """
    if requested not in DEVICES:
        raise ValueError(f"{key} must be one of {DEVICES}, got {requested!r}")
    if requested == "cpu" or (requested == "auto" and backend == "cpu"):
        return torch.device("cpu")
    missing = _cuda_missing()
    if requested == "auto" and missing is not None:
        return torch.device("cpu")
    if missing is not None:
        raise ValueError(f"{key} is 'cuda' but {missing}; set {key} to 'auto' or 'cpu'")
    if backend == "cpu":
        raise ValueError(f"{key} is 'cuda' but raster.backend is 'cpu', which takes CPU tensors only; "
                         "set raster.backend to 'auto' or 'gsplat'")
    return torch.device("cuda", torch.cuda.current_device())
