"""Tables of a run's metrics (metrics.json from `evaluate_run`): RUN/report.md and a terminal table.

Both read only the metrics dict, never the run's data, so a saved metrics.json can be re-tabled
without recomputing anything. Plain text (rich belongs to cli/).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


# One line under each plot in report.md, by file stem (plots written by run_eval._write_plots).
PLOT_CAPTIONS = {
    "trajectories_topview": "Top view of the merged keyframe trajectories (solid) and ground truth (dashed) over the merged "
                            "map's Gaussians; grey lines join the submaps of accepted loops.",
    "keyframe_timeline": "Keyframes of each agent over its frames: the shade changes with each submap, a tall tick starts a "
                         "new submap.",
    "render_vs_gt": "The merged map rendered at a few merged keyframes beside the dataset's RGB and depth of the same frame.",
    "bytes_per_agent": "MB each agent sent, stacked by message kind.",
}


def _num(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def agent_rows(metrics: dict) -> tuple[list[str], list[list[str]]]:
    """Per-agent table (the paper's keyframes / MB per agent), with an 'all' row of sums.

    The ATE columns: the merged frame first (the server's corrected keyframe poses of all merged
    agents against ground truth in the reference agent's frame, with one rigid alignment shared by
    all agents, and with none), then each agent's own trajectory (every frame, its own frame, its
    own alignment)."""
    headers = ["agent", "frames", "keyframes", "submaps", "Gaussians sent", "MB sent", "ATE merged [cm]",
               "ATE merged, unaligned [cm]", "ATE own frame [cm]", "merged"]
    reference = metrics.get("merge", {}).get("reference_agent")
    kf = metrics.get("merge", {}).get("keyframe_ate") or {}
    merged_ate, merged_raw = kf.get("per_agent_cm") or {}, kf.get("per_agent_unaligned_cm") or {}
    rows = []
    agents = metrics.get("agents", {})
    for key in sorted(agents, key=int):
        a = agents[key]
        name = f"{key} (ref)" if reference is not None and int(key) == int(reference) else key
        rows.append([
            name, _num(a.get("frames")), _num(a.get("keyframes")), _num(a.get("submaps")), _num(a.get("gaussians_sent")),
            _num(a.get("bytes_sent", 0) / 1e6), _num(merged_ate.get(key)), _num(merged_raw.get(key)), _num(a.get("ate_rmse_cm")),
            _num(bool(a.get("merged", False))),
        ])
    if len(agents) > 1:
        total = lambda k: sum(int(a.get(k) or 0) for a in agents.values())  # noqa: E731
        rows.append(["all", _num(total("frames")), _num(total("keyframes")), _num(total("submaps")),
                     _num(total("gaussians_sent")), _num(total("bytes_sent") / 1e6), _num(kf.get("rmse_cm")),
                     _num(kf.get("rmse_cm_unaligned")), "", ""])
    return headers, rows


def render_rows(metrics: dict) -> tuple[list[str], list[list[str]]]:
    """Rendering quality: the merged map at held-out test views (ground-truth poses), at the merged
    keyframes and at the non-keyframe frames (tracked poses), vs the agents' own submaps."""
    headers = ["map", "PSNR [dB]", "SSIM", "MS-SSIM", "LPIPS", "depth L1 [cm]", "views"]
    render = metrics.get("render", {})
    rows = []
    for label, key in (("merged map (novel: held-out views, GT poses)", "held_out"), ("merged map (train: keyframes)", "train"),
                       ("merged map (non-keyframe frames, tracked poses)", "non_keyframes"),
                       ("agents' submaps (train)", "agents_submaps")):
        r = render.get(key)
        if r is None:
            continue
        if key == "agents_submaps" and r.get("agents") is not None:
            label = f"agents' submaps (train, agents {', '.join(str(a) for a in r['agents'])})"
        views = r.get("views")
        if r.get("view_stride", 1) > 1:
            views = f"{views} of {r.get('keyframes', r.get('frames', r.get('test_views')))} (1 in {r['view_stride']})"
        rows.append([label, _num(r.get("psnr")), _num(r.get("ssim"), 3), _num(r.get("ms_ssim"), 3), _num(r.get("lpips"), 3),
                     _num(r.get("depth_l1_cm")), _num(views)])
    return headers, rows


