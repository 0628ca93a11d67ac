"""Test-wide settings and shared fixtures. OpenMP waits passively (as the coko command does) so
that the tests, which share two cores with each other's subprocesses, are not slowed by spinning
threads; this must happen before anything imports torch."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402

from cokoslam.datasets import load_dataset  # noqa: E402
from cokoslam.synth import generate_dataset  # noqa: E402


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """A tiny synthetic 2-agent scene (40 frames at 96x72), generated once per session."""
    root = tmp_path_factory.mktemp("agent") / "scene"
    generate_dataset(root, agents=2, frames=40, width=96, height=72, seed=0, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_seq(tiny_scene):
    return load_dataset("auto", tiny_scene).agents[0]
