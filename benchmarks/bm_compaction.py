"""GaussianSPA compaction at equal optimisation steps: the kappa curve (issue 14 item 3).

Runs agent 0 of the demo scene (every frame, 320x240, the shipped `synthetic` config), one run per
variant, the same frames and seed for all:

  off                   compaction.enabled=false
  finalize, kappa K     once per finished submap (compaction.phase=finalize, the shipped placement):
                        compaction.finalize_iterations extra steps over all the submap's keyframes,
                        ADMM over their first 40 %; K in 0.5 0.6 0.68 0.8 0.9 1.0. kappa 1.0 keeps
                        every Gaussian (nothing removed, ADMM penalty exactly zero, both checked in
                        the run): the equal-step control of this placement.
  mapping, kappa K      Algorithm 1 inside every mapping call (compaction.phase=mapping, the paper's
                        placement, window 0.7-0.95 of the call; K in 0.9 0.95). It adds no steps,
                        so its equal-step control is `off`.

Per variant: Gaussians and bytes sent (the run's SubmapMessages as the agent's writer encodes them
with the shipped codec), the Gaussians removed against the control of the same step budget,
keyframe PSNR (each sent submap at its own keyframes: training views), held-out PSNR (agent 0's
sent submaps stacked in agent 0's frame, rendered at the scene's test views, which the agent never
sees), ATE, finalize seconds per submap and total seconds. Torch and OpenMP use one thread.

Usage:
    .venv/bin/python benchmarks/bm_compaction.py                          # the whole grid, 150 frames
    .venv/bin/python benchmarks/bm_compaction.py --frames 30 --variants off,finalize-1.0
    .venv/bin/python benchmarks/bm_compaction.py --save rows.json --plot docs/images/compaction_kappa.png
    .venv/bin/python benchmarks/bm_compaction.py --load rows.json --load more.json --plot out.png   # table from saved runs
    .venv/bin/python benchmarks/bm_compaction.py --variants finalize-0.68,finalize-1.0 --set seed=1 --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cokoslam.agent.agent import Agent
    from cokoslam.datasets import MultiAgentDataset
    from cokoslam.rasterizer import RasterSettings
    from cokoslam.transport.messages import SubmapMessage

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402

FINALIZE_KAPPAS = (0.5, 0.6, 0.68, 0.8, 0.9, 1.0)
MAPPING_KAPPAS = (0.9, 0.95)


@dataclass(frozen=True)
class Variant:
    key: str
    name: str
    placement: str  # "off", "finalize" or "mapping"
    kappa: float | None
    overrides: tuple[str, ...]

    @property
    def control_key(self) -> str | None:
        """The variant with the same optimisation steps and nothing removed."""
        return {"finalize": "finalize-1.0", "mapping": "off"}.get(self.placement)


def all_variants() -> dict[str, Variant]:
    variants = [Variant("off", "off", "off", None, ("compaction.enabled=false",))]
    variants += [Variant(f"finalize-{k}", f"finalize, kappa {k}", "finalize", k,
                         ("compaction.enabled=true", "compaction.phase=finalize", f"compaction.finalize_kappa={k}"))
                 for k in FINALIZE_KAPPAS]
    variants += [Variant(f"mapping-{k}", f"mapping, kappa {k}", "mapping", k,
                         ("compaction.enabled=true", "compaction.phase=mapping", f"compaction.kappa={k}"))
                 for k in MAPPING_KAPPAS]
    return {v.key: v for v in variants}


@dataclass
class AdmmRecord:
    """What the ADMM did over one run: to check that kappa 1.0 is plain optimisation."""

    windows: int = 0
    penalty_calls: int = 0
    penalty_max: float = 0.0
    zeroed: int = 0  # Gaussians the sparsification marked for removal, summed over windows


def install_admm_recorder(record: AdmmRecord) -> None:
    """Swap the mapper's GaussianSPA for a subclass that records penalties and removals. The maths
    is the shipped class's; only bookkeeping is added (the mapper looks the name up at call time)."""
    import cokoslam.agent.mapper as mapper_module
    from cokoslam.agent.compaction import GaussianSPA

    class RecordingSPA(GaussianSPA):
        def begin(self, a):
            record.windows += 1
            super().begin(a)

        def penalty(self, a):
            value = super().penalty(a)
            record.penalty_calls += 1
            record.penalty_max = max(record.penalty_max, abs(float(value.detach())))
            return value

        def zero_mask(self):
            mask = super().zero_mask()
            record.zeroed += int(mask.sum())
            return mask

    mapper_module.GaussianSPA = RecordingSPA


