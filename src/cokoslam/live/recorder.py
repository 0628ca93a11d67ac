"""One process's Rerun recording: a `.rrd` file in the run folder, and a viewer when one is running.

Every process of a run (the server, each agent) opens its own `LiveRecorder` with the same
recording id (the run id), so a viewer that receives them all, or `rerun` opening all their files,
shows one recording. Nothing here imports `rerun` until a recorder is opened: with the live view
off the package is never loaded.

Logging must never stop or slow the SLAM run: the first error a recorder meets is logged once, as
a warning, and the recorder logs nothing more (`guard`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cokoslam.errors import CokoError

log = logging.getLogger(__name__)

APPLICATION_ID = "coko-slam"
INSTALL_HINT = "pip install coko-slam[live]"

# Entity paths (README "Live view" lists them): the merged frame under world/, one folder per agent.
MAP = "world/map"
LOOPS_ACCEPTED = "world/loops/accepted"
LOOPS_REJECTED = "world/loops/rejected"
SERVER_COUNTS = "server"  # server/submaps, server/loops_accepted, server/loops_rejected, server/map_gaussians
SUBMAPS_TIMELINE = "submaps"  # the server's steps: submaps registered so far
FRAME_TIMELINE = "frame"  # an agent's frame index
ACCEPTED_COLOR = (40, 200, 60)
REJECTED_COLOR = (220, 40, 40)
AGENT_COLORS = ((255, 160, 30), (40, 170, 255), (230, 60, 230), (250, 250, 90))  # trajectories, by agent id (cycled)
COUNT_COLORS = {"submaps": (120, 160, 255), "loops_accepted": ACCEPTED_COLOR, "loops_rejected": REJECTED_COLOR, "map_gaussians": (200, 200, 200)}
LINE_WIDTH_UI = -2.0  # line radii below zero are in UI points: visible at any scene scale


def trajectory_entity(agent_id: int) -> str:
    return f"world/agent_{agent_id}/trajectory"


def keyframe_entity(agent_id: int) -> str:
    return f"agent_{agent_id}/keyframe"


class LiveViewUnavailable(CokoError):
    """The live view is on but the rerun-sdk package cannot be imported."""


def require_rerun():
    """The `rerun` module, or LiveViewUnavailable saying how to install it."""
    try:
        import rerun
    except ImportError as exc:
        raise LiveViewUnavailable(f"live view (live.enabled) needs the rerun-sdk package ({exc}): {INSTALL_HINT}") from None
    return rerun


@dataclass(frozen=True)
class LiveSettings:
    """The live.* keys a recorder uses (defaults: config/schema.py LiveConfig; the factories fill it
    with config.params.from_section)."""

    recording: str  # file name of each process's .rrd
    viewer: str  # "none" | "spawn" | "web"
    port: int  # the viewer's gRPC port
    web_port: int  # web viewer (viewer = web)
    map_points: int  # at most this many Gaussians drawn in world/map
    thumbnail_width: int  # keyframe thumbnails, pixels


@dataclass
class ServerSnapshot:
    """What the server shows at one step, in the merged frame (numpy only: built by the server)."""

    step: int  # submaps registered so far
    agents: list[int]  # every agent that has sent a submap (one thumbnail view each in the layout)
    map_positions: np.ndarray  # [N, 3] float32, N <= live.map_points
    map_colors: np.ndarray  # [N, 3] uint8
    map_radii: np.ndarray  # [N] float32, metres
    map_gaussians: int  # Gaussians in the merged map before the cap
    trajectories: dict[int, np.ndarray]  # agent -> [K, 3] keyframe positions in frame order
    loops_accepted: list[np.ndarray] = field(default_factory=list)  # [2, 3] anchor to anchor
    loops_rejected: list[np.ndarray] = field(default_factory=list)
    n_loops_accepted: int = 0  # every loop record, also those with an end outside the merged frame
    n_loops_rejected: int = 0


def thumbnail(rgb: np.ndarray, width: int) -> np.ndarray:
    """`rgb` [H, W, 3] uint8 scaled to `width` pixels (aspect kept) by nearest-pixel sampling."""
    h, w = rgb.shape[:2]
    if w <= width:
        return np.ascontiguousarray(rgb)
    height = max(1, round(h * width / w))
    rows = (np.arange(height) * h) // height
    cols = (np.arange(width) * w) // width
    return np.ascontiguousarray(rgb[rows][:, cols])


class LiveRecorder:
    """A Rerun recording stream writing `path` (and streaming to `viewer_url` when given)."""

    def __init__(self, path: Path, recording_id: str, viewer_url: str | None = None, thumbnail_width: int = 80,
                 blueprint: bool = False) -> None:
        """`blueprint`: send the default layout (the server does; a viewer keeps one per application)."""
        rr = require_rerun()
        self._rr = rr
        self.path = Path(path)
        self.thumbnail_width = thumbnail_width
        self.failed = False
        self._trajectory_agents: set[int] = set()
        self._layout_agents: list[int] | None = None  # the agents of the layout sent last (server), None: none sent
        self._server_styles_logged = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        sinks = [rr.FileSink(str(self.path))]
        if viewer_url is not None:
            sinks.append(rr.GrpcSink(viewer_url))
        self.stream.set_sinks(*sinks)
        if blueprint:
            self.guard("the layout", lambda: self._send_layout([]))

    def guard(self, what: str, fn: Callable[[], None]) -> None:
        """Run `fn` (logging calls); the first error turns this recorder off, with one warning."""
        if self.failed:
            return
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - the live view must never stop the run
            self.failed = True
            log.warning("live view: %s failed (%s: %s); nothing more goes to %s in this run", what, type(exc).__name__, exc, self.path)

    def log_keyframe(self, agent_id: int, frame_index: int, rgb: np.ndarray) -> None:
        """The agent's keyframe image as a thumbnail at `frame_index` on the frame timeline."""
        def log_it() -> None:
            self.stream.set_time(FRAME_TIMELINE, sequence=int(frame_index))
            self.stream.log(keyframe_entity(agent_id), self._rr.Image(thumbnail(rgb, self.thumbnail_width)))

        self.guard("a keyframe thumbnail", log_it)

    def log_server(self, snap: ServerSnapshot) -> None:
        """The map, the merged agents' trajectories, the loops and the counts at `snap.step`."""
        self.guard("the server's state", lambda: self._log_server(snap))

    def _send_layout(self, agents: list[int]) -> None:
        """The default layout for these agents; it replaces the viewer's unless the user edited it."""
        self._rr.send_blueprint(default_blueprint(agents), make_active=False, make_default=True, recording=self.stream)
        self._layout_agents = list(agents)

    def _log_server(self, snap: ServerSnapshot) -> None:
        rr, s = self._rr, self.stream
        if self._layout_agents is not None and snap.agents != self._layout_agents:
            self._send_layout(snap.agents)
        if not self._server_styles_logged:
            # The merged frame is the reference agent's first camera: x right, y down, z forward.
            s.log("world", rr.ViewCoordinates.RDF, static=True)
            for name, color in COUNT_COLORS.items():
                s.log(f"{SERVER_COUNTS}/{name}", rr.SeriesLines(colors=[color], names=[name.replace("_", " ")]), static=True)
            self._server_styles_logged = True
        s.set_time(SUBMAPS_TIMELINE, sequence=int(snap.step))
        s.log(MAP, rr.Points3D(snap.map_positions, colors=snap.map_colors, radii=snap.map_radii))
        for agent_id, positions in sorted(snap.trajectories.items()):
            color = AGENT_COLORS[agent_id % len(AGENT_COLORS)]
            s.log(trajectory_entity(agent_id), rr.LineStrips3D([positions], colors=[color], radii=LINE_WIDTH_UI))
        for agent_id in sorted(self._trajectory_agents - set(snap.trajectories)):  # no longer in the merged frame
            s.log(trajectory_entity(agent_id), rr.Clear(recursive=False))
        self._trajectory_agents = set(snap.trajectories)
        s.log(LOOPS_ACCEPTED, rr.LineStrips3D(snap.loops_accepted, colors=[ACCEPTED_COLOR], radii=LINE_WIDTH_UI))
        s.log(LOOPS_REJECTED, rr.LineStrips3D(snap.loops_rejected, colors=[REJECTED_COLOR], radii=LINE_WIDTH_UI))
        counts = {"submaps": snap.step, "loops_accepted": snap.n_loops_accepted, "loops_rejected": snap.n_loops_rejected,
                  "map_gaussians": snap.map_gaussians}
        for name, value in counts.items():
            s.log(f"{SERVER_COUNTS}/{name}", rr.Scalars(float(value)))

    def close(self) -> None:
        """Flush and close the sinks (the file gets its footer), also after an error turned logging off."""
        try:
            self.stream.flush(timeout_sec=10.0)
            self.stream.disconnect()
        except Exception as exc:  # noqa: BLE001 - the live view must never stop the run
            log.warning("live view: closing %s failed (%s: %s)", self.path, type(exc).__name__, exc)


def default_blueprint(agents: list[int]):
    """The viewer's layout: the merged map in 3D, beside it each agent's keyframe thumbnail and the
    server's counts, on the wall-clock timeline that the server's steps and the agents' frames share."""
    import rerun.blueprint as rrb

    counts = f"/{SERVER_COUNTS}"
    side = [*(rrb.Spatial2DView(name=f"agent {a} keyframe", origin=f"/agent_{a}") for a in agents),
            rrb.TimeSeriesView(name="submaps and loops", origin=counts, contents=[f"+ {counts}/**", f"- {counts}/map_gaussians"]),
            rrb.TimeSeriesView(name="Gaussians in the merged map", origin=f"{counts}/map_gaussians")]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(name="merged map", origin="/world"), rrb.Vertical(*side), column_shares=[3, 1]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"), rrb.TimePanel(state="collapsed", timeline="log_time"))
