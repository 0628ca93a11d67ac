"""Camera trajectories of the synthetic agents: smooth walks around the room, looking inwards.

Each agent walks along its own closed loop, the room outline inset by 1.15-1.4 m with jittered
corners, rounded (Chaikin) and interpolated by a periodic cubic spline reparametrised by arc
length (C2). Along the loop it moves at ~2 cm per frame with a gentle speed variation, and
looks forwards and into the room (50-75 degrees from the walking direction, whose heading is
low-pass filtered along the loop), with slow sinusoidal yaw, pitch, roll and height swings: a
handheld scan. All of these are smooth functions of time, so the poses are
C2 in the frame index.

Agents start at different places of their loops, chosen so that every agent's first view
differs from agent 0's by more than 115 degrees of yaw and starts 3 m or more away (best effort
with many agents), and so that about half of what each agent sees was also seen by earlier
agents; merging them therefore needs real place recognition and global registration.

A candidate path is checked before it is accepted (clearance to every surface, inside the
room, height, motion per frame, what the camera sees in low-resolution renders) and redrawn
with new random parameters when it fails.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.interpolate import CubicSpline

from cokoslam.errors import CokoError
from cokoslam.geometry.se3 import rotation_angle_deg
from cokoslam.synth.render import Camera, Renderer
from cokoslam.synth.scene import Scene

MIN_CLEARANCE_M = 0.5  # camera centre to the nearest surface
MIN_DEPTH_M = 0.4  # nearest visible point (camera z)
HEIGHT_RANGE_M = (1.0, 1.8)
STEP_CM = (1.0, 3.0)  # allowed mean translation per frame; the max may reach the upper bound
ROT_DEG = (0.5, 2.0)  # allowed mean rotation per frame
MAX_STEP_CM = 3.0
MAX_ROT_DEG = 2.5
START_YAW_SEPARATION_DEG = 115.0
START_DISTANCE_M = 3.0  # from agent 0's start
START_SPACING_M = 1.5  # between any two starts
TARGET_OVERLAP = 0.5  # share of a later agent's view samples that earlier agents also saw
LOOK_OFFSET_DEG = (50.0, 75.0)  # view direction from the walking direction, towards the room
_ATTEMPTS = 40
_VIEW_STEP = 5  # frames between the views sampled to measure overlap


@dataclass(frozen=True)
class AgentPath:
    poses: np.ndarray  # [F, 4, 4] camera-to-world in the world frame
    loop_xy: np.ndarray  # [M, 2] the closed loop the agent walks along (for the top view)


@dataclass(frozen=True)
class MotionStats:
    step_cm_mean: float
    step_cm_max: float
    rot_deg_mean: float
    rot_deg_max: float


def motion_stats(poses: np.ndarray) -> MotionStats:
    """Per-frame translation (cm) and rotation (degrees) between consecutive poses [F, 4, 4]."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * 100.0
    rots = np.array([rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(poses[:-1], poses[1:])])
    return MotionStats(float(steps.mean()), float(steps.max()), float(rots.mean()), float(rots.max()))


def yaw_deg(T_wc: np.ndarray) -> float:
    """Heading of the optical axis (camera z) in the world xy plane, degrees."""
    return float(np.degrees(np.arctan2(T_wc[1, 2], T_wc[0, 2])))


def angle_diff_deg(a: float, b: float) -> float:
    return float(abs((a - b + 180.0) % 360.0 - 180.0))


# ----------------------------------------------------------------------------- loops


def _inset(polygon: np.ndarray, d: float) -> np.ndarray:
    """Offset a counter-clockwise polygon [P, 2] inwards by d (mitred corners)."""
    e = np.roll(polygon, -1, axis=0) - polygon
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    n = np.stack([-e[:, 1], e[:, 0]], 1)  # inward (left) normal of edge k -> k+1
    n_prev = np.roll(n, 1, axis=0)
    miter = (n + n_prev) / (1.0 + (n * n_prev).sum(1, keepdims=True))
    return polygon + d * miter


