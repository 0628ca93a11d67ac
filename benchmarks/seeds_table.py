"""Mean and spread of the headline figures over several runs (one per seed) of the same command.

Reads each run folder's metrics.json (written by `coko run` / `coko demo`), prints one row per run
and then the mean, the sample standard deviation and the range of each figure. Runs that did not
merge an agent count as such (its relative pose error is left out of the mean, and the table says
how many runs merged it).

Usage:
    for s in 0 1 2; do coko demo --seed $s; done      # runs/demo-2a, runs/demo-2a-s1, runs/demo-2a-s2
    .venv/bin/python benchmarks/seeds_table.py runs/demo-2a runs/demo-2a-s1 runs/demo-2a-s2
    .venv/bin/python benchmarks/seeds_table.py --markdown runs/demo-2a*
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cokoslam.evaluation.ablation import mean_and_std


def _get(d: dict | None, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d or d[k] is None:
            return None
        d = d[k]
    return d


def figures(metrics: dict) -> dict[str, float | None]:
    """The headline figures of one run, by column name."""
    agents = metrics.get("agents", {})
    merge = metrics.get("merge", {}) or {}
    render = metrics.get("render", {}) or {}
    row: dict[str, float | None] = {}
    row["agents"] = len(agents)
    row["agents merged"] = len(merge.get("merged_agents") or [])
    row["loops accepted"] = merge.get("loops_accepted")
    row["loops proposed"] = merge.get("loops_proposed")
    for agent, rpe in sorted((merge.get("relative_pose_error") or {}).items()):
        row[f"RPE agent {agent} [cm]"] = rpe.get("trans_cm")
        row[f"RPE agent {agent} [deg]"] = rpe.get("rot_deg")
    row["ATE merged [cm]"] = _get(merge, "keyframe_ate", "rmse_cm")
    row["ATE merged, unaligned [cm]"] = _get(merge, "keyframe_ate", "rmse_cm_unaligned")
    for agent in sorted(agents):
        row[f"ATE own frame agent {agent} [cm]"] = agents[agent].get("ate_rmse_cm")
    row["keyframes"] = sum(a.get("keyframes", 0) for a in agents.values())
    row["Gaussians sent"] = sum(a.get("gaussians_sent", 0) for a in agents.values())
    row["MB sent"] = sum(a.get("bytes_sent", 0) for a in agents.values()) / 1e6
    magic = _get(metrics, "bytes", "magic_equivalent", "total")
    row["MB as MAGiC-SLAM's code"] = magic / 1e6 if magic else None
    row["sent / MAGiC [%]"] = 100 * row["MB sent"] * 1e6 / magic if magic else None
    for key, name in (("held_out", "novel (held out)"), ("train", "keyframes"),
                      ("non_keyframes", "non-keyframes, tracked poses"), ("agents_submaps", "agents' submaps")):
        row[f"PSNR {name} [dB]"] = _get(render, key, "psnr")
    row["PSNR merged - submaps [dB]"] = (row["PSNR keyframes [dB]"] - row["PSNR agents' submaps [dB]"]
                                         if row["PSNR keyframes [dB]"] is not None and row["PSNR agents' submaps [dB]"] is not None
                                         else None)
    row["LPIPS held out"] = _get(render, "held_out", "lpips")
    row["run wall [s]"] = _get(metrics, "timing_s", "total")
    return row


def _fmt(v: float | None, name: str) -> str:
    if v is None:
        return "-"
    if name in ("agents", "agents merged", "loops accepted", "loops proposed", "keyframes", "Gaussians sent"):
        return f"{v:,.0f}" if float(v).is_integer() else f"{v:,.1f}"
    if "LPIPS" in name:
        return f"{v:.3f}"
    return f"{v:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+", help="run folders (each with metrics.json)")
    ap.add_argument("--markdown", action="store_true", help="one markdown table, figures as rows")
    args = ap.parse_args()

    rows = {}
    for run in args.runs:
        path = run / "metrics.json"
        if not path.is_file():
            print(f"error: {path}: no metrics.json (is {run} a finished run folder?)", file=sys.stderr)
            return 2
        try:
            rows[str(run)] = figures(json.loads(path.read_text()))
        except (json.JSONDecodeError, AttributeError, TypeError) as e:
            print(f"error: {path}: not a run's metrics ({e})", file=sys.stderr)
            return 2
    if len(rows) < len(args.runs):
        print("error: a run folder is named twice", file=sys.stderr)
        return 2
    names = list(dict.fromkeys(k for r in rows.values() for k in r))
    n_runs = len(rows)

    header = ["figure", *rows, "mean", "std", "min-max"]
    table = []
    for name in names:
        values = [r.get(name) for r in rows.values()]
        known = [float(v) for v in values if v is not None]
        cells = [_fmt(v, name) for v in values]
        if known:
            (mean, std), lo, hi = mean_and_std(known), min(known), max(known)
            tail = [_fmt(mean, name), _fmt(std, name), f"{_fmt(lo, name)} to {_fmt(hi, name)}"]
            if len(known) < n_runs:
                tail[0] += f" ({len(known)} of {n_runs})"
        else:
            tail = ["-", "-", "-"]
        table.append([name, *cells, *tail])

    if args.markdown:
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for line in table:
            print("| " + " | ".join(line) + " |")
    else:
        widths = [max(len(str(x)) for x in col) for col in zip(header, *table)]
        for line in [header, *table]:
            print("  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(line, widths))))
    partial = [r for r, f in rows.items() if f["agents merged"] < f["agents"]]
    print(f"\n{n_runs} runs; std is the sample standard deviation (0 for one run).")
    if partial:
        print(f"Not every agent merged in {', '.join(partial)}: its map figures (PSNR, merged ATE) cover the merged agents only.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