def rpe_rows(metrics: dict) -> tuple[list[str], list[list[str]]]:
    headers = ["agent", "RPE trans [cm]", "RPE rot [deg]", "keyframe ATE [cm]"]
    merge = metrics.get("merge", {})
    per_agent = (merge.get("keyframe_ate") or {}).get("per_agent_cm", {})
    rows = [[a, _num(e.get("trans_cm")), _num(e.get("rot_deg")), _num(per_agent.get(a))]
            for a, e in sorted(merge.get("relative_pose_error", {}).items(), key=lambda kv: int(kv[0]))]
    return headers, rows


def bytes_rows(metrics: dict) -> tuple[list[str], list[list[str]]]:
    """Our bytes beside MAGiC-SLAM's for the same submaps, counted as its release code sends them
    (metrics bytes.magic_equivalent, `evaluation.magic_bytes`); no rows when the metrics lack it."""
    headers = ["agent", "MB sent (all messages)", "MB submaps", "MB as MAGiC-SLAM's code sends them", "sent / MAGiC"]
    magic = (metrics.get("bytes") or {}).get("magic_equivalent") or {}
    agents = metrics.get("agents", {})
    rows = []
    for key in sorted(magic.get("agents", {}), key=int):
        a, m = agents.get(key, {}), magic["agents"][key]
        sent, submaps = a.get("bytes_sent"), m.get("ours_submap_bytes")
        rows.append([key, _num(None if sent is None else sent / 1e6), _num(None if submaps is None else submaps / 1e6),
                     _num(m["bytes"] / 1e6), f"{sent / m['bytes']:.1%}" if sent is not None and m["bytes"] else "-"])
    if len(rows) > 1:
        sent = sum(int(agents.get(k, {}).get("bytes_sent") or 0) for k in magic["agents"])
        total = int(magic.get("total") or 0)
        rows.append(["all", _num(sent / 1e6), "", _num(total / 1e6), f"{sent / total:.1%}" if total else "-"])
    return headers, rows


def magic_submap_rows(metrics: dict) -> tuple[list[str], list[list[str]]]:
    """Per submap: Gaussians, our stored bytes, MAGiC-SLAM's torch.save bytes of the same content,
    its fields' shares and the dominant one (from metrics bytes.magic_equivalent)."""
    headers = ["agent", "submap", "frames", "KF", "Gaussians", "anchor points", "Adam", "ours [MB]", "MAGiC code [MB]",
               "ours / MAGiC", "MAGiC: Gaussians / train state / Adam / poses / point cloud [MB]", "dominant"]
    magic = (metrics.get("bytes") or {}).get("magic_equivalent") or {}
    mb = lambda b: "-" if b is None else f"{b / 1e6:.2f}"  # noqa: E731
    rows = []
    for key in sorted(magic.get("agents", {}), key=int):
        for r in magic["agents"][key]["submaps"]:
            f = r["fields"]
            rows.append([key, str(r["submap"]), f"{r['frames'][0]}-{r['frames'][1]}", str(r["keyframes"]), f"{r['gaussians']:,}",
                         f"{r['point_cloud_points']:,}", "yes" if r["adam_moments"] else "no", mb(r["ours"]), mb(r["magic"]),
                         "-" if r["ours"] is None else f"{r['ours'] / r['magic']:.1%}",
                         " / ".join(mb(f[k]) for k in ("gaussians", "training_state", "optimizer", "poses", "point_cloud")),
                         r["dominant"]])
    return headers, rows


def merge_lines(metrics: dict) -> list[str]:
    merge = metrics.get("merge", {})
    lines = [
        f"merged agents: {merge.get('merged_agents', [])} (reference {merge.get('reference_agent')}); "
        f"unmerged: {merge.get('unmerged_agents') or 'none'}",
        f"loops proposed / accepted: {merge.get('loops_proposed', 0)} / {merge.get('loops_accepted', 0)}",
    ]
    rejected = merge.get("loops_rejected_by_reason")
    if rejected:
        lines[-1] += " (rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())) + ")"
    kf = merge.get("keyframe_ate")
    if kf:
        lines.append(f"merged keyframe ATE: {_num(kf.get('rmse_cm'))} cm aligned, {_num(kf.get('rmse_cm_unaligned'))} cm "
                     f"unaligned ({kf.get('keyframes')} keyframes)")
    g = merge.get("gaussians")
    if isinstance(g, dict):
        lines.append("Gaussians: " + ", ".join(f"{k} {_num(v)}" for k, v in g.items()))
    return lines