def _chaikin(points: np.ndarray, iterations: int) -> np.ndarray:
    for _ in range(iterations):
        nxt = np.roll(points, -1, axis=0)
        points = np.stack([0.75 * points + 0.25 * nxt, 0.25 * points + 0.75 * nxt], 1).reshape(-1, 2)
    return points


class _Loop:
    """A closed C2 curve p(s) in the xy plane parametrised by arc length s in [0, length)."""

    def __init__(self, points: np.ndarray, heading_sigma_m: float = 0.5):
        closed = np.vstack([points, points[:1]])
        t = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
        chord = CubicSpline(t, closed, bc_type="periodic")
        tt = np.linspace(0.0, t[-1], 4000)
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(chord(tt), axis=0), axis=1))]
        self.length = float(arc[-1])
        # Resample at uniform arc length and refit: the new spline is C2 with unit speed.
        s = np.linspace(0.0, self.length, max(64, int(self.length / 0.05)) + 1)
        xy = chord(np.interp(s, arc, tt))
        xy[-1] = xy[0]
        self._p = CubicSpline(s, xy, bc_type="periodic")
        # Heading: the tangent low-pass filtered along the loop (periodic Gaussian via FFT).
        tangent = self._p(s[:-1], 1)
        ds = s[1] - s[0]
        freq = np.fft.rfftfreq(len(tangent), d=ds)
        gain = np.exp(-0.5 * (2 * np.pi * freq * heading_sigma_m) ** 2)[:, None]
        smooth = np.fft.irfft(np.fft.rfft(tangent, axis=0) * gain, n=len(tangent), axis=0)
        self._t = CubicSpline(s, np.vstack([smooth, smooth[:1]]), bc_type="periodic")
        self.samples = xy  # [M, 2]

    def position(self, s: np.ndarray) -> np.ndarray:  # [F] -> [F, 2]
        return self._p(np.mod(s, self.length))

    def heading(self, s: np.ndarray) -> np.ndarray:  # [F] -> [F] radians, unwrapped
        t = self._t(np.mod(s, self.length))
        return np.unwrap(np.arctan2(t[:, 1], t[:, 0]))


# ----------------------------------------------------------------------------- one agent


@dataclass(frozen=True)
class _Params:
    inset: float
    ccw: bool
    speed: float  # m per frame
    speed_amp: float  # m, amplitude of the arc-length wobble
    look_offset: float  # rad from the walking direction, towards the room
    yaw_amp: float
    pitch0: float
    pitch_amp: float
    roll_amp: float
    height0: float
    height_amp: float
    periods: np.ndarray  # [5] frames: speed, yaw, pitch, roll, height
    phases: np.ndarray  # [5] rad


def _draw_params(rng: np.random.Generator, ccw: bool) -> _Params:
    return _Params(
        inset=rng.uniform(1.15, 1.4),
        ccw=ccw,
        speed=rng.uniform(0.017, 0.022),
        speed_amp=rng.uniform(0.05, 0.12),
        look_offset=np.radians(rng.uniform(LOOK_OFFSET_DEG[0], LOOK_OFFSET_DEG[1])),
        yaw_amp=np.radians(rng.uniform(10.0, 16.0)),
        pitch0=np.radians(rng.uniform(-13.0, -6.0)),
        pitch_amp=np.radians(rng.uniform(3.0, 6.0)),
        roll_amp=np.radians(rng.uniform(0.5, 2.0)),
        height0=rng.uniform(1.3, 1.5),
        height_amp=rng.uniform(0.04, 0.1),
        periods=np.array([rng.uniform(140, 220), rng.uniform(80, 120), rng.uniform(60, 100),
                          rng.uniform(90, 150), rng.uniform(120, 200)]),
        phases=rng.uniform(0, 2 * np.pi, 5),
    )


def _make_loop(scene: Scene, prm: _Params, rng: np.random.Generator) -> _Loop:
    corners = _inset(scene.polygon, prm.inset)
    corners = corners + rng.uniform(-0.12, 0.12, corners.shape)  # before rounding: no wiggles
    return _Loop(_chaikin(corners, 3))


