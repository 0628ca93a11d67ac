"""The paper's ablation grid (DESIGN §10): {pcd, rd, cd} x keyframing {on, off} x compaction {on, off}.

Each cell is a whole run (server and agent processes over Zenoh, then the evaluation) in
OUT/<cell>/, with "keyframing off" meaning MAGiC-SLAM's rule (every 5th frame, a new submap every
50). A cell whose metrics.json already exists is read back, not recomputed, so an interrupted
ablation resumes and the tables can be re-made from saved results (`coko ablation ... --report-only`).
`cokoslam.launch.run_ablation` makes the runs and writes OUT/ablation.json (a list of cells, §10) and
OUT/ablation.md; this module defines the cells and the table.
"""

from __future__ import annotations

from dataclasses import dataclass



MODES = ("pcd", "rd", "cd")


@dataclass(frozen=True)
class Cell:
    mode: str
    keyframing: bool
    compaction: bool

    @property
    def name(self) -> str:
        return f"{self.mode}-{'K' if self.keyframing else 'noK'}-{'C' if self.compaction else 'noC'}"

    def overrides(self) -> list[str]:
        keyframing = ["keyframing.mode=feature"] if self.keyframing else ["keyframing.mode=every_n", "keyframing.every_n=5",
                                                                           "keyframing.new_submap_every=50"]
        return [f"agent.transmission={self.mode}", *keyframing, f"compaction.enabled={str(self.compaction).lower()}"]


def grid(modes: tuple[str, ...] = MODES) -> list[Cell]:
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f"unknown transmission mode(s) {bad} (known: {', '.join(MODES)})")
    return [Cell(m, k, c) for m in modes for k in (True, False) for c in (True, False)]


def magic_entry(metrics: dict) -> dict | None:
    """metrics bytes.magic_equivalent (`evaluation.magic_bytes`), or None for metrics made before it."""
    return (metrics.get("bytes") or {}).get("magic_equivalent")


def cell_record(cell: Cell, metrics: dict, magic: dict | None = None) -> dict:
    """One row of ablation.json (DESIGN §10) from a cell's metrics.json; `magic` (a
    `magic_bytes.magic_equivalent` entry) for metrics.json files that lack bytes.magic_equivalent."""
    agents = metrics["agents"]
    magic = magic_entry(metrics) or magic
    return {
        "mode": cell.mode,
        "keyframing": cell.keyframing,
        "compaction": cell.compaction,
        "bytes_per_agent": {a: int(v["bytes_sent"]) for a, v in agents.items()},
        "keyframes_per_agent": {a: int(v["keyframes"]) for a, v in agents.items()},
        "gaussians_per_agent": {a: int(v["gaussians_sent"]) for a, v in agents.items()},
        # Submap messages alone: heartbeats (1 Hz) grow with wall time, not with the map.
        "submap_bytes_per_agent": {a: int((v.get("bytes_by_kind") or {}).get("submap", v["bytes_sent"])) for a, v in agents.items()},
        # The same submaps counted as MAGiC-SLAM's release code sends them (torch.save of its submap dict).
        "magic_bytes_per_agent": None if magic is None else {a: int(v["bytes"]) for a, v in magic["agents"].items()},
        "psnr": metrics["render"]["train"]["psnr"],
        # The merged map at the dataset's held-out test views (ground-truth poses), where it has them.
        "psnr_held_out": (metrics["render"].get("held_out") or {}).get("psnr"),
        "merged": sorted(int(a) for a in agents) == sorted(metrics["merge"]["merged_agents"]),
        # The worst agent's relative-pose error in the merged frame: "merged" alone cannot tell a right merge from a wrong one.
        "rpe_max": _worst_rpe(metrics["merge"].get("relative_pose_error") or {}),
        "run": cell.name,
    }


def _worst_rpe(rpe: dict) -> dict | None:
    if not rpe:
        return None
    return {"trans_cm": max(v["trans_cm"] for v in rpe.values()), "rot_deg": max(v["rot_deg"] for v in rpe.values())}


def _merged_cell(r: dict, max_cm: float = 5.0, max_deg: float = 2.0) -> str:
    """"yes (RPE)" when every agent merged within the issue's bound (5 cm, 2 degrees), "wrongly (RPE)" beyond it."""
    if not r["merged"]:
        return "no"
    rpe = r.get("rpe_max")
    if rpe is None:
        return "yes"
    ok = rpe["trans_cm"] <= max_cm and rpe["rot_deg"] <= max_deg
    return f"{'yes' if ok else 'wrongly'} ({rpe['trans_cm']:.1f} cm, {rpe['rot_deg']:.1f}°)"


