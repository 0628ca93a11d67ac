"""`coko synth` output read through the ReplicaMultiagent loader: relative poses per agent and the
evaluation-only transform between agents reproject depth consistently (within 1 cm)."""

import numpy as np

from cokoslam.datasets import load_dataset
from cokoslam.geometry.projection import depth_reprojection_agreement
from cokoslam.geometry.se3 import rotation_angle_deg


def test_loader_reads_synth_and_depth_reprojects(small):
    ds = load_dataset("auto", small.root)
    assert ds.kind == "replica_multiagent" and sorted(ds.agents) == [0, 1]
    a0, a1 = ds.agents[0], ds.agents[1]
    assert len(a0) == 40 and (a0.intrinsics.width, a0.intrinsics.height) == (96, 72)
    np.testing.assert_allclose(a0.gt_poses[0], np.eye(4))
    K = a0.intrinsics.K
    # Within an agent: loader poses relative to the agent's first frame.
    fraction, n = depth_reprojection_agreement(a0[4].depth, a0[10].depth, K, a0.gt_poses[4], a0.gt_poses[10])
    assert n > 1000 and fraction > 0.95, (fraction, n)
    # Across agents: each agent's relative poses mapped into the world by gt_world_from_agent.
    W0, W1 = ds.gt_world_from_agent[0], ds.gt_world_from_agent[1]
    assert rotation_angle_deg((np.linalg.inv(W0) @ W1)[:3, :3]) > 90  # they start far apart, turned
    best = (0, 0.0)
    for i in range(0, 40, 4):
        for j in range(0, 40, 4):
            f, n = depth_reprojection_agreement(a0[i].depth, a1[j].depth, K, W0 @ a0.gt_poses[i], W1 @ a1.gt_poses[j])
            if n > best[0]:
                best = (n, f)
    assert best[0] > 0.1 * 96 * 72 and best[1] > 0.95, best