def held_out_psnr(messages: list[SubmapMessage], agent: Agent, ds: MultiAgentDataset, agent_id: int,
                  render_cfg: RasterSettings) -> tuple[dict, list[str]]:
    """Agent 0's sent submaps stacked in its own frame, at its held-out test views
    (evaluation.agent_eval: the views' GT poses carried into the agent's frame through the rigid
    alignment of its trajectory onto ground truth)."""
    from cokoslam.evaluation.agent_eval import agent_held_out_views, submap_held_out_metrics

    views = agent_held_out_views(agent.poses, ds, agent_id)
    if not views:
        return {}, ["no held-out test views next to the processed frames"]
    m = submap_held_out_metrics(messages, views, ds.test_views[agent_id].frames, render_cfg)
    return {"psnr": m.psnr, "views": m.views}, []


def run_variant(variant: Variant, scene: Path, frames: int, agent_id: int, threads: int, extra: list[str]) -> dict:
    from cokoslam.agent.run import run_agent
    from cokoslam.config import load_config
    from cokoslam.datasets import load_dataset
    from cokoslam.evaluation.agent_eval import submap_render_metrics, trajectory_ate_cm
    from cokoslam.evaluation.render_eval import render_config

    cfg = load_config("synthetic", [f"dataset.path={scene}", f"dataset.frame_limit={frames}", f"raster.num_threads={threads}",
                                    *variant.overrides, *extra])
    ds = load_dataset(cfg.dataset.kind, scene, resize=cfg.dataset.resize, stride=cfg.dataset.stride, frame_limit=frames)
    seq = ds.agents[agent_id]
    record = AdmmRecord()
    install_admm_recorder(record)
    render_cfg = render_config(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        result, agent, writer = run_agent(cfg, seq, agent_id, Path(tmp), "bench", progress=False)
    t0 = time.perf_counter()
    keyframe = submap_render_metrics(writer.messages, seq, render_cfg)
    held_out, notes = held_out_psnr(writer.messages, agent, ds, agent_id, render_cfg)
    eval_seconds = time.perf_counter() - t0
    finalize = agent.timer.as_dict().get("finalize", {"seconds": 0.0, "calls": 0})
    return {
        "key": variant.key, "variant": variant.name, "placement": variant.placement, "kappa": variant.kappa,
        "control": variant.control_key, "seed": cfg.seed, "frames": result.frames, "keyframes": result.keyframes,
        "submaps": result.submaps, "finalize_iterations": cfg.compaction.finalize_iterations if variant.placement == "finalize" else 0,
        "gaussians_sent": result.gaussians_sent, "bytes_sent": result.bytes_sent, "codec": cfg.transport.gaussian_codec,
        "keyframe_psnr": keyframe.psnr, "keyframe_views": keyframe.views,
        "held_out_psnr": held_out.get("psnr"), "held_out_views": held_out.get("views"),
        "ate_cm": trajectory_ate_cm(agent.poses, seq),
        "finalize_s_per_submap": finalize["seconds"] / max(1, finalize["calls"]),
        "seconds": round(result.seconds, 2), "eval_seconds": round(eval_seconds, 2),
        "admm": {"windows": record.windows, "penalty_calls": record.penalty_calls, "penalty_max": record.penalty_max,
                 "zeroed": record.zeroed},
        "notes": notes,
    }


def removed_fraction(row: dict, by_key: dict[tuple[str, int], dict], against: str | None) -> float | None:
    """1 - Gaussians sent / the `against` row's (same seed), or None when that row was not run."""
    base = by_key.get((against, row["seed"])) if against else None
    if base is None or not base["gaussians_sent"]:
        return None
    return 1.0 - row["gaussians_sent"] / base["gaussians_sent"]


def delta(row: dict, by_key: dict, against: str | None, metric: str) -> float | None:
    """row[metric] - the `against` row's (same seed), or None."""
    base = by_key.get((against, row["seed"])) if against else None
    if base is None or row.get(metric) is None or base.get(metric) is None:
        return None
    return row[metric] - base[metric]


def fmt(value: float | None, spec: str, signed: bool = False) -> str:
    if value is None:
        return "-"
    return format(value, ("+" if signed else "") + spec)


def canonical_order(rows: list[dict]) -> list[dict]:
    """off, then finalize and mapping by kappa, each by seed: the table reads down the curve."""
    order = list(all_variants())
    return sorted(rows, key=lambda r: (order.index(r["key"]) if r["key"] in order else len(order), r["seed"]))


def print_table(rows: list[dict]) -> None:
    by_key = {(r["key"], r["seed"]): r for r in rows}
    rows = canonical_order(rows)
    print("| variant | seed | extra steps / submap | Gaussians sent | MB sent | removed vs equal-step control | removed vs off | "
          "keyframe PSNR [dB] (vs control) | held-out PSNR [dB] (vs control) | ATE [cm] | finalize [s/submap] | total [s] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        control = r["control"]
        kf_d = delta(r, by_key, control, "keyframe_psnr")
        ho_d = delta(r, by_key, control, "held_out_psnr")
        print(f"| {r['variant']} | {r['seed']} | {r['finalize_iterations']} | {r['gaussians_sent']:,} | {r['bytes_sent'] / 1e6:.2f} | "
              f"{fmt(removed_fraction(r, by_key, control), '.1%')} | {fmt(removed_fraction(r, by_key, 'off'), '.1%')} | "
              f"{fmt(r['keyframe_psnr'], '.2f')} ({fmt(kf_d, '.2f', True)}) | {fmt(r['held_out_psnr'], '.2f')} ({fmt(ho_d, '.2f', True)}) | "
              f"{fmt(r['ate_cm'], '.2f')} | {r['finalize_s_per_submap']:.1f} | {r['seconds']:.0f} |")
    print()
    for r in rows:
        a = r["admm"]
        print(f"{r['variant']} (seed {r['seed']}): ADMM windows {a['windows']}, penalty calls {a['penalty_calls']}, "
              f"largest penalty {a['penalty_max']:.3g}, Gaussians zeroed {a['zeroed']}; held-out views {r['held_out_views']}"
              + (f"; notes: {'; '.join(r['notes'])}" if r["notes"] else ""))


def write_plot(rows: list[dict], path: Path) -> None:
    """Held-out and keyframe PSNR against the Gaussians removed vs each placement's equal-step control."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"matplotlib is not importable: no plot written to {path}")
        return
    seed = min(r["seed"] for r in rows)  # one seed per curve: the first
    rows = [r for r in rows if r["seed"] == seed]
    by_key = {(r["key"], r["seed"]): r for r in rows}
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), dpi=90)
    for ax, metric, title in ((axes[0], "held_out_psnr", "held-out test views (never seen)"),
                              (axes[1], "keyframe_psnr", "keyframes (training views)")):
        for placement, colour, marker in (("finalize", "tab:blue", "o"), ("mapping", "tab:red", "s")):
            points = sorted((removed_fraction(r, by_key, r["control"]) or 0.0, r[metric], r["kappa"])
                            for r in rows if r["placement"] == placement and r.get(metric) is not None)
            if not points:
                continue
            xs, ys, ks = zip(*points)
            ax.plot([100 * x for x in xs], ys, marker=marker, color=colour, label=f"{placement} placement")
            for x, y, k in points:
                ax.annotate(f"{k:g}", (100 * x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color=colour)
        off = by_key.get(("off", seed))
        if off is not None and off.get(metric) is not None:
            ax.axhline(off[metric], color="gray", linestyle="--", label="off (control of mapping)")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("Gaussians removed vs equal-step control [%]")
        ax.set_ylabel("PSNR [dB]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"GaussianSPA: PSNR against Gaussians removed (labels: kappa; agent 0, {rows[0]['frames']} frames, seed {seed})", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    print(f"plot: {path}")


def main() -> int:
    variants = all_variants()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--agent", type=int, default=0)
    ap.add_argument("--scene", type=Path, default=None, help="default: the demo scene (cokoslam.launch.demo_scene, made once if missing)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--variants", default=",".join(variants), help="comma-separated: " + ", ".join(variants))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override for every variant (e.g. seed=1)")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON instead of the table")
    ap.add_argument("--save", type=Path, help="also write the rows as JSON here (after each variant)")
    ap.add_argument("--load", type=Path, action="append", default=[], help="print the table of saved rows instead of running")
    ap.add_argument("--plot", type=Path, help="write a PNG of the curve here (needs matplotlib)")
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    if args.load:
        saved = [json.loads(p.read_text()) for p in args.load]
        rows = [r for s in saved for r in s["rows"]]
        header = saved[0]["machine"]
    else:
        from cokoslam.launch import demo_scene

        scene = args.scene if args.scene is not None else demo_scene(2, 300, progress=False)
        header = machine(args.threads)
        rows = []
        for key in [k.strip() for k in args.variants.split(",") if k.strip()]:
            rows.append(run_variant(variants[key], scene, args.frames, args.agent, args.threads, args.set))
            print(f"done: {key} in {rows[-1]['seconds']:.0f} s (+{rows[-1]['eval_seconds']:.0f} s evaluation)", file=sys.stderr)
            if args.save:
                args.save.write_text(json.dumps({"machine": header, "scene": str(scene), "rows": rows}, indent=1))
    if args.json:
        print(json.dumps({"machine": header, "rows": rows}, indent=2))
    else:
        print(f"machine: {header}")
        print(f"agent {args.agent}, {rows[0]['frames'] if rows else args.frames} frames, codec {rows[0]['codec'] if rows else '?'}\n")
        print_table(rows)
    if args.plot:
        write_plot(rows, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
