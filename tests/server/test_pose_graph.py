"""Pose graph: two agents with unknown relative start, joined by loops; a wrong loop is down-weighted."""

import numpy as np
from scipy.spatial.transform import Rotation

from cokoslam.geometry.se3 import invert, rotation_angle_deg
from cokoslam.server.pose_graph import LoopEdge, PoseGraph


def pose(yaw_deg, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def make_world(n=6, seed=0):
    rng = np.random.default_rng(seed)
    # Ground-truth anchors of two agents in one world; agent 1 starts far away, rotated 150 deg.
    gt = {}
    for a, (start_yaw, start_t) in enumerate([(0, [0, 0, 0]), (150, [4, 3, 0])]):
        T = pose(start_yaw, start_t)
        for s in range(n):
            gt[(a, s)] = T.copy()
            T = T @ pose(rng.uniform(-10, 10), rng.normal(scale=0.3, size=3))
    return gt


def own_frame(gt, agent):
    first = gt[(agent, 0)]
    return {k: invert(first) @ v for k, v in gt.items() if k[0] == agent}


def loop(gt, s, t, info=1e4):
    return LoopEdge(s, t, invert(gt[t]) @ gt[s], info * np.eye(6))


def build(gt, loops, kernel="cauchy"):
    g = PoseGraph(robust_kernel=kernel, kernel_scale=1.0)
    for agent in (0, 1):
        for k, v in own_frame(gt, agent).items():
            g.add_submap(*k, v)
    for e in loops:
        g.add_loop(e)
    return g


def test_unconnected_agent_is_not_merged():
    gt = make_world()
    res = build(gt, []).solve()
    assert res.merged_agents == [0] and res.unmerged_agents == [1]
    assert all(k[0] == 0 for k in res.poses)


def test_loop_recovers_relative_pose_of_second_agent():
    gt = make_world()
    res = build(gt, [loop(gt, (1, 2), (0, 4))]).solve()
    assert res.merged_agents == [0, 1]
    # Agent 1's first anchor in agent 0's frame must equal the ground-truth relative transform.
    expected = invert(gt[(0, 0)]) @ gt[(1, 0)]
    err = invert(expected) @ res.poses[(1, 0)]
    assert np.linalg.norm(err[:3, 3]) < 1e-6 and rotation_angle_deg(err[:3, :3]) < 1e-4


def test_robust_kernel_rejects_one_wrong_loop():
    gt = make_world()
    good = [loop(gt, (1, 1), (0, 3)), loop(gt, (1, 3), (0, 5)), loop(gt, (1, 4), (0, 2))]
    wrong = LoopEdge((1, 5), (0, 0), pose(90, [2.0, -1.0, 0.5]) @ (invert(gt[(0, 0)]) @ gt[(1, 5)]), 1e4 * np.eye(6))
    res = build(gt, good + [wrong]).solve()
    expected = invert(gt[(0, 0)]) @ gt[(1, 0)]
    err = invert(expected) @ res.poses[(1, 0)]
    assert np.linalg.norm(err[:3, 3]) < 0.05 and rotation_angle_deg(err[:3, :3]) < 1.0
    assert res.loop_weights[((1, 5), (0, 0))] < 0.01
    assert min(res.loop_weights[(e.source, e.target)] for e in good) > 0.5
    # Plain least squares is pulled off by the same wrong loop.
    res_ls = build(gt, good + [wrong], kernel="none").solve()
    err_ls = invert(expected) @ res_ls.poses[(1, 0)]
    assert np.linalg.norm(err_ls[:3, 3]) > 0.1