def _poses(loop: _Loop, prm: _Params, s0: float, frames: int, step: int = 1) -> np.ndarray:
    """Poses [ceil(frames / step), 4, 4] of frames 0, step, 2 step, ... of a path."""
    k = np.arange(0, frames, step, dtype=float)
    w = 2 * np.pi / prm.periods
    ph = prm.phases
    direction = 1.0 if prm.ccw else -1.0
    s = s0 + direction * (prm.speed * k + prm.speed_amp * (np.sin(w[0] * k + ph[0]) - np.sin(ph[0])))
    xy = loop.position(s)
    walk = loop.heading(s) + (0.0 if prm.ccw else np.pi)
    # Counter-clockwise walkers have the room on their left, clockwise ones on their right.
    yaw = walk + direction * prm.look_offset + prm.yaw_amp * np.sin(w[1] * k + ph[1])
    pitch = prm.pitch0 + prm.pitch_amp * np.sin(w[2] * k + ph[2])
    roll = prm.roll_amp * np.sin(w[3] * k + ph[3])
    z = prm.height0 + prm.height_amp * np.sin(w[4] * k + ph[4])
    # The rotation of se3.look_at(eye, eye + forward) (zero roll, z up), written out for all
    # frames at once, then rolled about the optical axis.
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    right = np.stack([sy, -cy, np.zeros_like(yaw)], -1)  # [F, 3]
    down = np.stack([sp * cy, sp * sy, -cp], -1)
    forward = np.stack([cp * cy, cp * sy, sp], -1)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    poses = np.zeros((len(k), 4, 4))
    poses[:, :3, 0] = cr * right + sr * down
    poses[:, :3, 1] = -sr * right + cr * down
    poses[:, :3, 2] = forward
    poses[:, :3, 3] = np.stack([xy[:, 0], xy[:, 1], z], -1)
    poses[:, 3, 3] = 1.0
    return poses


def _problems(poses: np.ndarray, scene: Scene, caster: Renderer, rc) -> tuple[list[str], list[str]]:
    """(hard, soft) reasons why a path is unacceptable; hard ones are never allowed."""
    import open3d as o3d

    hard, soft = [], []
    eyes = poses[:, :3, 3]
    clearance = rc.compute_distance(o3d.core.Tensor(eyes.astype(np.float32))).numpy()
    if clearance.min() < MIN_CLEARANCE_M:
        hard.append(f"clearance {clearance.min():.2f} m")
    if not scene.contains(eyes[:, :2]).all():
        hard.append("outside the room")
    if eyes[:, 2].min() < HEIGHT_RANGE_M[0] or eyes[:, 2].max() > HEIGHT_RANGE_M[1]:
        hard.append("height")
    if len(poses) > 1:
        st = motion_stats(poses)
        if st.step_cm_max > MAX_STEP_CM or st.rot_deg_max > MAX_ROT_DEG:
            hard.append(f"max motion {st.step_cm_max:.2f} cm {st.rot_deg_max:.2f} deg")
        if not STEP_CM[0] <= st.step_cm_mean <= STEP_CM[1] or not ROT_DEG[0] <= st.rot_deg_mean <= ROT_DEG[1]:
            soft.append(f"mean motion {st.step_cm_mean:.2f} cm {st.rot_deg_mean:.2f} deg")
    rich = 0
    for T in poses:
        hits = caster.cast(T)
        valid = hits.depth > 0
        if not valid.all() or hits.depth[valid].min() < MIN_DEPTH_M:
            hard.append("too close or a hole in view")
            break
        share = np.bincount(hits.surface.reshape(-1)) / hits.surface.size
        if share.max() > 0.8:
            hard.append("one surface fills the view")
            break
        rich += int((share > 0.03).sum() >= 3 and share.max() < 0.65)
    if rich < 0.9 * len(poses):
        soft.append(f"only {rich}/{len(poses)} views see 3+ surfaces")
    return hard, soft