def select_cells(cells: list[Cell], names: list[str] | None) -> list[Cell]:
    """The cells named (e.g. "rd-K-C"), in the order given; all of them for None."""
    if not names:
        return cells
    by_name = {c.name: c for c in cells}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"unknown ablation cell(s) {unknown} (cells: {', '.join(by_name)})")
    return [by_name[n] for n in names]


def _total_mb(rec: dict, key: str = "bytes_per_agent") -> float:
    return sum(rec.get(key, rec["bytes_per_agent"]).values()) / 1e6


def _magic_mb(rec: dict | None) -> float | None:
    magic = None if rec is None else rec.get("magic_bytes_per_agent")
    return None if magic is None else sum(magic.values()) / 1e6


def _baseline(records: list[dict]) -> dict | None:
    """The pcd every-5th no-compaction cell (the MAGiC-SLAM-like one), None when not run."""
    return next((r for r in records if r["mode"] == "pcd" and not r["keyframing"] and not r["compaction"]), None)


def magic_baseline_mb(records: list[dict]) -> float | None:
    """MB of the MAGiC-like cell counted as MAGiC-SLAM's code sends it (None without that cell)."""
    return _magic_mb(_baseline(records))


def format_ablation(records: list[dict]) -> str:
    """The paper's ablation table: MB per agent for every cell, plus keyframes, PSNR and whether it merged.

    The ratio columns are against pcd without keyframing or compaction (the MAGiC-SLAM-like cell):
    our bytes to that cell's bytes, and our bytes to that cell's content counted as MAGiC-SLAM's
    release code sends it (its torch.save size, `evaluation.magic_bytes`)."""
    if not records:
        return "# Ablation\n\n(no cells have results yet)\n"
    agents = sorted({a for r in records for a in r["bytes_per_agent"]}, key=int)
    base = _baseline(records)
    head = ["mode", "keyframing", "compaction", *[f"MB agent {a}" for a in agents], "MB total", "vs pcd -K -C",
            "MB submaps", "submaps vs pcd -K -C", "MB as MAGiC's code", "vs MAGiC's code -K -C",
            *[f"KF agent {a}" for a in agents], "PSNR [dB]", "PSNR held out [dB]", "merged"]
    lines = ["# Ablation: bytes per agent by transmission mode, keyframing and compaction", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        ratio = f"{_total_mb(r) / _total_mb(base):.1%}" if base is not None and _total_mb(base) > 0 else "-"
        sub = "submap_bytes_per_agent"
        sub_ratio = f"{_total_mb(r, sub) / _total_mb(base, sub):.1%}" if base is not None and _total_mb(base, sub) > 0 else "-"
        psnr = "-" if r["psnr"] is None else f"{r['psnr']:.2f}"
        held_out = "-" if r.get("psnr_held_out") is None else f"{r['psnr_held_out']:.2f}"
        magic, magic_base = _magic_mb(r), _magic_mb(base)
        magic_ratio = f"{_total_mb(r) / magic_base:.1%}" if magic_base else "-"
        row = [r["mode"], "on" if r["keyframing"] else "off (every 5th)", "on" if r["compaction"] else "off",
               *[f"{r['bytes_per_agent'].get(a, 0) / 1e6:.2f}" for a in agents], f"{_total_mb(r):.2f}", ratio,
               f"{_total_mb(r, sub):.2f}", sub_ratio, "-" if magic is None else f"{magic:.2f}", magic_ratio,
               *[str(r["keyframes_per_agent"].get(a, "-")) for a in agents], psnr, held_out, _merged_cell(r)]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "MB = payload + framing of every message an agent sent (submaps, done, heartbeats); MB submaps = the submap "
              "messages alone (heartbeats, 1 Hz, grow with wall time, not with the map). MB as MAGiC's code: the cell's submaps (same Gaussians, "
              "keyframes and frames) counted as MAGiC-SLAM's release code sends them: the torch.save (legacy) length of its submap "
              "dict, with training state, Adam moments where it keeps them, every frame's pose and the anchor frame's float64 "
              "point cloud (`evaluation.magic_bytes`); vs MAGiC's code -K -C: MB (all messages) over that figure of the pcd "
              "every-5th no-compaction cell. PSNR: the merged map at the keyframes "
              "(training views); PSNR held out: at the dataset's held-out test views, ground-truth poses (\"-\": none). merged: every agent in one map; in brackets the worst relative-pose error against ground truth (\"wrongly\" beyond 5 cm or 2 degrees). Each cell's run folder holds its full report.md."]
    return "\n".join(lines) + "\n"


