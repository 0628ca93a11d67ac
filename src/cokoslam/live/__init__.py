"""The live view of a run in Rerun (the optional [live] extra): what the server and the agents log
while they run, to a `.rrd` file each and to a viewer when one is up.

Entity paths (the merged frame is the reference agent's, as in server/pipeline.py):
  world/map                    Points3D: Gaussian means of the merged map (colours, radii from the
                               scales), at most live.map_points; coarse while submaps arrive, the
                               refined map.ply at the end
  world/agent_<i>/trajectory   LineStrips3D: agent i's keyframe positions, merged frame
  world/loops/accepted         LineStrips3D: anchor to anchor of every accepted loop (green)
  world/loops/rejected         ... of every rejected one (red)
  server/submaps, server/loops_accepted, server/loops_rejected, server/map_gaussians   Scalars
  agent_<i>/keyframe           Image: a thumbnail of each keyframe (agent i's own process)
Timelines: `submaps` (the server's steps, one per registered submap), `frame` (an agent's frame
index) and Rerun's own `log_time`, which the default layout shows.

Layer: imports numpy and the bottom layer only (rerun lazily, when a recorder is opened).
"""

from cokoslam.live.recorder import (
    APPLICATION_ID,
    INSTALL_HINT,
    LiveRecorder,
    LiveSettings,
    LiveViewUnavailable,
    ServerSnapshot,
    keyframe_entity,
    require_rerun,
    thumbnail,
    trajectory_entity,
)
from cokoslam.live.viewer import ensure_viewer, viewer_is_up, viewer_url

__all__ = ["APPLICATION_ID", "INSTALL_HINT", "LiveRecorder", "LiveSettings", "LiveViewUnavailable", "ServerSnapshot", "ensure_viewer",
           "keyframe_entity", "require_rerun", "thumbnail", "trajectory_entity", "viewer_is_up", "viewer_url"]
