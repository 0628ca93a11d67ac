"""Held-out test views of a synthetic agent: camera poses off its path, looking at what it mapped.

AriaMultiagent organises its novel views as separate test trajectories with ground-truth poses,
never given to the agents. `plan_test_views` makes the same for our scenes: per agent, `n` poses
spread along its path, each moved off the path (0.25-0.5 m sideways, 0.1-0.25 m up or down) and
turned (8-20 degrees of yaw, 3-8 of pitch), so no test view sits at a pose the agent tracked.
A candidate is kept only when it passes the path checks that matter for one view (clearance,
inside the room, height, nothing too close, no hole, no single surface filling the view), is at
least `MIN_OFF_PATH_M` from every camera centre of the path, and when
at least `MIN_COVERAGE` of its sample rays hit surface the agent itself saw (within
`COVERAGE_RADIUS_M` of a point one of its frames' sample rays hit): the view lies inside the area
the agent mapped, so a merged map can be asked to render it.

Deterministic in (seed, agent); uses its own random stream, so the agents' paths and frames are
the same with or without test views.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from cokoslam.synth.paths import _problems
from cokoslam.synth.render import Camera, Renderer
from cokoslam.synth.scene import Scene

LATERAL_M = (0.25, 0.5)  # sideways off the path, either side
VERTICAL_M = (0.1, 0.25)  # up or down
YAW_DEG = (8.0, 20.0)  # either way, about the world's vertical
PITCH_DEG = (3.0, 8.0)  # up or down, about the camera's x axis
MIN_OFF_PATH_M = 0.2  # camera centre to the nearest camera centre of the path (the path curves)
MIN_COVERAGE = 0.9
COVERAGE_RADIUS_M = 0.1
_ATTEMPTS = 30  # candidates per test view before it is given up
_SEEN_STEP = 2  # frames between the agent's views sampled for coverage

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TestViews:
    poses: np.ndarray  # [T, 4, 4] camera-to-world, world frame
    source_frames: np.ndarray  # [T] int: the path frame each view was moved off from
    coverage: np.ndarray  # [T] share of the view's sample rays on surface the agent saw


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _signed(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi) * rng.choice([-1.0, 1.0]))


def _moved(T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """T_wc moved sideways (along the camera's horizontal right), up or down, and turned."""
    right = T[:3, 0].copy()
    right[2] = 0.0
    right /= max(np.linalg.norm(right), 1e-9)
    out = T.copy()
    out[:3, 3] += _signed(rng, LATERAL_M) * right + np.array([0.0, 0.0, _signed(rng, VERTICAL_M)])
    out[:3, :3] = _rot_z(np.radians(_signed(rng, YAW_DEG))) @ T[:3, :3] @ _rot_x(np.radians(_signed(rng, PITCH_DEG)))
    return out


def plan_test_views(scene: Scene, path_poses: np.ndarray, n: int, seed: int, agent: int) -> TestViews:
    """`n` test views for the agent walking `path_poses` [F, 4, 4] (world frame); see the module doc."""
    from scipy.spatial import cKDTree

    if n <= 0:
        return TestViews(np.zeros((0, 4, 4)), np.zeros(0, np.int64), np.zeros(0))
    rng = np.random.default_rng([seed, 5, agent])
    rc = scene.raycasting_scene()
    caster = Renderer(scene, Camera.for_size(48, 36))
    sampler = Renderer(scene, Camera.for_size(24, 18))
    seen_pts = sampler.hit_points(path_poses[::_SEEN_STEP]).reshape(-1, 3)
    seen = cKDTree(seen_pts[np.isfinite(seen_pts).all(1)])
    frames = len(path_poses)
    # Spread along the path, away from its two ends (the first frames see least of the room).
    sources = np.unique(np.linspace(0.05 * (frames - 1), 0.95 * (frames - 1), n).round().astype(np.int64))
    poses, kept_sources, coverage = [], [], []
    for source in sources:
        for _attempt in range(_ATTEMPTS):
            T = _moved(path_poses[source], rng)
            if np.linalg.norm(path_poses[:, :3, 3] - T[:3, 3], axis=1).min() < MIN_OFF_PATH_M:
                continue
            hard, _soft = _problems(T[None], scene, caster, rc)
            if hard:
                continue
            pts = sampler.hit_points(T[None]).reshape(-1, 3)
            pts = pts[np.isfinite(pts).all(1)]
            share = float((seen.query(pts, distance_upper_bound=COVERAGE_RADIUS_M)[0] < COVERAGE_RADIUS_M).mean()) if len(pts) else 0.0
            if share >= MIN_COVERAGE:
                poses.append(T)
                kept_sources.append(int(source))
                coverage.append(share)
                break
    if len(poses) < n:
        # Short paths (tests) see little of the room: fewer views pass, and that is what is written.
        log.info("agent %d (seed %d): %d of %d test views pass the checks", agent, seed, len(poses), n)
    if not poses:
        return TestViews(np.zeros((0, 4, 4)), np.zeros(0, np.int64), np.zeros(0))
    return TestViews(np.stack(poses), np.asarray(kept_sources, np.int64), np.asarray(coverage))
