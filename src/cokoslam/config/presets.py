"""Named sets of overrides applied on top of any config (`--preset NAME`), before `--set`.

`magic` reproduces MAGiC-SLAM's choices (reference-code-facts.md; paper §4): a keyframe every 5th
frame and a new submap every 50, point-cloud transmission, no compaction, loops from one descriptor
per submap (nearest neighbour, squared distance < 0.35 between unit vectors, i.e. cosine > 0.825), ICP-only registration
initialised from the agents' own odometry frames (it assumes the agents share an origin, which
they do not here), and a non-robust pose graph. It exists to show, side by side, what happens
without initial poses.
"""

from __future__ import annotations

from cokoslam.errors import ConfigError

PRESETS: dict[str, tuple[str, ...]] = {
    "magic": (
        "keyframing.mode=every_n",
        "keyframing.every_n=5",
        "keyframing.new_submap_every=50",
        "agent.transmission=pcd",
        "compaction.enabled=false",
        "server.loop_rule=nearest",
        "server.loop_nearest_min_cos=0.825",
        "registration.method=icp_from_odometry",
        "registration.color_check=false",
        "registration.polish_iterations=0",
        "registration.icp_iterations=500",  # its code's ICPConvergenceCriteria (the synthetic config caps 50)
        "pose_graph.robust_kernel=none",
    ),
}


def preset_overrides(name: str | None) -> list[str]:
    """The `--set` strings of preset `name` (none for None)."""
    if name is None:
        return []
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (known: {', '.join(sorted(PRESETS))})")
    return list(PRESETS[name])
