"""The two overview images of a synthetic dataset (matplotlib's Agg canvas, no pyplot state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cokoslam.synth.scene import Scene

_DPI = 100


def _agent_colour(agent: int):
    from matplotlib import colormaps

    return colormaps["tab10"](agent % 10)


def contact_sheet(out: Path, samples: list[list[tuple[int, np.ndarray, np.ndarray]]]) -> Path:
    """A grid per agent: a row of RGB frames over a row of colourised depth frames.

    samples[agent] = [(frame index, rgb [H, W, 3] uint8, depth [H, W] float metres), ...]
    """
    from matplotlib.figure import Figure

    cols = max(len(s) for s in samples)
    h, w = samples[0][0][1].shape[:2]
    vmax = max(float(np.percentile(d[d > 0], 99)) if (d > 0).any() else 1.0 for s in samples for _, _, d in s)
    cell = 2.4  # inches per image column
    fig = Figure(figsize=(cell * cols + 0.8, len(samples) * 2 * cell * h / w + 0.6), dpi=_DPI)
    fig.suptitle(f"coko synth: RGB and depth (0-{vmax:.1f} m, black = invalid) per agent", fontsize=10)
    axes = fig.subplots(2 * len(samples), cols, squeeze=False)
    for agent, frames in enumerate(samples):
        for c in range(cols):
            ax_rgb, ax_d = axes[2 * agent, c], axes[2 * agent + 1, c]
            for ax in (ax_rgb, ax_d):
                ax.set_xticks([])
                ax.set_yticks([])
            if c >= len(frames):
                ax_rgb.set_axis_off()
                ax_d.set_axis_off()
                continue
            index, rgb, depth = frames[c]
            ax_rgb.imshow(rgb, interpolation="nearest")
            ax_rgb.set_title(f"agent {agent}  frame {index}", fontsize=8, color=_agent_colour(agent))
            shown = np.ma.masked_where(depth <= 0, depth)
            ax_d.imshow(shown, cmap="turbo", vmin=0.0, vmax=vmax, interpolation="nearest")
            ax_d.set_facecolor("black")
            ax_d.set_title(f"depth {index}", fontsize=7)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.01, top=1 - 0.5 / fig.get_figheight(), wspace=0.04, hspace=0.25)
    fig.savefig(out)
    return out


def topview(out: Path, scene: Scene, paths) -> Path:
    """Room outline, furniture footprints and each agent's path with its start and view arrows."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    poly = scene.polygon
    W, D = poly[:, 0].max(), poly[:, 1].max()
    fig = Figure(figsize=(8.5, 8.5 * D / W + 0.6), dpi=_DPI)
    ax = fig.subplots()
    ax.add_patch(Polygon(poly, closed=True, facecolor="#f4f1ea", edgecolor="black", linewidth=2.0))
    for obj in scene.objects:
        ax.add_patch(Polygon(obj.footprint(), closed=True, facecolor="#b9b2a6", edgecolor="#555", linewidth=0.8))
        ax.text(obj.center[0], obj.center[1], obj.name, fontsize=6, ha="center", va="center", color="#333")
    for agent, path in enumerate(paths):
        colour = _agent_colour(agent)
        loop = np.vstack([path.loop_xy, path.loop_xy[:1]])
        ax.plot(loop[:, 0], loop[:, 1], color=colour, linewidth=0.6, linestyle=":", alpha=0.6)
        xyz = path.poses[:, :3, 3]
        ax.plot(xyz[:, 0], xyz[:, 1], color=colour, linewidth=2.0, label=f"agent {agent} ({len(xyz)} frames)")
        ax.plot(*xyz[0, :2], marker="o", markersize=9, color=colour, markeredgecolor="black")
        ax.plot(*xyz[-1, :2], marker="s", markersize=6, color=colour, markeredgecolor="black")
        ax.annotate(f"A{agent}", xyz[0, :2], xytext=(6, 6), textcoords="offset points", fontsize=9, weight="bold")
        idx = np.unique(np.linspace(0, len(xyz) - 1, 8).round().astype(int))
        fwd = path.poses[idx, :2, 2]
        fwd = fwd / np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-9)
        ax.quiver(xyz[idx, 0], xyz[idx, 1], fwd[:, 0], fwd[:, 1], color=colour, angles="xy", scale_units="xy",
                  scale=1.0 / 0.6, width=0.004, headwidth=4)
    ax.set_xlim(-0.3, W + 0.3)
    ax.set_ylim(-0.3, D + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("coko synth: top view (circle = start, square = end, arrows = viewing direction)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    fig.tight_layout()
    fig.savefig(out)
    return out
