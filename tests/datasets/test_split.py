"""One recorded sequence split into overlapping agents, each at its own origin."""

import numpy as np
import pytest

from cokoslam.datasets import load_dataset
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.synth import generate_dataset


@pytest.fixture(scope="module")
def one_agent_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("split") / "scene"
    generate_dataset(root, agents=1, frames=30, width=64, height=48, seed=0, progress=False)
    return root


def test_split_parts_overlap_and_start_at_their_own_origin(one_agent_scene):
    whole = load_dataset("auto", one_agent_scene).agents[0]
    ds = load_dataset("auto", one_agent_scene, split_agents=2, split_overlap=0.3)
    a, b = ds.agents[0], ds.agents[1]
    assert len(a) == len(b) == 18 and ds.notes[-1].endswith("[0:18], scene/agent_0[12:30]")
    # Part 1's frame j is the whole sequence's frame 12 + j: same images, poses re-based at its first frame.
    assert np.array_equal(b[0].rgb, whole[12].rgb) and np.array_equal(b[5].depth, whole[17].depth)
    assert np.allclose(b.gt_poses[0], np.eye(4))
    assert np.allclose(b.gt_poses[5], invert(whole.gt_poses[12]) @ whole.gt_poses[17], atol=1e-9)
    # The ground-truth link between the parts (evaluation only) is the whole sequence's motion.
    assert np.allclose(ds.relative_gt(0, 1), whole.gt_poses[12], atol=1e-9)


def test_split_keeps_resize_and_rejects_bad_requests(one_agent_scene):
    ds = load_dataset("auto", one_agent_scene, resize=(32, 24), split_agents=3, split_overlap=0.5)
    assert len(ds.agents) == 3 and all(s[0].rgb.shape == (24, 32, 3) for s in ds.agents.values())
    assert ds.agents[2].source_indices.size == len(ds.agents[2])
    with pytest.raises(ValueError, match="split_overlap"):
        load_dataset("auto", one_agent_scene, split_agents=2, split_overlap=1.0)
    with pytest.raises(DatasetError, match="too few"):
        load_dataset("auto", one_agent_scene, frame_limit=1, split_agents=2)


def test_split_needs_a_single_sequence(tiny_scene):
    with pytest.raises(DatasetError, match="single-sequence"):
        load_dataset("auto", tiny_scene, split_agents=2)