# --- several scenes (seeds) ----------------------------------------------------------------------


def mean_and_std(values: list[float]) -> tuple[float, float] | None:
    """Mean and sample standard deviation (0 for one value); None for no values."""
    if not values:
        return None
    mean = sum(values) / len(values)
    var = sum((v - mean) ** 2 for v in values) / (len(values) - 1) if len(values) > 1 else 0.0
    return mean, var**0.5


def seed_summary(records_by_scene: dict[str, list[dict]]) -> list[dict]:
    """Per cell, the mean and sample standard deviation over scenes (seeds) of its figures. Ratios are
    taken per scene against that scene's pcd -K -C cell, then averaged. A cell missing from a scene
    is left out of that scene's figures (`scenes` says which ones it has)."""
    by_cell: dict[str, list[tuple[str, dict, dict | None]]] = {}
    for scene, records in records_by_scene.items():
        base = _baseline(records)
        for r in records:
            by_cell.setdefault(r["run"], []).append((scene, r, base))
    order = [c.name for c in grid()]
    summary = []
    for name in sorted(by_cell, key=lambda n: order.index(n) if n in order else len(order)):
        rows = by_cell[name]
        first = rows[0][1]
        figures: dict[str, list[float]] = {k: [] for k in ("mb_total", "vs_pcd", "vs_magic", "keyframes", "psnr", "psnr_held_out", "rpe_max_cm")}
        for _, r, base in rows:
            figures["mb_total"].append(_total_mb(r))
            if base is not None and _total_mb(base) > 0:
                figures["vs_pcd"].append(_total_mb(r) / _total_mb(base))
            if _magic_mb(base):
                figures["vs_magic"].append(_total_mb(r) / _magic_mb(base))
            figures["keyframes"].append(float(sum(r["keyframes_per_agent"].values())))
            for key in ("psnr", "psnr_held_out"):
                if r.get(key) is not None:
                    figures[key].append(float(r[key]))
            if r.get("merged") and r.get("rpe_max"):
                figures["rpe_max_cm"].append(float(r["rpe_max"]["trans_cm"]))
        summary.append({"run": name, "mode": first["mode"], "keyframing": first["keyframing"], "compaction": first["compaction"],
                        "scenes": [s for s, _, _ in rows], "merged": sum(bool(r["merged"]) for _, r, _ in rows),
                        **{k: None if (ms := mean_and_std(v)) is None else {"mean": ms[0], "std": ms[1], "n": len(v)}
                           for k, v in figures.items()}})
    return summary


def format_seed_summary(summary: list[dict], scenes: list[str]) -> str:
    """The ablation over several scenes: mean ± sample standard deviation per cell."""
    if not summary:
        return "# Ablation over seeds\n\n(no cells have results yet)\n"

    def cell(entry: dict | None, fmt: str, scale: float = 1.0) -> str:
        if entry is None:
            return "-"
        text = f"{entry['mean'] * scale:{fmt}} ± {entry['std'] * scale:{fmt}}"
        return text if entry["n"] == len(scenes) else f"{text} ({entry['n']})"

    head = ["mode", "keyframing", "compaction", "scenes", "MB total", "vs pcd -K -C", "vs MAGiC's code -K -C", "keyframes",
            "PSNR [dB]", "PSNR held out [dB]", "merged", "worst RPE [cm]"]
    lines = [f"# Ablation over {len(scenes)} scenes (seeds): mean ± sample standard deviation", "",
             "Scenes: " + ", ".join(scenes) + ".", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summary:
        row = [s["mode"], "on" if s["keyframing"] else "off (every 5th)", "on" if s["compaction"] else "off", str(len(s["scenes"])),
               cell(s["mb_total"], ".2f"), cell(s["vs_pcd"], ".1f", 100) + (" %" if s["vs_pcd"] else ""),
               cell(s["vs_magic"], ".1f", 100) + (" %" if s["vs_magic"] else ""), cell(s["keyframes"], ".1f"),
               cell(s["psnr"], ".2f"), cell(s["psnr_held_out"], ".2f"), f"{s['merged']} of {len(s['scenes'])}",
               cell(s["rpe_max_cm"], ".2f")]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Ratios are per scene against that scene's pcd every-5th no-compaction cell (ours, and its content as "
              "MAGiC-SLAM's code sends it), then averaged. keyframes: all agents'. merged: scenes where every agent merged; "
              "worst RPE: over the merged scenes. A number in brackets: how many scenes have that figure. Each scene's own "
              "table is OUT/<scene>/ablation.md."]
    return "\n".join(lines) + "\n"
