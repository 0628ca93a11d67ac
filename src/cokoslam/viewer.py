"""`coko view RUN_DIR`: the merged map and every agent's keyframe trajectory in the browser (viser).

viser is optional (the `[view]` extra) and nothing in the core imports this module. The scene is
read once from the run folder: RUN_DIR/map.ply drawn as Gaussian splats (colour from SH degree 0,
covariance R diag(scale^2) R^T) and RUN_DIR/trajectories/agent_<id>.tum drawn as one coloured
polyline per agent through its keyframe positions. The map's frame is the reference agent's first
camera (OpenCV: y points down), so the viewer's up direction is -y.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cokoslam.errors import BackendUnavailable, CokoError
from cokoslam.gaussians.ply import read_ply
from cokoslam.geometry.se3 import quat_wxyz_to_rotmat

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814
# One colour per agent (RGB 0-255), repeated past ten agents.
AGENT_COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                 (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
_TRAJECTORY_FILE = re.compile(r"^agent_(\d+)\.tum$")


class ViewerError(CokoError):
    """The run folder has nothing the viewer can show."""


@dataclass
class RunScene:
    """What the viewer draws, as plain arrays."""

    centers: np.ndarray  # [N, 3]
    covariances: np.ndarray  # [N, 3, 3]
    rgbs: np.ndarray  # [N, 3] in [0, 1]
    opacities: np.ndarray  # [N, 1] in [0, 1]
    trajectories: dict[int, np.ndarray] = field(default_factory=dict)  # agent -> keyframe positions [K, 3]


def load_run_scene(run_dir: Path | str) -> RunScene:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ViewerError(f"run folder {run_dir} does not exist")
    map_path = run_dir / "map.ply"
    if not map_path.is_file():
        raise ViewerError(f"{map_path} not found: the run has no merged map (did the server finish?)")
    raw = read_ply(map_path)
    quats = raw["quats"].astype(np.float64)
    quats[np.linalg.norm(quats, axis=1) == 0] = (1.0, 0.0, 0.0, 0.0)  # no rotation to normalise: identity
    R = quat_wxyz_to_rotmat(quats)  # [N, 3, 3]
    variances = np.exp(2.0 * raw["log_scales"].astype(np.float64))  # [N, 3]
    covariances = (R * variances[:, None, :]) @ R.transpose(0, 2, 1)
    scene = RunScene(
        centers=raw["means"].astype(np.float32),
        covariances=covariances.astype(np.float32),
        rgbs=np.clip(0.5 + SH_C0 * raw["f_dc"], 0.0, 1.0).astype(np.float32),
        opacities=(1.0 / (1.0 + np.exp(-raw["opacity_logits"].astype(np.float64))))[:, None].astype(np.float32),
    )
    folder = run_dir / "trajectories"
    for path in sorted(folder.glob("agent_*.tum")) if folder.is_dir() else []:
        match = _TRAJECTORY_FILE.match(path.name)
        if match is None:
            continue
        rows = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
        if rows.size and rows.shape[1] != 8:
            raise ViewerError(f"{path}: a TUM trajectory has 8 columns, found {rows.shape[1]}")
        scene.trajectories[int(match.group(1))] = rows[:, 1:4] if rows.size else np.zeros((0, 3))
    return scene


def _import_viser():
    try:
        import viser
    except ImportError:
        raise BackendUnavailable("the viewer needs viser: pip install coko-slam[view]") from None
    return viser


def start_viewer(run_dir: Path | str, host: str = "127.0.0.1", port: int = 8080):
    """Start a viser server showing the run; returns it (call .stop() to end it)."""
    viser = _import_viser()
    scene = load_run_scene(run_dir)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.scene.set_up_direction("-y")
    server.scene.add_gaussian_splats("/map", centers=scene.centers, covariances=scene.covariances,
                                     rgbs=scene.rgbs, opacities=scene.opacities)
    for i, (agent, positions) in enumerate(sorted(scene.trajectories.items())):
        if len(positions) < 2:
            continue
        segments = np.stack([positions[:-1], positions[1:]], axis=1)  # [K-1, 2, 3]
        server.scene.add_line_segments(f"/trajectories/agent_{agent}", points=segments.astype(np.float32),
                                       colors=AGENT_COLOURS[i % len(AGENT_COLOURS)], thickness=4.0, thickness_units="screen")
    # Start above and behind the middle of the map, looking at it. Percentiles ignore stray Gaussians.
    if len(scene.centers):
        low, high = np.percentile(scene.centers, [5, 95], axis=0)
        middle, size = (low + high) / 2, max(float(np.linalg.norm(high - low)), 0.5)
        server.initial_camera.look_at = tuple(middle)
        server.initial_camera.position = tuple(middle + np.array([0.0, -0.6, -1.0]) * size)
        server.initial_camera.up = (0.0, -1.0, 0.0)
    return server


def serve_run(run_dir: Path | str, host: str = "127.0.0.1", port: int = 8080) -> None:
    """Serve the run until Ctrl-C."""
    server = start_viewer(run_dir, host, port)
    log.info("viewer on http://%s:%d (Ctrl-C to stop)", host, server.get_port())
    try:
        server.sleep_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
