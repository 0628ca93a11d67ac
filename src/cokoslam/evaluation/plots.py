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
MAP_BACKGROUND_POINTS = 50_000  # at most this many Gaussians drawn under the trajectories: the rooms show, the file stays small


@dataclass(frozen=True)
class RenderSample:
    """One view for `render_vs_gt`: the map's rendering and the dataset's images of the same frame."""

    title: str
    render_rgb: np.ndarray  # [H, W, 3] float in [0, 1]
    gt_rgb: np.ndarray  # [H, W, 3] float in [0, 1] (or uint8)
    render_depth: np.ndarray  # [H, W] metres
    gt_depth: np.ndarray  # [H, W] metres, 0 = invalid


@dataclass(frozen=True)
class MapPoints:
    """The merged map's Gaussians as coloured points, the background of `trajectories_topview`."""

    means: np.ndarray  # [N, 3] merged frame, metres
    rgb: np.ndarray  # [N, 3] in [0, 1]
    opacity: np.ndarray  # [N] in [0, 1]

    @classmethod
    def from_raw(cls, raw: Mapping[str, np.ndarray]) -> MapPoints:
        """From raw Gaussian parameters (`gaussians.ply.read_ply`): RGB = 0.5 + SH_C0 * f_dc
        (clipped), opacity = sigmoid(logit), as the renderer sees them."""
        from cokoslam.gaussians.model import SH_C0

        means = np.asarray(raw["means"], float).reshape(-1, 3)
        rgb = np.clip(0.5 + SH_C0 * np.asarray(raw["f_dc"], float).reshape(-1, 3), 0.0, 1.0)
        opacity = 1.0 / (1.0 + np.exp(-np.asarray(raw["opacity_logits"], float).reshape(-1)))
        return cls(means, rgb, opacity)

    def drawn(self, max_points: int = MAP_BACKGROUND_POINTS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(means [M, 3], rgb [M, 3]) of the mostly opaque Gaussians (opacity > 0.5: faint ones
        are floaters or fringes, not surfaces), a fixed-seed random subset of at most max_points."""
        keep = np.flatnonzero(self.opacity > 0.5)
        if len(keep) > max_points:
            keep = np.sort(np.random.default_rng(seed).choice(keep, max_points, replace=False))
        return self.means[keep], self.rgb[keep]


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
    plane: np.ndarray | None = None,  # [2, 3] projection axes; default `topview_plane` of the trajectories
    background: MapPoints | None = None,  # the merged map (same frame), drawn under the trajectories
) -> Path:
    """Estimated trajectories (solid, one colour per agent) over ground truth (dashed), equal aspect,
    with a thin line between the submap anchors of each accepted loop, optionally over the merged
    map's Gaussians projected on the same plane (small points in their own colour)."""
    from matplotlib.figure import Figure

    ground_truth = ground_truth or {}
    clouds = [np.asarray(p, float).reshape(-1, 3) for p in [*estimated.values(), *ground_truth.values()]]
    everything = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    # The plane comes from the trajectories only: the map's own spread says nothing about where the floor is.
    axes_3d = topview_plane(everything) if plane is None else np.asarray(plane, float)
    fig = Figure(figsize=(6.4, 5.6), dpi=_DPI)
    ax = fig.subplots()
    map_2d = np.zeros((0, 2))
    if background is not None:
        means, rgb = background.drawn()
        map_2d = means @ axes_3d.T
        if len(map_2d):
            ax.scatter(map_2d[:, 0], map_2d[:, 1], s=1.0, c=rgb, alpha=0.45, linewidths=0, zorder=0, rasterized=True,
                       label=f"merged map ({len(map_2d):,} of {len(background.means):,} Gaussians)")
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
    if len(map_2d):
        # Limits: the trajectories and the bulk of the map; a few stray Gaussians far out would shrink everything else.
        lo, hi = np.percentile(map_2d, 0.5, axis=0), np.percentile(map_2d, 99.5, axis=0)
        if len(everything):
            traj_2d = everything @ axes_3d.T
            lo, hi = np.minimum(lo, traj_2d.min(0)), np.maximum(hi, traj_2d.max(0))
        margin = 0.05 * float(max(hi - lo)) + 1e-3
        ax.set_xlim(lo[0] - margin, hi[0] + margin)
        ax.set_ylim(lo[1] - margin, hi[1] + margin)
    # Equal aspect: with fixed limits the axes box takes the map's shape, else the limits stretch.
    ax.set_aspect("equal", adjustable="box" if len(map_2d) else "datalim")
    ax.set_xlabel("m (principal axis 1)")
    ax.set_ylabel("m (principal axis 2)")
    ax.set_title(title, fontsize=8)
    ax.grid(True, lw=0.3)
    if ax.get_legend_handles_labels()[0]:
        # Over a map, 'best' is slow (it tests every point) and would still hide part of the rooms: put it below.
        if len(map_2d):
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncols=3, markerscale=6, frameon=False)
        else:
            ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out, bbox_inches="tight", pad_inches=0.1)  # "tight": tight_layout leaves a legend below the axes cut off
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
    """Stacked bars of MB (1e6 bytes) sent per agent, one segment per message kind, the total on top."""
    from matplotlib.figure import Figure

    agents = sorted(bytes_by_kind)
    kinds = sorted({k for a in agents for k in bytes_by_kind[a]}, key=lambda k: (k != "submap", k))
    fig = Figure(figsize=(max(3.5, 1.1 * len(agents) + 2.0) + 1.4, 3.6), dpi=_DPI)
    ax = fig.subplots()
    x = np.arange(len(agents))
    bottom = np.zeros(len(agents))
    for i, kind in enumerate(kinds):
        mb = np.array([bytes_by_kind[a].get(kind, 0) / 1e6 for a in agents])
        total = mb.sum()
        size = f"{total:.2f} MB" if total >= 0.01 else f"{1e3 * total:.1f} kB"  # heartbeats and "done" are small
        ax.bar(x, mb, bottom=bottom, width=0.6, label=f"{kind} ({size})", color=_agent_colour(i))
        bottom += mb
    for xi, total in zip(x, bottom):
        ax.text(xi, total, f"{total:.2f} MB", ha="center", va="bottom", fontsize=7)
    ax.set_ylim(0, 1.12 * max(float(bottom.max()) if len(bottom) else 0.0, 1e-3))  # room for the totals
    ax.set_xticks(x, [f"agent {a}" for a in agents])
    ax.set_ylabel("MB sent")
    ax.set_title(title, fontsize=9)
    if kinds:
        # Beside the bars, not over them: the small kinds (heartbeat, done) would hide under it.
        ax.legend(fontsize=7, title="kind (all agents)", title_fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                  frameon=False)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def keyframe_timeline(
    out: Path,
    timelines: Mapping[int, Sequence[tuple[int, int, str]]],  # {agent: [(frame index, submap id, decision)]}
    frames: Mapping[int, int] | None = None,  # {agent: frames it processed}; default: last keyframe + 1
    title: str = "keyframes per agent",
) -> Path:
    """One row per agent over its frames 0..frames-1: a tick per keyframe, coloured by submap (the
    agent's colour alternating with a darker shade, so that submap boundaries show), a taller,
    thicker tick where the keyframe starts a new submap (decision "new_submap"); the row label
    counts the keyframes and submaps. Raises ValueError without agents: there is no row to draw."""
    from matplotlib.colors import to_rgb
    from matplotlib.figure import Figure

    if not timelines:
        raise ValueError("keyframe_timeline needs at least one agent")
    frames = frames or {}
    agents = sorted(timelines)
    fig = Figure(figsize=(8.0, 1.2 + 0.55 * len(agents)), dpi=_DPI)
    ax = fig.subplots()
    x_max = 1
    labels = []
    for row, agent in enumerate(agents):
        y = len(agents) - 1 - row  # agent 0 on top
        entries = sorted((int(f), int(s), str(d)) for f, s, d in timelines[agent])
        last = entries[-1][0] + 1 if entries else 1
        n_frames = max(int(frames.get(agent) or 0), last)
        x_max = max(x_max, n_frames)
        ax.plot([0, n_frames - 1], [y, y], color="0.8", lw=1.0, zorder=1)  # the agent's frames, keyframe or not
        submaps = sorted({s for _, s, _ in entries})
        rank = {s: i for i, s in enumerate(submaps)}  # alternate by position: submap ids may skip
        base = np.array(to_rgb(_agent_colour(agent)))
        shades = (base, 0.55 * base)
        if entries:
            new = np.array([d == "new_submap" for _, _, d in entries])
            half = np.where(new, 0.4, 0.22)
            ax.vlines([f for f, _, _ in entries], y - half, y + half, colors=[shades[rank[s] % 2] for _, s, _ in entries],
                      linewidths=np.where(new, 2.2, 1.2), zorder=2)
        labels.append(f"agent {agent}: {len(entries)} KF, {len(submaps)} submaps")
    ax.set_yticks(np.arange(len(agents))[::-1], labels, fontsize=8)
    ax.set_ylim(-0.6, len(agents) - 0.4)
    ax.set_xlim(-0.01 * x_max - 0.5, 1.01 * x_max - 0.5)
    ax.set_xlabel("frame index (after the dataset stride)")
    ax.set_title(f"{title} (tall tick: new submap; the shade changes with each submap)", fontsize=8)
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)
    ax.tick_params(axis="y", length=0)
    ax.grid(True, axis="x", lw=0.3)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