def _header(metrics: dict) -> str:
    return (f"{metrics.get('dataset')} | mode {metrics.get('mode')} | keyframing {'feature' if metrics.get('keyframing') else 'every n'}"
            f" | compaction {'on' if metrics.get('compaction') else 'off'} | total {_num(metrics.get('timing_s', {}).get('total'), 1)} s")


def _markdown(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(headers))) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _text(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(c)) for c in col) for col in zip(headers, *rows)]
    fmt = lambda r: "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt(headers), "  ".join("-" * w for w in widths), *[fmt(r) for r in rows]])


def format_table(metrics: dict) -> str:
    """The report's tables as aligned plain text, for printing to a terminal."""
    parts = [_header(metrics), "", _text(*agent_rows(metrics))]
    headers, rows = bytes_rows(metrics)
    if rows:
        parts += ["", _text(headers, rows)]
    headers, rows = render_rows(metrics)
    if rows:
        parts += ["", _text(headers, rows)]
    parts += [""] + merge_lines(metrics)
    headers, rows = rpe_rows(metrics)
    if rows:
        parts += ["", _text(headers, rows)]
    return "\n".join(parts) + "\n"


def write_report(metrics: dict, run_dir: Path) -> Path:
    """RUN/report.md: per-agent table, rendering table, merge summary, RPE per agent, timing, notes
    and links to the plots listed in metrics["plots"]. Returns the path."""
    run_dir = Path(run_dir)
    md = [f"# Coko-SLAM run {metrics.get('run_id', run_dir.name)}", "", _header(metrics), "", "## Agents", "",
          _markdown(*agent_rows(metrics)), ""]
    headers, rows = bytes_rows(metrics)
    if rows:
        md += ["## Bytes: ours and MAGiC-SLAM's for the same submaps", "", _markdown(headers, rows), "",
               "MAGiC-SLAM's bytes: the length of `torch.save` (legacy format, as its release code writes the submaps it "
               "sends) of its submap dict built from our submaps' content (Gaussians, training state, Adam moments when "
               "closed on a keyframe, every frame's pose, the anchor frame's float64 point cloud); measured in memory, "
               "never sent or stored. Per submap:", "", _markdown(*magic_submap_rows(metrics)), ""]
    headers, rows = render_rows(metrics)
    md += ["## Rendering", ""]
    md += [_markdown(headers, rows), ""] if rows else ["not evaluated", ""]
    render = metrics.get("render", {})
    if render.get("ms_ssim_scales") is not None:
        md += [f"MS-SSIM uses {render['ms_ssim_scales']} of 5 scales (as many as fit the image, weights renormalised). "
               "LPIPS: " + ("computed." if (render.get("train") or {}).get("lpips") is not None else "not computed (null)."), ""]
    md += ["## Merge", ""] + [f"- {line}" for line in merge_lines(metrics)] + [""]
    headers, rows = rpe_rows(metrics)
    if rows:
        md += ["Relative pose error of each agent's frame against the reference agent's (vs ground truth):", "",
               _markdown(headers, rows), ""]
    timing = metrics.get("timing_s", {})
    md += ["## Timing", "", f"- total: {_num(timing.get('total'), 1)} s ({timing.get('total_source', 'wall')})"]
    md += [f"- agent {a}: {_num(t, 1)} s" for a, t in sorted((timing.get("agents") or {}).items(), key=lambda kv: int(kv[0]))]
    md += [f"- evaluation: {_num(timing.get('evaluation'), 1)} s", ""]
    if metrics.get("plots"):
        md += ["## Plots", ""]
        for p in metrics["plots"]:
            md += [f"![{Path(p).stem}]({p})", "", PLOT_CAPTIONS.get(Path(p).stem, f"[{p}]({p})"), ""]
    if metrics.get("notes"):
        md += ["## Notes", ""] + [f"- {n}" for n in metrics["notes"]] + [""]
    path = run_dir / "report.md"
    path.write_text("\n".join(md))
    return path
