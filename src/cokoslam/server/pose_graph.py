"""Robust pose graph over submap anchors, solved with GTSAM (DESIGN §5, paper §3.3).

Nodes: one per submap, its anchor (first keyframe) pose in the merged frame = the first agent's
own frame. Odometry edges link consecutive submaps of an agent (the agent's own relative anchor
poses); loop edges come from registration with its information matrix, under a robust kernel so
one wrong loop cannot wreck the map. One prior, on the first agent's first submap.

Agents are merged only when connected to the first agent's component through accepted loops;
the others are reported as not merged and never placed at a guess.
"""

from __future__ import annotations

import logging
from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np

from cokoslam.geometry.se3 import invert

log = logging.getLogger(__name__)

NodeId = tuple[int, int]  # (agent, submap)


def adjoint(T: np.ndarray) -> np.ndarray:
    """[6, 6] adjoint of a rigid transform T [4, 4] in GTSAM's (rotation, translation) tangent order:
    Exp(Ad_T xi) T = T Exp(xi), Ad_T = [[R, 0], [t^ R, R]] (equals gtsam.Pose3(T).AdjointMap())."""
    R, t = T[:3, :3], T[:3, 3]
    t_hat = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = Ad[3:, 3:] = R
    Ad[3:, :3] = t_hat @ R
    return Ad


