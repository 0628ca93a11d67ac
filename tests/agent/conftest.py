"""A tiny synthetic scene shared by the agent tests (generated once per session)."""

import pytest

from cokoslam.datasets import load_dataset
from cokoslam.synth import generate_dataset


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("agent") / "scene"
    generate_dataset(root, agents=2, frames=40, width=96, height=72, seed=0, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_seq(tiny_scene):
    return load_dataset("auto", tiny_scene).agents[0]
