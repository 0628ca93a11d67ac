"""A whole multi-agent run on one machine: one server process and one process per agent, talking
over Zenoh on loopback exactly as they would across machines (`coko run`, `coko demo`).

The launcher writes the resolved config into the run folder, picks a free loopback port, starts
`coko server` and the `coko agent`s as subprocesses (each with its own log under RUN/logs/),
shows one progress bar per agent from the status files they write (on a terminal; otherwise a line
per agent and one for the server at most every `cokoslam.progress.LINE_INTERVAL_S` seconds), and
fails fast with the log's tail when any process fails. The cores are shared out: each process gets
max(1, cores // agents) OpenMP/torch threads, and the server every core for its final merge and
refinement (the agents are done by then).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cokoslam.config.schema import CokoConfig
from cokoslam.errors import CokoError
from cokoslam.evaluation.ablation import MODES
from cokoslam.fileio import write_atomic
from cokoslam.progress import LineReporter, format_duration, is_terminal


class LaunchError(CokoError):
    """A server or agent process failed."""

log = logging.getLogger(__name__)


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").replace("\r", "\n")
    except OSError:
        return "(no log)"
    kept = [line for line in text.splitlines() if line.strip() and "frame/s" not in line and "s/frame" not in line]
    return "\n".join(kept[-lines:])


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path


def _say(key: str, text: str) -> None:
    """A one-off progress line (off a terminal, where the bars of long steps print nothing)."""
    print(f"{key}: {text}", file=sys.stderr, flush=True)


def _spawn(name: str, args: list[str], log: Path, threads: int) -> Proc:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OMP_WAIT_POLICY="PASSIVE", PYTHONUNBUFFERED="1")
    handle = open(log, "wb")
    popen = subprocess.Popen([sys.executable, "-m", "cokoslam", *args], stdout=handle, stderr=subprocess.STDOUT, env=env)
    handle.close()
    return Proc(name, popen, log)


def start_live_view(cfg: CokoConfig) -> None:
    """With live.enabled: fail now, in this process, when rerun-sdk is missing, and start the viewer
    (live.viewer) before the server and the agents, so that every process finds it up."""
    if not cfg.live.enabled:
        return
    from cokoslam.config.params import from_section
    from cokoslam.live import LiveSettings, ensure_viewer, require_rerun

    require_rerun()
    ensure_viewer(from_section(LiveSettings, cfg.live))


def launch_run(cfg: CokoConfig, run_dir: Path, agent_ids: list[int], progress: bool = True, timeout_s: float | None = None) -> dict:
    """Run server + agents as processes; returns server.json. Raises LaunchError on any failure.
    `progress`: bars on stderr when it is a terminal, else lines (`agent_line`, `server_line`).
    Over 80 lines: start the processes, watch them with the progress display, and the shutdown and
    error paths, in the order they happen."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from cokoslam.agent.run import agent_line
    from cokoslam.config.loader import dump_config
    from cokoslam.server.node import final_server_line, server_line

    start_live_view(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    config_path = run_dir / "config.yaml"
    dump_config(cfg, config_path)
    run_id = run_dir.resolve().name
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    threads = max(1, (os.cpu_count() or 1) // max(1, len(agent_ids)))
    t0 = time.monotonic()

    server = _spawn("server", ["server", "--listen", endpoint, "--out", str(run_dir), "--config", str(config_path),
                               "--expect", str(len(agent_ids)), "--run-id", run_id, "--quiet",
                               "--merge-threads", str(os.cpu_count() or 1)], run_dir / "logs" / "server.log", threads)
    time.sleep(0.5)  # the agents retry their connection anyway; this only avoids a noisy first attempt
    agents = [_spawn(f"agent {i}", ["agent", "--connect", endpoint, "--config", str(config_path), "--agent", str(i),
                                    "--out", str(run_dir), "--run-id", run_id, "--quiet"], run_dir / "logs" / f"agent_{i}.log", threads)
              for i in agent_ids]
    procs = [server, *agents]
    lines = LineReporter() if progress and not is_terminal(sys.stderr) else None
    logs = {i: p.log for i, p in zip(agent_ids, agents)}
    finished: set[str] = set()  # sources whose last line was printed: agent ids, "merging"
    try:
        with Progress(TextColumn("{task.description:<9}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                      TimeElapsedColumn(), disable=not progress or lines is not None, refresh_per_second=2,
                      console=Console(stderr=True)) as bar:
            tasks = {i: bar.add_task(f"agent {i}", total=None, info="starting") for i in agent_ids}
            server_task = bar.add_task("server", total=None, info="starting")
            while server.popen.poll() is None:
                for proc in agents:
                    code = proc.popen.poll()
                    if code not in (None, 0):
                        raise LaunchError(f"{proc.name} failed (exit {code}); log {proc.log}:\n{_tail(proc.log)}")
                for i in agent_ids:
                    st = _read_json(run_dir / f"agent_{i}" / "status.json")
                    if st:
                        bar.update(tasks[i], completed=st["frame"], total=st["frames"],
                                   info=f"submap {st['submap']}, {st['keyframes']} KF, {st['gaussians']} G")
                    if lines is not None and f"agent {i}" not in finished:
                        last = bool(st) and bool(st.get("done"))
                        lines.report(f"agent {i}", agent_line(st) if st else f"starting (log {logs[i]})", final=last)
                        if last:
                            finished.add(f"agent {i}")
                sst = _read_json(run_dir / "server_status.json")
                if sst:
                    received = sum(sst["submaps"].values())
                    bar.update(server_task, info=f"{sst['stage']}: {received} submaps, loops {sst['loops_accepted']}/{sst['loops_proposed']}")
                    if lines is not None and sst["stage"] != "finished":  # the last line comes from server.json below
                        merging = sst["stage"] == "merging" and "merging" not in finished
                        lines.report("server", server_line(sst), final=merging)
                        if merging:
                            finished.add("merging")
                if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                    raise LaunchError(f"run exceeded {timeout_s:.0f} s; logs in {run_dir / 'logs'}")
                time.sleep(0.5)
            if server.popen.returncode != 0:
                raise LaunchError(f"server failed (exit {server.popen.returncode}); log {server.log}:\n{_tail(server.log)}")
            for proc in agents:  # they exit once they have their pose corrections
                try:
                    code = proc.popen.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    raise LaunchError(f"{proc.name} did not exit after the server finished; log {proc.log}") from None
                if code != 0:
                    raise LaunchError(f"{proc.name} failed (exit {code}); log {proc.log}:\n{_tail(proc.log)}")
            for i in agent_ids:  # a last line for any agent whose final status came after the last poll
                st = _read_json(run_dir / f"agent_{i}" / "status.json")
                if lines is not None and st and f"agent {i}" not in finished:
                    lines.report(f"agent {i}", agent_line(st), final=True)
    finally:
        for proc in procs:
            if proc.popen.poll() is None:
                proc.popen.terminate()
                try:
                    proc.popen.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.popen.kill()
    summary = _read_json(run_dir / "server.json")
    if summary is None:
        raise LaunchError(f"the server finished without writing {run_dir / 'server.json'}; log {server.log}")
    summary.setdefault("timing_s", {})["wall"] = round(time.monotonic() - t0, 2)
    (run_dir / "server.json").write_text(json.dumps(summary, indent=1))
    if lines is not None:
        lines.report("server", final_server_line(summary, time.monotonic() - t0), final=True)
    return summary


def run_and_evaluate(cfg: CokoConfig, run_dir: Path, progress: bool = True, timeout_s: float | None = None) -> dict:
    """launch_run over the configured dataset's agents, then the offline evaluation; prints the tables."""
    from cokoslam.agent.run import load_configured_dataset
    from cokoslam.evaluation.report import format_table
    from cokoslam.evaluation.run_eval import evaluate_run

    ds = load_configured_dataset(cfg)  # lazy: checks the layout now, before any process starts
    ids = cfg.agents if cfg.agents is not None else sorted(ds.agents)
    missing = [i for i in ids if i not in ds.agents]
    if missing:
        raise ValueError(f"agents {missing} not in {cfg.dataset.path} (it has {sorted(ds.agents)})")
    t0 = time.monotonic()
    launch_run(cfg, run_dir, ids, progress=progress, timeout_s=timeout_s)
    lines = progress and not is_terminal(sys.stderr)  # the evaluation's bars only on a terminal
    if lines:
        _say("eval", "rendering the merged map and the agents' submaps against the ground truth")
    t_eval = time.monotonic()
    metrics = evaluate_run(run_dir, progress=progress and not lines)
    if lines:
        _say("eval", f"done in {format_duration(time.monotonic() - t_eval)}")
    print(format_table(metrics))
    print(f"run folder: {run_dir} (report.md, metrics.json, map.ply, plots/) in {time.monotonic() - t0:.0f} s")
    if cfg.live.enabled:
        name = cfg.live.recording
        print(f"live view recordings: replay with  rerun {run_dir / name} {run_dir}/agent_*/{name}")
    return metrics


def demo_scene_path(agents: int, frames: int, seed: int = 0) -> Path:
    """Where the demo's scene for these settings is cached (made or not)."""
    from cokoslam.features.weights import cache_dir

    return cache_dir() / "scenes" / f"demo-{agents}a-{frames}f-320x240-s{seed}"


def demo_scene(agents: int, frames: int, progress: bool = True, seed: int = 0) -> Path:
    """The demo's synthetic scene (`seed`: room and paths), made once and reused from the cache
    (COKO_CACHE_DIR, ~/.cache/coko-slam)."""
    from cokoslam.synth import generate_dataset, matches_manifest

    root = demo_scene_path(agents, frames, seed)
    settings = dict(agents=agents, frames=frames, width=320, height=240, seed=seed)
    if not matches_manifest(root, depth_noise=False, **settings):
        lines = progress and not is_terminal(sys.stderr)  # the generator's bar only on a terminal
        if lines:
            _say("scene", f"making the synthetic scene ({agents} agents x {frames} frames) in {root}, once (cached)")
        t0 = time.monotonic()
        generate_dataset(root, progress=progress and not lines, **settings)
        if lines:
            _say("scene", f"ready in {format_duration(time.monotonic() - t0)}")
    return root


def ablation_scenes(datasets: list[Path], seeds: str | None, agents: int, frames: int, make: bool = True) -> list[tuple[str, Path, int | None]]:
    """(name, folder, config seed) of each scene of an ablation over several: the demo scene of each
    of the comma-separated `seeds` (made and cached unless `make` is False), else each dataset folder
    with the config's seed. Exactly one of the two must be given."""
    if bool(datasets) == bool(seeds):
        raise ValueError("ablation: give --dataset (one or more) or --seeds, not both and not neither")
    if not seeds:
        return [(d.name, d, None) for d in datasets]
    try:
        seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"ablation: --seeds {seeds!r} is not a comma-separated list of integers") from None
    return [(f"seed{s}", (demo_scene if make else demo_scene_path)(agents, frames, seed=s), s) for s in seed_list]


def run_demo(agents: int = 2, frames: int = 300, out: Path = Path("runs/demo-2a"), overrides: list[str] | None = None,
             progress: bool = True, seed: int = 0) -> dict:
    from cokoslam.config import load_config

    scene = demo_scene(agents, frames, progress, seed)
    # The CPU default's protocol as it is (every frame, mapped at 320x240, configs/synthetic.yaml);
    # `--set key=value` overrides any of it. The seed picks the scene and the agents' random streams.
    cfg = load_config("synthetic", [f"dataset.path={scene}", f"seed={seed}", *(overrides or [])])
    return run_and_evaluate(cfg, out, progress=progress)


def run_agents_locally(cfg: CokoConfig, out_dir: Path, progress: bool = True) -> list[dict]:
    """Run the configured agents one after another in this process; evaluate each against its
    ground truth (offline, after the run) and write agent_<id>/eval.json. Returns summary rows."""
    from cokoslam.agent.agent import render_config
    from cokoslam.agent.run import load_configured_dataset, run_agent
    from cokoslam.config.loader import dump_config
    from cokoslam.evaluation.agent_eval import submap_render_metrics, trajectory_ate_cm

    ds = load_configured_dataset(cfg)
    ids = cfg.agents if cfg.agents is not None else sorted(ds.agents)
    missing = [i for i in ids if i not in ds.agents]
    if missing:
        raise ValueError(f"agents {missing} not in the dataset (it has {sorted(ds.agents)})")
    start_live_view(cfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out_dir / "config.yaml")
    run_id = out_dir.name
    rows = []
    for agent_id in ids:
        seq = ds.agents[agent_id]
        result, agent, writer = run_agent(cfg, seq, agent_id, out_dir, run_id, progress=progress)
        metrics = submap_render_metrics(writer.messages, seq, render_config(cfg))
        row = {
            "agent": agent_id, "frames": result.frames, "keyframes": result.keyframes, "submaps": result.submaps,
            "gaussians_sent": result.gaussians_sent, "bytes_sent": result.bytes_sent,
            "ate_rmse_cm": trajectory_ate_cm(agent.poses, seq), "render": metrics.to_dict(),
            "seconds": round(result.seconds, 2), "fps": round(result.frames / result.seconds, 3),
        }
        (result.folder / "eval.json").write_text(json.dumps(row, indent=1))
        rows.append(row)
    (out_dir / "agents.json").write_text(json.dumps(rows, indent=1))
    return rows


def _cell_magic_bytes(run_dir: Path) -> dict | None:
    """MAGiC-SLAM's bytes of a cell whose metrics.json predates bytes.magic_equivalent: computed once
    from its run folder (config, dataset, store) and kept in RUN/magic_bytes.json; None (with a
    warning) when the folder cannot give it."""
    from cokoslam.evaluation.magic_bytes import magic_equivalent_of_run

    cached = run_dir / "magic_bytes.json"
    if cached.is_file():
        return _read_json(cached)
    if not (run_dir / "config.yaml").is_file() or not (run_dir / "store").is_dir():
        log.warning("cell %s: no config.yaml or store/: MAGiC-SLAM's bytes not counted", run_dir.name)
        return None
    try:
        entry = magic_equivalent_of_run(run_dir)
    except (CokoError, OSError, ValueError) as exc:
        log.warning("cell %s: MAGiC-SLAM's bytes not counted (%s)", run_dir.name, exc)
        return None
    write_atomic(cached, json.dumps(entry, indent=1).encode())
    return entry


def run_ablation(cfg_source: str, overrides: list[str], out: Path, modes: tuple[str, ...] = MODES, report_only: bool = False,
                 progress: bool = True, cells: list[str] | None = None) -> list[dict]:
    """Run (or read back) the cells of the grid (`cells`: a subset by name, run in that order), then
    write ablation.json and ablation.md over every cell of the grid that has results."""
    from cokoslam.config import load_config
    from cokoslam.evaluation.ablation import cell_record, format_ablation, grid, magic_entry, select_cells

    out.mkdir(parents=True, exist_ok=True)
    todo = select_cells(grid(modes), cells)
    for i, cell in enumerate(todo):
        if report_only or (out / cell.name / "metrics.json").is_file():
            continue
        print(f"[{i + 1}/{len(todo)}] {cell.name}")
        cfg = load_config(cfg_source, [*overrides, *cell.overrides()])
        run_and_evaluate(cfg, out / cell.name, progress=progress)
    records = []
    for cell in grid(modes):
        metrics_path = out / cell.name / "metrics.json"
        if not metrics_path.is_file():
            log.warning("cell %s: no %s (not run); left out of the table", cell.name, metrics_path)
            continue
        metrics = json.loads(metrics_path.read_text())
        records.append(cell_record(cell, metrics, None if magic_entry(metrics) else _cell_magic_bytes(out / cell.name)))
    write_atomic(out / "ablation.json", json.dumps(records, indent=1).encode())
    write_atomic(out / "ablation.md", format_ablation(records).encode())
    if records:
        from cokoslam.evaluation.ablation import magic_baseline_mb
        from cokoslam.evaluation.plots import ablation_bytes_vs_psnr

        ablation_bytes_vs_psnr(out / "ablation.png", records, magic_baseline_mb(records))
    print(format_ablation(records))
    print(f"plot: {out / 'ablation.png'}")
    return records


def run_ablation_over_scenes(cfg_source: str, overrides: list[str], out: Path, scenes: list[tuple[str, Path, int | None]],
                             modes: tuple[str, ...] = MODES, report_only: bool = False, progress: bool = True,
                             cells: list[str] | None = None) -> list[dict]:
    """The ablation on several scenes (name, dataset folder, config seed or None), each in OUT/<name>/
    as `run_ablation` makes it, then the mean and spread per cell in OUT/ablation_seeds.{json,md}."""
    from cokoslam.evaluation.ablation import format_seed_summary, seed_summary

    names = [name for name, _, _ in scenes]
    if len(set(names)) != len(names):
        raise ValueError(f"ablation: two scenes share a folder name ({names}); each scene's cells go to OUT/<name>/")
    by_scene = {}
    for i, (name, path, seed) in enumerate(scenes):
        print(f"=== scene {i + 1}/{len(scenes)}: {name} ({path})")
        extra = [f"dataset.path={path}"] + ([] if seed is None else [f"seed={seed}"])
        by_scene[name] = run_ablation(cfg_source, [*overrides, *extra], out / name, modes=modes, report_only=report_only,
                                      progress=progress, cells=cells)
    summary = seed_summary(by_scene)
    write_atomic(out / "ablation_seeds.json", json.dumps({"scenes": names, "cells": summary}, indent=1).encode())
    write_atomic(out / "ablation_seeds.md", format_seed_summary(summary, names).encode())
    print(format_seed_summary(summary, names))
    return summary