def information_left_to_right(info_left: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Carry a [6, 6] information matrix of a transform T [4, 4] from a left to a right perturbation.

    In: info_left for xi_L = (rotation, translation) with T' = Exp(xi_L) T, the perturbation in T's
    output frame. This is Open3D's `get_information_matrix_from_point_clouds(source, target, d, T)`
    (legacy pipeline): the sum over correspondences of J^T J with J = [-[q]x, I] at the target point
    q, rotation first (checked against finite differences in tests/server/test_pose_graph.py).
    Out: the information for xi_R = (rotation, translation) with T' = T Exp(xi_R), the perturbation
    in T's input frame: GTSAM's local coordinates of Pose3, which a BetweenFactorPose3(k1, k2, T)
    whitens (error Log(T^-1 X1^-1 X2)). With xi_L = Ad_T xi_R, info_right = Ad_T^T info_left Ad_T.
    A factor that measured inv(T) instead would need Ad_inv(T)^T info_right Ad_inv(T) (its right
    perturbation is eta = -Ad_T xi_R; the sign drops out of the quadratic form).
    """
    Ad = adjoint(np.asarray(T, dtype=np.float64))
    return Ad.T @ np.asarray(info_left, dtype=np.float64) @ Ad


@dataclass(frozen=True)
class LoopEdge:
    source: NodeId
    target: NodeId
    T_target_source: np.ndarray  # [4, 4]: p_target_anchor = T p_source_anchor
    information: np.ndarray  # [6, 6] for xi = (rotation, translation), T_target_source @ Exp(xi) (see information_left_to_right)


@dataclass
class PoseGraphResult:
    poses: dict[NodeId, np.ndarray]  # merged-frame anchor poses of the connected nodes
    merged_agents: list[int]
    unmerged_agents: list[int]
    loops_used: int
    loop_weights: dict[tuple[NodeId, NodeId], float] = field(default_factory=dict)  # robust weight per loop (1 = inlier)


class PoseGraph:
    def __init__(self, robust_kernel: str = "cauchy", kernel_scale: float = 1.0, odometry_sigma_rot: float = 0.01,
                 odometry_sigma_trans: float = 0.02, max_iterations: int = 100, loop_sigma_rot: float = 0.0,
                 loop_sigma_trans: float = 0.0) -> None:
        if robust_kernel not in ("cauchy", "geman_mcclure", "huber", "none"):
            raise ValueError(f"unknown robust kernel {robust_kernel!r}")
        if min(odometry_sigma_rot, odometry_sigma_trans) <= 0 or min(loop_sigma_rot, loop_sigma_trans) < 0:
            raise ValueError(f"pose graph sigmas must be positive (odometry) and non-negative (loop floor), got odometry "
                             f"{odometry_sigma_rot}/{odometry_sigma_trans}, loop {loop_sigma_rot}/{loop_sigma_trans}")
        self.robust_kernel = robust_kernel
        self.kernel_scale = kernel_scale
        self.odo_sigmas = np.array([odometry_sigma_rot] * 3 + [odometry_sigma_trans] * 3)
        self.loop_floor = np.array([loop_sigma_rot] * 3 + [loop_sigma_trans] * 3)
        self.max_iterations = max_iterations
        self.anchors: dict[NodeId, np.ndarray] = {}  # each agent's own-frame anchor poses
        self.loops: list[LoopEdge] = []

    def add_submap(self, agent: int, submap: int, anchor_pose: np.ndarray) -> None:
        self.anchors[(agent, submap)] = np.asarray(anchor_pose, dtype=np.float64)

    def add_loop(self, edge: LoopEdge) -> None:
        self.loops.append(edge)

    def loop_information(self, information: np.ndarray) -> np.ndarray:
        """A loop's information for the factor: registration's, symmetrised, with the error floor added
        to its covariance, inv(inv(info) + diag(floor^2)). Why a floor: registration's information is
        ICP's on the two clouds, which are renders of fitted submaps, not the scene; the cloud's own
        error (a few cm) is not in it, so alone it is overconfident (BENCHMARKS.md, "The pose graph's
        noise model"). Where ICP is weak the floor changes little; where it is strong it bounds it."""
        info = 0.5 * (information + information.T) + 1e-6 * np.eye(6)
        if not self.loop_floor.any():
            return info
        cov = np.linalg.inv(info) + np.diag(self.loop_floor**2)
        out = np.linalg.inv(cov)
        return 0.5 * (out + out.T)

    def _odometry_edges(self) -> list[tuple[NodeId, NodeId, np.ndarray]]:
        by_agent = defaultdict(list)
        for agent, submap in self.anchors:
            by_agent[agent].append(submap)
        edges = []
        for agent, subs in by_agent.items():
            subs.sort()
            for a, b in zip(subs, subs[1:]):
                edges.append(((agent, a), (agent, b), invert(self.anchors[(agent, a)]) @ self.anchors[(agent, b)]))
        return edges

    def _robust(self, base):
        import gtsam

        k = self.kernel_scale
        est = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy, "geman_mcclure": gtsam.noiseModel.mEstimator.GemanMcClure,
               "huber": gtsam.noiseModel.mEstimator.Huber}.get(self.robust_kernel)
        return base if est is None else gtsam.noiseModel.Robust.Create(est.Create(k), base)

    def solve(self, reference_agent: int | None = None) -> PoseGraphResult:
        """Optimise the component of the reference agent (default: the smallest agent id)."""
        import gtsam

        agents = sorted({a for a, _ in self.anchors})
        if not agents:
            return PoseGraphResult({}, [], [], 0)
        ref = agents[0] if reference_agent is None else reference_agent
        odo = self._odometry_edges()
        # Spanning-tree initialisation from the reference agent's first node.
        adj: dict[NodeId, list[tuple[NodeId, np.ndarray]]] = defaultdict(list)
        for a, b, T_ab in odo:  # pose_b = pose_a @ T_ab
            adj[a].append((b, T_ab))
            adj[b].append((a, invert(T_ab)))
        for e in self.loops:  # pose_source = pose_target @ T_target_source
            if e.source in self.anchors and e.target in self.anchors:
                adj[e.target].append((e.source, e.T_target_source))
                adj[e.source].append((e.target, invert(e.T_target_source)))
        root = (ref, min(s for a, s in self.anchors if a == ref))
        init = {root: self.anchors[root]}
        queue = deque([root])
        while queue:
            n = queue.popleft()
            for m, T in adj[n]:
                if m not in init:
                    init[m] = init[n] @ T
                    queue.append(m)
        connected = set(init)
        merged = sorted({a for a, _ in connected})
        unmerged = [a for a in agents if a not in merged]

        key = {n: i for i, n in enumerate(sorted(connected))}
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for n in connected:
            values.insert(key[n], gtsam.Pose3(init[n]))
        graph.add(gtsam.PriorFactorPose3(key[root], gtsam.Pose3(init[root]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        odo_noise = gtsam.noiseModel.Diagonal.Sigmas(self.odo_sigmas)
        for a, b, T_ab in odo:
            if a in connected:
                graph.add(gtsam.BetweenFactorPose3(key[a], key[b], gtsam.Pose3(T_ab), odo_noise))
        used = []
        for e in self.loops:
            if e.source in connected and e.target in connected:
                # Between(target, source) predicts inv(X_target) X_source = T_target_source: the
                # measurement is the registration's transform itself and its right-perturbation
                # information (LoopEdge.information) is in this factor's coordinates, no inversion.
                info = self.loop_information(e.information)
                noise = self._robust(gtsam.noiseModel.Gaussian.Information(info))
                graph.add(gtsam.BetweenFactorPose3(key[e.target], key[e.source], gtsam.Pose3(e.T_target_source), noise))
                used.append(e)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.max_iterations)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        poses = {n: result.atPose3(key[n]).matrix() for n in connected}
        weights = {}
        for e in used:
            pred = invert(poses[e.target]) @ poses[e.source]
            err = invert(e.T_target_source) @ pred
            xi = _log_se3_approx(err)
            r = float(np.sqrt(xi @ self.loop_information(e.information) @ xi))
            weights[(e.source, e.target)] = _kernel_weight(self.robust_kernel, r, self.kernel_scale)
        return PoseGraphResult(poses, merged, unmerged, len(used), weights)


def _log_se3_approx(T: np.ndarray) -> np.ndarray:
    """(rotation vector, translation) of a small rigid error, enough for a residual norm."""
    from scipy.spatial.transform import Rotation

    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def _kernel_weight(kernel: str, r: float, k: float) -> float:
    if kernel == "cauchy":
        return 1.0 / (1.0 + (r / k) ** 2)
    if kernel == "geman_mcclure":
        return k**4 / (k**2 + r**2) ** 2
    if kernel == "huber":
        return 1.0 if r <= k else k / r
    return 1.0