_MODE_COLOURS = {"pcd": "tab:blue", "rd": "tab:orange", "cd": "tab:green"}


def ablation_bytes_vs_psnr(out: Path, records: Sequence[Mapping], magic_mb: float | None = None) -> Path:
    """The ablation grid as one picture: MB sent by each cell (log x) against its merged map's PSNR,
    at the held-out views (filled markers) and at its keyframes (open), one colour per mode, the
    marker's shape for keyframing x compaction, each labelled; a vertical line at the MAGiC-like
    cell's content counted as MAGiC-SLAM's code sends it (`magic_mb`), where given."""
    from matplotlib.figure import Figure

    shapes = {(True, True): "o", (True, False): "s", (False, True): "^", (False, False): "D"}
    fig = Figure(figsize=(7.2, 4.4), dpi=_DPI)
    ax = fig.subplots()
    for r in records:
        mb = sum(r["bytes_per_agent"].values()) / 1e6
        colour, shape = _MODE_COLOURS.get(r["mode"], "tab:gray"), shapes[(bool(r["keyframing"]), bool(r["compaction"]))]
        name = f"{r['mode']} {'+K' if r['keyframing'] else '-K'} {'+C' if r['compaction'] else '-C'}"
        if r.get("psnr_held_out") is not None:
            ax.scatter([mb], [r["psnr_held_out"]], color=colour, marker=shape, s=42, zorder=3)
            ax.annotate(name, (mb, r["psnr_held_out"]), textcoords="offset points", xytext=(5, -3), fontsize=7)
        if r.get("psnr") is not None:
            ax.scatter([mb], [r["psnr"]], facecolors="none", edgecolors=colour, marker=shape, s=42, zorder=3)
            ax.plot([mb, mb], [r["psnr"], r.get("psnr_held_out") or r["psnr"]], color=colour, lw=0.5, alpha=0.5)
    if magic_mb:
        ax.axvline(magic_mb, color="k", lw=0.8, ls="--")
        ax.annotate(f"MAGiC-SLAM's code,\npcd -K -C\n({magic_mb:.1f} MB)", (magic_mb, 0.98), xycoords=("data", "axes fraction"),
                    xytext=(-4, 0), textcoords="offset points", ha="right", va="top", fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("MB sent (both agents, all messages)")
    ax.set_ylabel("merged map PSNR [dB]")
    ax.set_title("ablation: filled = held-out views (ground-truth poses), open = keyframes", fontsize=9)
    handles = [ax.scatter([], [], color=c, marker="o", label=m) for m, c in _MODE_COLOURS.items()]
    handles += [ax.scatter([], [], color="gray", marker=s, label=f"{'+K' if k else '-K'} {'+C' if c else '-C'}") for (k, c), s in shapes.items()]
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)
