"""`cd` mode against `rd` on the same agents: why the merged `cd` map was ~10 dB below `rd`, and the fix.

A `cd` agent maps exactly as an `rd` agent does; only the message of a finished submap differs
(agent/submap.py `finalize_submap`: the Gaussians on the surface the next submap's anchor observes
are dropped, and the anchor's depth travels as a 16-bit PNG). So an `rd` run's store can be
re-finalised offline as `cd` (the same `covisible_with` rule, with the next submap's anchor pose
from its message and that frame's depth from the dataset, which is what the agent observed) and
both stores merged by the same server: every difference in the table below is then the transmission
mode and the server's handling of it, with the agents' trajectories and Gaussians held fixed.

For each row the server (ServerPipeline, registration from scratch) runs on the store, writes a run
folder (config, the store, map.ply, trajectories, server.json) and `evaluate_run` scores it as
`coko eval` does: merged PSNR at the merged keyframes (render.train) and at the dataset's held-out
views (render.held_out). Registration is done once per mode; the server variants re-run only the
final merge (`finish`) with other merge settings.

Rows (server settings; "before" = the server before this benchmark's fix):
  rd                        the rd store, the shipped server
  cd-before                 cd store; merge targets (refinement and carving) from each submap alone
  cd-before, no carving / no refinement   the same with free-space carving / refinement off
  cd-before, rd's loops     the same merge on the rd store's loops and pose graph (registration held
                            fixed, so what is left is the merge)
  cd, next submap           a cd submap's targets rendered from it together with the whole next
                            submap of its agent, which holds what it dropped, in the agent frame
                            (the first fix)
  cd, next submap, rd's loops   the same on rd's loops
  cd, next submap's anchor surface [, rd's loops]   only the next submap's Gaussians on the surface
                            its anchor observed (its transmitted depth, the agent's own rule): what
                            the submap dropped (ServerParams.cd_companion_rule = "surface")
  cd, next submap, rd's loops, mask   the whole next submap, but the pixels that owe more than
                            half of their alpha to it left out of the target ("mask")
  cd-fix                    the shipped server: the whole next submap, drawn where the merge puts it
                            relative to the submap (their pose-graph corrections differ by 0-2.3 cm)
  cd-fix, rd's loops        the same on rd's loops
  cd, rd's loops, rd's targets   the cd content, refined and carved against the rd submaps' renders
                            (which the server of a cd run does not have): what the targets cost
  rd, cd's targets / rd, cd-fix's targets   the rd content against the targets of the cd store,
                            without / with the relative pose
  rd / cd, rd's loops, no refinement   the merged content alone (carving still on)

A second table lists every proposed loop per registration (rd clouds, cd clouds) with its error
against ground truth, the check for the part of the gap that is registration, not merge.

Usage (an rd run at the e2e test's budget, then this; ~10 min on a loaded 2-core machine; at the
protocol, `coko demo --agents 2 --out runs/demo-2a` and then `... runs/demo-2a --out DIR --rows
"rd;cd-fix;cd-fix, rd's loops;cd, rd's loops, rd's targets"`, ~5 min a row):
    coko synth /tmp/cdscene --agents 2 --frames 300 --size 160x120
    coko run synthetic --set dataset.path=/tmp/cdscene --set dataset.resize=null --set dataset.stride=3 \
        --set tracking.gn_pixel_step=2 --set merge.refine_iterations=100 --out /tmp/cdrun_rd
    .venv/bin/python benchmarks/bm_cd_mode.py /tmp/cdrun_rd --out /tmp/cd_bm
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the coko command: no spinning threads on a shared 2-core machine


def refinalize_cd(msgs: list, ds, render_cfg, rule: str = "covisible") -> list:
    """The cd messages an agent would have sent for the same submaps (see the module docstring)."""
    import torch

    from cokoslam.agent.submap import DEPTH_PNG_SCALE, covisible_with, encode_depth_png, visible_from
    from cokoslam.gaussians.model import GaussianModel

    out = []
    by_agent: dict[int, list] = {}
    for m in msgs:
        by_agent.setdefault(m.agent_id, []).append(m)
    for agent, ms in by_agent.items():
        ms = sorted(ms, key=lambda m: m.submap_id)
        seq = ds.agents[agent]
        for i, m in enumerate(ms):
            raw = {k: torch.from_numpy(np.ascontiguousarray(v, np.float32)) for k, v in m.gaussians.items()}
            keep = np.ones(m.n_gaussians, dtype=bool)
            if i + 1 < len(ms) and m.n_gaussians:
                nxt = ms[i + 1]
                model = GaussianModel.from_raw(raw)
                depth = np.asarray(seq[int(nxt.keyframe_ids[0])].depth, np.float64)
                if rule == "covisible":
                    drop = covisible_with(model, m.intrinsics, nxt.anchor_pose, depth, render_cfg)
                else:
                    drop = visible_from(model, m.intrinsics, nxt.anchor_pose, render_cfg)
                keep = ~drop.cpu().numpy()
            anchor_depth = np.asarray(seq[int(m.keyframe_ids[0])].depth, np.float64)
            out.append(dataclasses.replace(m, mode="cd", gaussians={k: np.asarray(v)[keep] for k, v in m.gaussians.items()},
                                           depth_png=encode_depth_png(anchor_depth), depth_scale=DEPTH_PNG_SCALE))
    return out


def write_store(run_dir: Path, msgs: list) -> dict[int, int]:
    """run_dir/store/agent_<id>/submap_<k>.coko as the server stores them; bytes per agent."""
    from cokoslam.transport.wire import encode

    sizes: dict[int, int] = {}
    for m in msgs:
        folder = run_dir / "store" / f"agent_{m.agent_id}"
        folder.mkdir(parents=True, exist_ok=True)
        blob = encode(m)
        (folder / f"submap_{m.submap_id}.coko").write_bytes(blob)
        sizes[m.agent_id] = sizes.get(m.agent_id, 0) + len(blob)
    return sizes


def prepare_run_dir(src: Path, dst: Path, msgs: list, mode: str) -> dict[int, int]:
    """A run folder the evaluation can read: the source run's config (mode replaced) and agent
    outputs (trajectories, keyframes; not bytes.json: bytes come from the stored submaps), and `msgs`."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    text = (src / "config.yaml").read_text()
    (dst / "config.yaml").write_text(text.replace("transmission: rd", f"transmission: {mode}"))
    for folder in sorted(src.glob("agent_*")):
        if folder.is_dir():
            (dst / folder.name).mkdir()
            for name in ("trajectory.tum", "keyframes.json", "timings.json"):
                if (folder / name).is_file():
                    shutil.copy(folder / name, dst / folder.name / name)
    return write_store(dst, msgs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished rd run folder (config.yaml, store/, agent_*/)")
    ap.add_argument("--dataset", type=Path, default=None, help="the dataset (default: the run config's dataset.path)")
    ap.add_argument("--out", type=Path, required=True, help="folder for the replayed run folders")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override key=value for the server (repeatable)")
    ap.add_argument("--rows", default=None, help="semicolon-separated row names to run (default: all)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from cokoslam.agent.agent import render_config
    from cokoslam.config.loader import load_config
    from cokoslam.evaluation.run_eval import _load_run_dataset, evaluate_run, read_store
    import cokoslam.server.pipeline as pipeline_module
    from cokoslam.server.pipeline import ServerPipeline, cd_companions

    original_refine_targets = pipeline_module.refine_targets

    def targets_from(store: list):  # noqa: ANN202
        """refine_targets rendering each submap's targets from `store`'s message of the same node
        (with that store's cd companions), whatever the merged content is."""
        by_node = {(m.agent_id, m.submap_id): m for m in store}

        def refine_targets(msgs, corrections, *args, companions=None, **kwargs):  # noqa: ANN001, ANN202, ARG001
            swapped = [by_node[(m.agent_id, m.submap_id)] for m in msgs]  # companion_surface passes through
            return original_refine_targets(swapped, corrections, *args, companions=cd_companions(swapped), **kwargs)

        return refine_targets

    cfg = load_config(args.run / "config.yaml", args.overrides)
    ds = _load_run_dataset(cfg, args.dataset, args.run)
    rcfg = render_config(cfg)
    agents = sorted(int(p.name.split("_")[1]) for p in (args.run / "store").glob("agent_*") if p.is_dir())
    rd_msgs = [m for a in agents for m in read_store(args.run, a)]
    stores = {"rd": rd_msgs, "cd": refinalize_cd(rd_msgs, ds, rcfg)}

    # row -> (store, registration, ServerParams edits). Registration (clouds, loops, pose graph) runs
    # once per key: "rd" (the rd store's clouds: renders of up to registration.rd_views keyframes),
    # "cd" (the cd store's: the anchor's camera depth, coloured where the submap's render is confident).
    variants = {
        "rd": ("rd", "rd", {}),
        "cd-before": ("cd", "cd", {"cd_companions": False}),  # targets from each submap alone
        "cd-before, no carving": ("cd", "cd", {"cd_companions": False, "carve_margin_m": 0.0}),
        "cd-before, no refinement": ("cd", "cd", {"cd_companions": False, "refine_iterations": 0}),
        "cd-before, rd's loops": ("cd", "rd", {"cd_companions": False}),
        "cd, next submap": ("cd", "cd", {"cd_companion_relative_pose": False}),
        "cd, next submap, rd's loops": ("cd", "rd", {"cd_companion_relative_pose": False}),
        # (these two rows and the mask row: as first measured, before the relative pose)
        "cd, next submap's anchor surface": ("cd", "cd", {"cd_companion_rule": "surface", "cd_companion_relative_pose": False}),
        "cd, next submap's anchor surface, rd's loops": ("cd", "rd", {"cd_companion_rule": "surface", "cd_companion_relative_pose": False}),
        "cd, next submap, rd's loops, mask": ("cd", "rd", {"cd_companion_rule": "mask", "cd_companion_relative_pose": False}),
        "cd-fix": ("cd", "cd", {}),
        "cd-fix, rd's loops": ("cd", "rd", {}),
        # Which half of the merge a gap on rd's loops comes from: the content (the Gaussians the
        # rule dropped, now drawn only by the next submap) or the targets (refinement and carving
        # rendered from a cd submap with its companion instead of the whole submap). These rows
        # render the targets from the other store; "targets" is read only by this script.
        "cd, rd's loops, rd's targets": ("cd", "rd", {"targets": "rd"}),
        "rd, cd's targets": ("rd", "rd", {"targets": "cd", "cd_companion_relative_pose": False}),
        "rd, cd-fix's targets": ("rd", "rd", {"targets": "cd"}),
        "rd, no refinement": ("rd", "rd", {"refine_iterations": 0}),
        "cd, rd's loops, no refinement": ("cd", "rd", {"refine_iterations": 0, "cd_companion_relative_pose": False}),
    }
    rows = list(variants) if args.rows is None else args.rows.split(";")
    results = []
    servers: dict[str, ServerPipeline] = {}
    for row in rows:
        store, reg, edits = variants[row]
        dst = args.out / "".join(c if c.isalnum() else "_" for c in row)
        sizes = prepare_run_dir(args.run, dst, stores[store], store)
        t0 = time.perf_counter()
        if reg not in servers:  # registration and the pose graph once per key
            servers[reg] = ServerPipeline.from_config(cfg, dst, rcfg, progress=False)
            for m in sorted(stores[reg], key=lambda m: (m.submap_id, m.agent_id)):
                servers[reg].add_submap(m)
        server = servers[reg]
        registered = server.submaps
        server.submaps = {(m.agent_id, m.submap_id): m for m in stores[store]}
        p = server.p
        e = dict(edits)
        refine = p.refine if "refine_iterations" not in e else dataclasses.replace(p.refine, iterations=e.pop("refine_iterations"))
        targets = e.pop("targets", None)
        e = {k: v for k, v in e.items() if hasattr(p, k)}
        server.p = dataclasses.replace(p, refine=refine, **e)
        server.out_dir = dst
        if targets is not None:
            pipeline_module.refine_targets = targets_from(stores[targets])
        try:
            summary = server.finish()
        finally:
            pipeline_module.refine_targets = original_refine_targets
            server.p, server.submaps = p, registered
        seconds = time.perf_counter() - t0
        metrics = evaluate_run(dst, args.dataset, progress=False, plots=False, report=False)
        r = metrics["render"]
        results.append({
            "row": row, "merged": summary["merged_agents"], "loops_accepted": summary["loops_accepted"],
            "rpe": metrics["merge"].get("relative_pose_error"),
            "psnr_keyframes_per_agent": {a: v["psnr"] for a, v in (r["train"] or {}).get("per_agent", {}).items()},
            "psnr_held_out_per_agent": {a: v["psnr"] for a, v in (r["held_out"] or {}).get("per_agent", {}).items()},
            "gaussians_sent": sum(m.n_gaussians for m in stores[store]), "loops_proposed": summary["loops_proposed"], "bytes_sent": sum(sizes.values()),
            "psnr_keyframes": r["train"]["psnr"] if r.get("train") else None,
            "psnr_held_out": r["held_out"]["psnr"] if r.get("held_out") else None,
            "psnr_submaps": (r.get("agents_submaps") or {}).get("psnr"),
            "gaussians_merged": summary["gaussians"], "refine": summary["refine"], "server_s": round(seconds, 1),
        })
        print(json.dumps(results[-1], default=str), flush=True)
    # ----- loops per registration, against ground truth (read only here, after the servers) -----
    from cokoslam.geometry.se3 import invert, rotation_angle_deg

    loops = {}
    for reg, server in servers.items():
        ref = server.reference_agent
        gt_anchor = {(m.agent_id, m.submap_id): ds.relative_gt(ref, m.agent_id) @ ds.agents[m.agent_id].gt_poses[int(m.keyframe_ids[0])]
                     for m in stores[reg]}
        rows_ = []
        for rec in server.loops:
            err = None
            if rec.T_target_source is not None:
                E = invert(invert(gt_anchor[rec.target]) @ gt_anchor[rec.source]) @ rec.T_target_source
                err = (float(np.linalg.norm(E[:3, 3]) * 100), float(rotation_angle_deg(E[:3, :3])))
            rows_.append({"source": rec.source, "target": rec.target, "accepted": rec.accepted, "fitness": rec.fitness,
                          "colour": rec.color_agreement, "err_cm_deg": err, "reason": rec.reason})
        loops[reg] = rows_
    if args.json:
        print(json.dumps({"rows": results, "loops": loops}, indent=1, default=str))
        return 0
    print("\n| row | merged | loops accepted / proposed | agent 1 RPE | Gaussians sent | MB sent | merged PSNR keyframes [dB] (agent 0 / 1) | "
          "merged PSNR held-out [dB] (agent 0 / 1) | submaps alone [dB] |")
    print("|---|---|---|---|---|---|---|---|---|")
    f = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    for r in results:
        rpe = (r["rpe"] or {}).get("1")
        rpe = "-" if not rpe else f"{rpe['trans_cm']:.1f} cm, {rpe['rot_deg']:.2f} deg"
        pa = lambda d: " / ".join(f(v) for _, v in sorted(d.items()))  # noqa: E731
        print(f"| {r['row']} | {r['merged']} | {r['loops_accepted']} / {r['loops_proposed']} | {rpe} | {r['gaussians_sent']:,} | {r['bytes_sent'] / 1e6:.2f} | "
              f"{f(r['psnr_keyframes'])} ({pa(r['psnr_keyframes_per_agent'])}) | {f(r['psnr_held_out'])} ({pa(r['psnr_held_out_per_agent'])}) | "
              f"{f(r['psnr_submaps'])} |")
    print("\n| loop (source -> target) | " + " | ".join(f"{reg}: accepted, fitness, colour, error vs GT" for reg in loops) + " |")
    print("|---|" + "---|" * len(loops))
    keys = list(dict.fromkeys((tuple(x["source"]), tuple(x["target"])) for v in loops.values() for x in v))
    for k in keys:
        cells = []
        for reg in loops:
            x = next((x for x in loops[reg] if (tuple(x["source"]), tuple(x["target"])) == k), None)
            if x is None:
                cells.append("-")
                continue
            e = "-" if x["err_cm_deg"] is None else f"{x['err_cm_deg'][0]:.0f} cm / {x['err_cm_deg'][1]:.1f} deg"
            cells.append(f"{'yes' if x['accepted'] else 'no'}, {f(x['fitness'])}, {f(x['colour'])}, {e}")
        print(f"| {k[0]} -> {k[1]} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
