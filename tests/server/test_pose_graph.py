"""Pose graph: two agents with unknown relative start, joined by loops; a wrong loop is down-weighted;
loop information carried from Open3D's frame into the factor's (adjoint)."""

import numpy as np
from scipy.spatial.transform import Rotation

from cokoslam.geometry.se3 import invert, rotation_angle_deg
from cokoslam.server.pose_graph import LoopEdge, PoseGraph, adjoint, information_left_to_right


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


# ----- loop information: Open3D's left perturbation carried into the factor's right perturbation -----

def _corridor(rng, n=400):
    """A long thin cloud along x, away from the origin: rotation about its axis is barely constrained."""
    return np.stack([rng.uniform(0, 4, n), rng.normal(0, 0.05, n), rng.normal(0, 0.05, n)], 1) + [3.0, 1.0, 2.0]


def _jtj(points_source, perturbed):
    """Sum of J^T J of the point residuals perturbed(xi) p_source - p_target (p_target fixed), by central differences."""
    h = 1e-6
    J = np.zeros((points_source.size, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        Tp, Tm = perturbed(e), perturbed(-e)
        J[:, k] = ((points_source @ Tp[:3, :3].T + Tp[:3, 3]) - (points_source @ Tm[:3, :3].T + Tm[:3, 3])).ravel() / (2 * h)
    return J.T @ J


def make_rot_x(deg):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", deg, degrees=True).as_matrix()
    return T


def test_adjoint_matches_gtsam():
    import gtsam

    T = pose(70, [1.5, -2.0, 0.7]) @ make_rot_x(-30)
    assert np.allclose(adjoint(T), gtsam.Pose3(T).AdjointMap())


def test_open3d_information_carried_into_gtsam_right_perturbation():
    import gtsam
    import open3d as o3d

    rng = np.random.default_rng(0)
    src = _corridor(rng)
    T = pose(70, [1.5, -2.0, 0.7]) @ make_rot_x(-30)
    tgt = src @ T[:3, :3].T + T[:3, 3]  # exact copies: every correspondence is the point itself
    cloud = lambda p: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))  # noqa: E731
    info_o3d = np.asarray(o3d.pipelines.registration.get_information_matrix_from_point_clouds(cloud(src), cloud(tgt), 0.01, T))
    Exp = lambda xi: gtsam.Pose3.Expmap(xi).matrix()  # noqa: E731  xi = (rotation, translation)
    left = _jtj(src, lambda xi: Exp(xi) @ T)
    right = _jtj(src, lambda xi: T @ Exp(xi))  # the coordinates of BetweenFactorPose3's error
    scale = np.abs(right).max()
    # Open3D's convention: left perturbation (target frame), rotation first.
    assert np.abs(info_o3d - left).max() < 1e-6 * scale
    # Converted, it is J^T J in GTSAM's right-perturbation coordinates...
    assert np.abs(information_left_to_right(info_o3d, T) - right).max() < 1e-6 * scale
    # ...and without the adjoint it is far from it (the old code's matrix), on an anisotropic cloud.
    assert np.linalg.norm(info_o3d - right) > 0.5 * np.linalg.norm(right)
    w = np.linalg.eigvalsh(right)
    assert w[-1] > 1e4 * w[0]  # anisotropic indeed


def _anisotropic_graph(info_frame):
    """Agent 1's two submaps; (1, 0) fixed to (0, 0) by a tight loop, (1, 1) linked by odometry and a
    loop whose measurement is 10 cm off along x and y of the target (0, 0)'s frame, with an
    information that is strong along x and weak along y of that frame. (1, 1) is yawed 90 deg
    against (0, 0), so in (1, 1)'s own frame the strong direction is y."""
    truth = {(0, 0): np.eye(4), (1, 0): pose(90, [1.0, 0.0, 0.0]), (1, 1): pose(90, [1.0, 0.5, 0.0])}
    g = PoseGraph(robust_kernel="none", odometry_sigma_rot=0.01, odometry_sigma_trans=0.02)
    g.add_submap(0, 0, np.eye(4))
    g.add_submap(1, 0, np.eye(4))
    g.add_submap(1, 1, invert(truth[(1, 0)]) @ truth[(1, 1)])
    T_a = invert(truth[(0, 0)]) @ truth[(1, 0)]
    g.add_loop(LoopEdge((1, 0), (0, 0), T_a, information_left_to_right(1e6 * np.eye(6), T_a)))
    T_b = pose(0, [0.1, 0.1, 0.0]) @ (invert(truth[(0, 0)]) @ truth[(1, 1)])  # off by 10 cm in the target frame
    info_left = np.diag([1e6, 1e6, 1e6, 1e6, 1.0, 1e6])  # target frame: x strong (sigma 1 mm), y weak (1 m)
    g.add_loop(LoopEdge((1, 1), (0, 0), T_b, information_left_to_right(info_left, T_b) if info_frame == "right" else info_left))
    res = g.solve()
    return res.poses[(1, 1)][:3, 3] - truth[(1, 1)][:3, 3]


def test_pose_graph_moves_along_the_loops_strong_direction_only():
    shift = _anisotropic_graph("right")
    # The strong x constraint wins over odometry (sigma 2 cm); the weak y one does not.
    assert abs(shift[0] - 0.1) < 0.005 and abs(shift[1]) < 0.005, shift
    # Fed Open3D's target-frame matrix unchanged (the old code), the strong axis is (1, 1)'s own x
    # = the target's y: the pose moves along y and not along x.
    wrong = _anisotropic_graph("left")
    assert abs(wrong[1] - 0.1) < 0.01 and abs(wrong[0]) < 0.01, wrong


def test_loop_error_floor_bounds_the_strong_directions_and_keeps_the_weak_ones():
    # Registration's information: very confident in x (1 mm), weak in z (10 cm), rotations 0.001 rad.
    sig = np.array([1e-3, 1e-3, 1e-3, 1e-3, 2e-2, 1e-1])
    info = np.diag(sig**-2.0)
    plain = PoseGraph().loop_information(info)
    np.testing.assert_allclose(plain, info + 1e-6 * np.eye(6), rtol=1e-12)  # no floor: registration's alone
    floored = PoseGraph(loop_sigma_rot=0.002, loop_sigma_trans=0.02).loop_information(info)
    got = np.sqrt(np.diag(np.linalg.inv(floored)))
    want = np.sqrt(sig**2 + np.array([0.002] * 3 + [0.02] * 3) ** 2)  # covariances add (diagonal case)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got[3] > 20 * sig[3] and got[5] < 1.05 * sig[5]  # the strong direction is bounded, the weak one barely moves


def test_loop_error_floor_rejects_negative_sigmas():
    import pytest

    with pytest.raises(ValueError, match="loop"):
        PoseGraph(loop_sigma_trans=-0.01)
