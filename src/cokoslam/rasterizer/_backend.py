"""Sole importer of the compiled `_native` module, and backend availability."""

from __future__ import annotations

import functools
import importlib
import importlib.util
from types import ModuleType

from cokoslam.errors import BackendUnavailable


@functools.cache
def native_module() -> ModuleType:
    """The compiled CPU kernels. Raises BackendUnavailable when the extension was not built."""
    try:
        return importlib.import_module("cokoslam.rasterizer._native")
    except ImportError as exc:  # pragma: no cover - depends on the build
        raise BackendUnavailable(
            f"the native CPU kernels are not built ({exc}); reinstall with `pip install .` "
            "or run `make test`, which builds them"
        ) from exc


def _gsplat_usable() -> bool:
    if importlib.util.find_spec("gsplat") is None:
        return False
    import torch

    return torch.cuda.is_available()


def available_backends() -> list[str]:
    """Backends usable on this machine, fastest first ("torch" is always there)."""
    backends = []
    if _gsplat_usable():
        backends.append("gsplat")
    try:
        native_module()
        backends.append("cpu")
    except BackendUnavailable:
        pass
    backends.append("torch")
    return backends
