"""Evaluation plots (PNG, matplotlib's Agg canvas via `Figure`, no pyplot state).

Each function takes the data it draws explicitly plus an output path and returns that path, so
that a run's evaluation, an ablation or a notebook can reuse them without a run folder.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_DPI = 110


@dataclass(frozen=True)
class RenderSample:
    """One view for `render_vs_gt`: the map's rendering and the dataset's images of the same frame."""

    title: str
    render_rgb: np.ndarray  # [H, W, 3] float in [0, 1]
    gt_rgb: np.ndarray  # [H, W, 3] float in [0, 1] (or uint8)
    render_depth: np.ndarray  # [H, W] metres
    gt_depth: np.ndarray  # [H, W] metres, 0 = invalid


def _agent_colour(agent: int):
    from matplotlib import colormaps

    return colormaps["tab10"](agent % 10)


def topview_plane(points: np.ndarray) -> np.ndarray:
    """[2, 3] orthonormal axes of the plane the trajectories spread over most (PCA).

    The merged frame is the reference agent's first camera frame, whose axes need not be level;
    the two principal axes of all positions are a top view for agents moving over a floor, in
    any frame. Signs are fixed (largest component positive) so the same data gives the same plot."""
    centred = points - points.mean(0)
    if len(points) < 3 or np.linalg.matrix_rank(centred, tol=1e-9) < 2:
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera x (right) and z (forward)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axes = vt[:2].copy()
    for row in axes:
        if row[np.argmax(np.abs(row))] < 0:
            row *= -1
    return axes


def trajectories_topview(
    out: Path,
    estimated: Mapping[int, np.ndarray],  # {agent: [K, 3] keyframe positions, merged frame}
    ground_truth: Mapping[int, np.ndarray] | None = None,  # {agent: [K, 3]} same frame
    loop_edges: Sequence[tuple[np.ndarray, np.ndarray]] = (),  # accepted loops: ([3], [3]) anchor positions
    title: str = "merged keyframe trajectories",
    plane: np.ndarray | None = None,  # [2, 3] projection axes; default `topview_plane`
) -> Path:
    """Estimated trajectories (solid, one colour per agent) over ground truth (dashed), equal aspect,
    with a thin line between the submap anchors of each accepted loop."""
    from matplotlib.figure import Figure

    ground_truth = ground_truth or {}
    clouds = [np.asarray(p, float).reshape(-1, 3) for p in [*estimated.values(), *ground_truth.values()]]
    everything = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    axes_3d = topview_plane(everything) if plane is None else np.asarray(plane, float)
    fig = Figure(figsize=(6.4, 5.6), dpi=_DPI)
    ax = fig.subplots()
    for i, (a, b) in enumerate(loop_edges):
        pa, pb = axes_3d @ np.asarray(a, float), axes_3d @ np.asarray(b, float)
        ax.plot([pa[0], pb[0]], [pa[1], pb[1]], color="0.45", lw=0.8, zorder=1, label="accepted loop" if i == 0 else None)
    for agent in sorted(set(estimated) | set(ground_truth)):
        colour = _agent_colour(agent)
        if agent in ground_truth and len(ground_truth[agent]):
            g = np.asarray(ground_truth[agent], float) @ axes_3d.T
            ax.plot(g[:, 0], g[:, 1], "--", color=colour, lw=1.0, alpha=0.8, zorder=2, label=f"agent {agent} GT")
        if agent in estimated and len(estimated[agent]):
            e = np.asarray(estimated[agent], float) @ axes_3d.T
            ax.plot(e[:, 0], e[:, 1], "-", color=colour, lw=1.6, zorder=3, label=f"agent {agent}")
            ax.plot(e[0, 0], e[0, 1], "o", color=colour, ms=5, zorder=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("m (principal axis 1)")
    ax.set_ylabel("m (principal axis 2)")
    ax.set_title(title, fontsize=8)
    ax.grid(True, lw=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def render_vs_gt(out: Path, samples: Sequence[RenderSample]) -> Path:
    """One row per view: rendered RGB, GT RGB, rendered depth, GT depth (one depth colour scale)."""
    from matplotlib.figure import Figure

    if not samples:
        raise ValueError("render_vs_gt needs at least one sample")
    depths = [d for s in samples for d in (s.gt_depth, s.render_depth)]
    valid = np.concatenate([d[d > 0].ravel() for d in depths])
    vmax = float(np.percentile(valid, 99)) if valid.size else 1.0
    h, w = samples[0].gt_rgb.shape[:2]
    cell = 2.2
    fig = Figure(figsize=(4 * cell, len(samples) * cell * h / w + 0.5), dpi=_DPI)
    axes = fig.subplots(len(samples), 4, squeeze=False)
    headers = ("merged map", "ground truth", f"map depth (0-{vmax:.1f} m)", "GT depth")
    for row, s in zip(axes, samples):
        images = (np.clip(s.render_rgb, 0, 1), s.gt_rgb, s.render_depth, np.ma.masked_where(s.gt_depth <= 0, s.gt_depth))
        for c, (ax, image) in enumerate(zip(row, images)):
            if c < 2:
                ax.imshow(image, interpolation="nearest")
            else:
                ax.imshow(image, cmap="turbo", vmin=0.0, vmax=vmax, interpolation="nearest")
                ax.set_facecolor("black")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{headers[c]}\n{s.title}" if c == 0 else headers[c], fontsize=7)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def bytes_per_agent(out: Path, bytes_by_kind: Mapping[int, Mapping[str, int]], title: str = "sent per agent") -> Path:
    """Stacked bars of MB (1e6 bytes) sent per agent, one segment per message kind."""
    from matplotlib.figure import Figure

    agents = sorted(bytes_by_kind)
    kinds = sorted({k for a in agents for k in bytes_by_kind[a]}, key=lambda k: (k != "submap", k))
    fig = Figure(figsize=(max(3.5, 1.1 * len(agents) + 2.0), 3.6), dpi=_DPI)
    ax = fig.subplots()
    x = np.arange(len(agents))
    bottom = np.zeros(len(agents))
    for i, kind in enumerate(kinds):
        mb = np.array([bytes_by_kind[a].get(kind, 0) / 1e6 for a in agents])
        ax.bar(x, mb, bottom=bottom, width=0.6, label=kind, color=_agent_colour(i))
        bottom += mb
    for xi, total in zip(x, bottom):
        ax.text(xi, total, f"{total:.2f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [f"agent {a}" for a in agents])
    ax.set_ylabel("MB sent")
    ax.set_title(title, fontsize=9)
    if kinds:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)