def plan_paths(scene: Scene, agents: int, frames: int, seed: int) -> list[AgentPath]:
    """Collision-free, smooth, overlapping camera paths [agents] of `frames` poses each."""
    from scipy.spatial import cKDTree

    rc = scene.raycasting_scene()
    caster = Renderer(scene, Camera.for_size(48, 36))
    sampler = Renderer(scene, Camera.for_size(12, 9))
    paths: list[AgentPath] = []
    starts: list[tuple[np.ndarray, float]] = []  # (xy, yaw degrees) of each agent's first frame
    seen = None  # KD-tree of the places earlier agents looked at
    for agent in range(agents):
        rng = np.random.default_rng([seed, 2, agent])
        best = None
        for _attempt in range(_ATTEMPTS):
            prm = _draw_params(rng, ccw=agent % 2 == 0)
            loop = _make_loop(scene, prm, rng)
            prm, s0 = _pick_start(loop, prm, frames, starts, seen, sampler, rng)
            poses = _poses(loop, prm, s0, frames)
            hard, soft = _problems(poses, scene, caster, rc)
            if not hard and (best is None or len(soft) < best[0]):
                best = (len(soft), AgentPath(poses, loop.samples))
            if not hard and not soft:
                break
        if best is None:
            raise CokoError(f"could not plan a valid path for agent {agent} (seed {seed}); last problems: {hard}")
        path = best[1]
        paths.append(path)
        starts.append((path.poses[0, :2, 3], yaw_deg(path.poses[0])))
        points = np.concatenate([_seen_points(sampler, p.poses[::_VIEW_STEP]) for p in paths])
        seen = cKDTree(points)
    return paths


def _seen_points(sampler: Renderer, poses: np.ndarray) -> np.ndarray:
    """World points [M, 3] that a coarse grid of rays from poses [F, 4, 4] hits."""
    pts = sampler.hit_points(poses).reshape(-1, 3)
    return pts[np.isfinite(pts).all(1)]


def _pick_start(loop: _Loop, prm: _Params, frames: int, starts, seen, sampler: Renderer,
                rng: np.random.Generator) -> tuple[_Params, float]:
    """Walking direction and arc length of the first frame. Agent 0 starts anywhere. Later
    agents start with a yaw far from agent 0's first view and far from its start position, and
    among such starts the one whose views overlap closest to TARGET_OVERLAP with what earlier
    agents saw wins."""
    if not starts:
        return prm, float(rng.uniform(0.0, loop.length))
    offsets = np.linspace(0.0, loop.length, 48, endpoint=False) + rng.uniform(0, loop.length / 48)
    best, best_score = (prm, float(offsets[0])), -np.inf
    for ccw in (prm.ccw, not prm.ccw):
        cand = replace(prm, ccw=ccw)
        for s0 in offsets:
            first = _poses(loop, cand, s0, 1)[0]
            sep = angle_diff_deg(yaw_deg(first), starts[0][1])
            far = min(np.linalg.norm(first[:2, 3] - xy) for xy, _ in starts)
            to_first = np.linalg.norm(first[:2, 3] - starts[0][0])
            if sep <= START_YAW_SEPARATION_DEG:
                score = -1000.0 + sep  # only if no start has the yaw separation
            elif to_first <= START_DISTANCE_M or far < START_SPACING_M:
                # Far from agent 0 (the one the others are registered to) first, then from the rest.
                score = -10.0 + 2.0 * min(to_first / START_DISTANCE_M, 1.0) + min(far / START_SPACING_M, 1.0)
            else:
                pts = _seen_points(sampler, _poses(loop, cand, s0, frames, step=_VIEW_STEP))
                overlap = float((seen.query(pts, distance_upper_bound=0.2)[0] < 0.2).mean()) if len(pts) else 0.0
                # Half of what it sees shared with earlier agents (enough to register on), half new.
                score = 1.0 - abs(overlap - TARGET_OVERLAP) + 0.02 * min(far, 3.0)
            if score > best_score:
                best, best_score = (cand, float(s0)), score
    return best
