"""agent.device / merge.device: the resolver and where the agent and the server read it (CPU only;
the CUDA path itself is tests/test_cuda_path.py)."""

import sys
import types

import numpy as np
import pytest
import torch

from cokoslam.config import load_config
from cokoslam.rasterizer import resolve_device
from cokoslam.types import Intrinsics


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def cuda_without_gsplat(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setitem(sys.modules, "gsplat", None)  # `import gsplat` raises ImportError


@pytest.fixture
def cuda_with_gsplat(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setitem(sys.modules, "gsplat", types.ModuleType("gsplat"))


def test_cpu_is_cpu(cuda_with_gsplat):
    assert resolve_device("cpu") == torch.device("cpu")


def test_auto_without_cuda_is_cpu(no_cuda):
    assert resolve_device("auto") == torch.device("cpu")


def test_auto_with_cuda_but_without_gsplat_is_cpu(cuda_without_gsplat):
    assert resolve_device("auto") == torch.device("cpu")


def test_auto_and_cuda_with_cuda_and_gsplat(cuda_with_gsplat):
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda", backend="gsplat") == torch.device("cuda", 0)
    assert resolve_device("auto", backend="cpu") == torch.device("cpu")  # the native kernels take CPU tensors


def test_cuda_without_cuda_raises_a_clear_error(no_cuda):
    with pytest.raises(ValueError, match=r"agent\.device is 'cuda' but torch\.cuda\.is_available\(\) is False") as err:
        resolve_device("cuda")
    assert "\n" not in str(err.value)


def test_cuda_without_gsplat_raises_a_clear_error(cuda_without_gsplat):
    with pytest.raises(ValueError, match=r"merge\.device is 'cuda' but gsplat does not import") as err:
        resolve_device("cuda", key="merge.device")
    assert "\n" not in str(err.value) and "pip install coko-slam[cuda]" in str(err.value)


def test_cuda_with_the_cpu_backend_raises(cuda_with_gsplat):
    with pytest.raises(ValueError, match=r"raster\.backend is 'cpu'"):
        resolve_device("cuda", backend="cpu")


def test_unknown_device_raises():
    with pytest.raises(ValueError, match=r"agent\.device must be one of"):
        resolve_device("gpu")


def test_cuda_here_is_an_error_on_this_machine():
    """Without the simulation: on a machine with no CUDA or no gsplat, "cuda" must fail loudly."""
    from cokoslam.rasterizer._backend import _cuda_missing

    if _cuda_missing() is None:
        pytest.skip("CUDA and gsplat are available here")
    with pytest.raises(ValueError, match=r"agent\.device is 'cuda' but"):
        resolve_device("cuda")
    assert resolve_device("auto") == torch.device("cpu")


def _intrinsics():
    return Intrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)


def test_build_agent_reads_agent_device(no_cuda):
    from cokoslam.agent.agent import build_agent

    def descriptor(rgb, key=None):
        return np.zeros(384, np.float32)

    agent = build_agent(load_config("synthetic", ["agent.device=cpu"]), 0, "t", _intrinsics(), emit=lambda m: None, descriptor=descriptor)
    assert agent.device == torch.device("cpu")
    agent = build_agent(load_config("synthetic"), 0, "t", _intrinsics(), emit=lambda m: None, descriptor=descriptor)
    assert agent.device == torch.device("cpu")  # auto, no CUDA
    with pytest.raises(ValueError, match=r"agent\.device is 'cuda'"):
        build_agent(load_config("synthetic", ["agent.device=cuda"]), 0, "t", _intrinsics(), emit=lambda m: None, descriptor=descriptor)


def test_server_params_read_merge_device(no_cuda):
    from cokoslam.server.pipeline import server_params

    assert load_config("synthetic").merge.device == "auto"
    assert server_params(load_config("synthetic")).refine.device == torch.device("cpu")
    with pytest.raises(ValueError, match=r"merge\.device is 'cuda'"):
        server_params(load_config("synthetic", ["merge.device=cuda"]))


def test_gauss_newton_inputs_stay_put_on_cpu():
    from cokoslam.agent.tracker import _on_cpu
    from cokoslam.gaussians.model import GaussianModel

    model = GaussianModel()
    assert _on_cpu(model) is model
