"""The `coko` command: a thin typer app over library functions (one library call per command)."""

from __future__ import annotations

import os

# Agents and server share a few cores: OpenMP threads that spin at barriers while their partner is
# descheduled make every parallel region crawl (measured: 29 ms -> 70-440 ms per rasterizer step).
# Passive waiting must be chosen before the OpenMP runtime starts, i.e. before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import logging  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated, Optional  # noqa: E402

import typer  # noqa: E402

from cokoslam import __version__  # noqa: E402
from cokoslam.errors import CokoError  # noqa: E402
from cokoslam.transport import DEFAULT_ENDPOINT  # noqa: E402  (a constant: nothing heavy)

app = typer.Typer(
    name="coko",
    help="Coko-SLAM: multi-agent RGB-D Gaussian-splatting SLAM with compact submaps.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
dataset_app = typer.Typer(help="Inspect datasets.", no_args_is_help=True)
config_app = typer.Typer(help="Inspect configurations.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
app.add_typer(config_app, name="config")

_state = {"debug": False}


def _version_callback(value: bool) -> None:
    if value:
        from cokoslam.rasterizer import available_backends

        typer.echo(f"coko-slam {__version__} (backends: {', '.join(available_backends())})")
        raise typer.Exit()


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks and debug logs.")] = False,
    version: Annotated[
        Optional[bool],
        typer.Option("--version", callback=_version_callback, is_eager=True, help="Print the version and check the native module."),
    ] = None,
) -> None:
    _state["debug"] = debug
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT like 320x240, got {text!r}") from None
    return w, h


LIVE_HELP = "Live view in Rerun (needs the rerun-sdk package): open the viewer and record RUN/live.rrd; the same as --set live.enabled=true --set live.viewer=spawn."


def _live_overrides(live: bool) -> list[str]:
    """--live as config overrides, put before --set so that --set live.viewer=web still wins."""
    return ["live.enabled=true", "live.viewer=spawn"] if live else []


def _load(config: str, dataset: Optional[Path], set_: Optional[list[str]], preset: Optional[str] = None, live: bool = False):
    from cokoslam.config import load_config
    from cokoslam.config.presets import preset_overrides

    overrides = preset_overrides(preset) + _live_overrides(live) + list(set_ or [])
    if dataset is not None:
        overrides.append(f"dataset.path={dataset}")
    return load_config(config, overrides)


@app.command()
def run(
    config: Annotated[str, typer.Argument(help="Shipped config name (e.g. synthetic) or YAML path.")],
    dataset: Annotated[Optional[Path], typer.Option(help="Dataset folder (overrides dataset.path).")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Run folder (default runs/<config>-<time>).")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override KEY=VALUE (repeatable).")] = None,
    agents_only: Annotated[bool, typer.Option("--agents-only", help="No server: run the agents one after another in this process and evaluate each alone.")] = False,
    preset: Annotated[Optional[str], typer.Option(help="Apply a named set of overrides before --set (magic: the MAGiC-SLAM-like baseline).")] = None,
    live: Annotated[bool, typer.Option("--live", help=LIVE_HELP)] = False,
) -> None:
    """A whole multi-agent run on this machine: a server and one process per agent over Zenoh on
    loopback, then the evaluation (metrics.json, report.md, plots/).

    Example: coko run synthetic --dataset out/demo_scene --set agents=[0,1]
    """
    import time

    cfg = _load(config, dataset, set_, preset, live)
    out = out or Path("runs") / f"{cfg.name}{'-' + preset if preset else ''}-{time.strftime('%Y%m%d-%H%M%S')}"
    if agents_only:
        _run_agents_only(cfg, out)
        return
    from cokoslam.launch import run_and_evaluate

    run_and_evaluate(cfg, out)


def _run_agents_only(cfg, out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    from cokoslam.launch import run_agents_locally

    rows = run_agents_locally(cfg, out)
    table = Table(title=f"{cfg.name}: {out}")
    for col in ("agent", "frames", "keyframes", "submaps", "Gaussians", "MB sent", "ATE [cm]", "PSNR [dB]", "SSIM", "depth L1 [cm]", "fps"):
        table.add_column(col, justify="right")
    for r in rows:
        m = r["render"]
        fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
        table.add_row(str(r["agent"]), str(r["frames"]), str(r["keyframes"]), str(r["submaps"]), str(r["gaussians_sent"]),
                      f"{r['bytes_sent'] / 1e6:.2f}", fmt(r["ate_rmse_cm"], ".2f"), fmt(m["psnr"], ".2f"), fmt(m["ssim"], ".3f"),
                      fmt(m["depth_l1_cm"], ".2f"), f"{r['fps']:.2f}")
    Console(width=160).print(table)


@app.command()
def demo(
    agents: Annotated[int, typer.Option(min=1, max=3, help="Number of agents (the synthetic path planner makes up to 3).")] = 2,
    out: Annotated[Optional[Path], typer.Option(help="Run folder (default runs/demo-<agents>a).")] = None,
    frames: Annotated[int, typer.Option(min=20, help="Frames per agent in the synthetic scene.")] = 300,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override KEY=VALUE (repeatable).")] = None,
    preset: Annotated[Optional[str], typer.Option(help="Apply a named set of overrides before --set (magic: the MAGiC-SLAM-like baseline).")] = None,
    live: Annotated[bool, typer.Option("--live", help=LIVE_HELP)] = False,
    seed: Annotated[int, typer.Option(min=0, help="Scene seed: another room and other paths (and the agents' random streams).")] = 0,
) -> None:
    """The embedded default: make (or reuse) a synthetic multi-agent scene, run a server and one
    process per agent over Zenoh on loopback, merge, evaluate, print the tables, write the report.
    Progress: a bar per agent on a terminal; piped or redirected, a line per agent and one for the
    server every 5 s.

    Example: coko demo --agents 3 --out runs/demo3
    """
    from cokoslam.launch import run_demo

    from cokoslam.config.presets import preset_overrides

    default_out = Path("runs") / f"demo-{agents}a{'-' + preset if preset else ''}{f'-s{seed}' if seed else ''}"
    run_demo(agents=agents, frames=frames, out=out or default_out, overrides=preset_overrides(preset) + _live_overrides(live) + list(set_ or []),
             seed=seed)


@app.command()
def server(
    listen: Annotated[str, typer.Option(help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447.")] = DEFAULT_ENDPOINT,
    out: Annotated[Path, typer.Option(help="Run folder: submap store, map, trajectories, server.json.")] = Path("runs/server"),
    config: Annotated[str, typer.Option(help="Shipped config name or YAML path (server, registration, pose_graph, merge sections).")] = "synthetic",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override KEY=VALUE (repeatable).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the submaps already in OUT/store (after a crash).")] = False,
    expect: Annotated[Optional[int], typer.Option(min=1, help="Merge only once this many agents are done (default: every agent seen).")] = None,
    run_id: Annotated[Optional[str], typer.Option(help="Accept only this run id (default: any).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress (else bars on a terminal, a line every 5 s when stderr is not one).")] = False,
    zenoh_config: Annotated[Optional[Path], typer.Option("--zenoh-config", help="Zenoh JSON5 config merged under ours (TLS, auth, access control; docs/deployment.md).")] = None,
    live: Annotated[bool, typer.Option("--live", help=LIVE_HELP)] = False,
    merge_threads: Annotated[Optional[int], typer.Option(min=1, help="Threads for the final merge and refinement, once every agent is done (default: as started, OMP_NUM_THREADS). `coko run` passes every core: the agents' cores are free by then.")] = None,
) -> None:
    """The server alone: store and register submaps as they arrive, merge when every agent is done.
    Signed messages: set transport.hmac_secret_file or COKO_HMAC_SECRET (docs/deployment.md).

    Example: coko server --listen tcp/0.0.0.0:7447 --out runs/field --expect 2
    """
    from cokoslam.server.node import run_server

    cfg = _load(config, None, set_, live=live)
    summary = run_server(cfg, listen, out, resume=resume, expect=expect, run_id=run_id, progress=not quiet, zenoh_config=zenoh_config,
                         merge_threads=merge_threads)
    typer.echo(f"merged agents {summary['merged_agents']}, unmerged {summary['unmerged_agents']}, "
               f"loops {summary['loops_accepted']}/{summary['loops_proposed']}; map: {out / 'map.ply'}")


@app.command()
def agent(
    connect: Annotated[str, typer.Option(help="The server's Zenoh endpoint, e.g. tcp/192.168.1.10:7447.")],
    config: Annotated[str, typer.Option(help="Shipped config name or YAML path.")],
    agent_id: Annotated[int, typer.Option("--agent", min=0, help="Which agent of the dataset this is.")],
    dataset: Annotated[Optional[Path], typer.Option(help="Dataset folder (overrides dataset.path).")] = None,
    out: Annotated[Path, typer.Option(help="Folder for this agent's own outputs (agent_<id>/ inside).")] = Path("runs/agent"),
    run_id: Annotated[str, typer.Option(help="Run id shared with the server.")] = "coko",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override KEY=VALUE (repeatable).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress (else a bar on a terminal, a line every 5 s when stderr is not one).")] = False,
    zenoh_config: Annotated[Optional[Path], typer.Option("--zenoh-config", help="Zenoh JSON5 config merged under ours (TLS, auth; docs/deployment.md).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from OUT/agent_<id>/checkpoint.json after a crash (re-sends unacknowledged submaps; redoes the work since the last finished submap).")] = False,
) -> None:
    """One agent alone (on a robot): track, map, and stream compact submaps to the server.
    Signed messages: set transport.hmac_secret_file or COKO_HMAC_SECRET (docs/deployment.md).

    Example: coko agent --connect tcp/192.168.1.10:7447 --config synthetic --dataset scene --agent 1
    """
    from cokoslam.agent.node import run_agent_node
    from cokoslam.agent.run import load_configured_dataset

    cfg = _load(config, dataset, set_)
    ds = load_configured_dataset(cfg)
    if agent_id not in ds.agents:
        raise ValueError(f"agent {agent_id} is not in {cfg.dataset.path} (it has {sorted(ds.agents)})")
    result = run_agent_node(cfg, ds.agents[agent_id], agent_id, connect, out, run_id, progress=not quiet, zenoh_config=zenoh_config,
                            resume=resume)
    typer.echo(f"agent {agent_id}: {result.frames} frames, {result.keyframes} keyframes, {result.submaps} submaps, "
               f"{result.bytes_sent / 1e6:.2f} MB of submaps, {result.seconds:.0f} s")


@app.command()
def ablation(
    config: Annotated[str, typer.Argument(help="Shipped config name (e.g. synthetic) or YAML path.")],
    out: Annotated[Path, typer.Option(help="Folder for the cells' runs, ablation.json, ablation.md and ablation.png.")],
    dataset: Annotated[Optional[list[Path]], typer.Option(help="Dataset folder; repeat it for several scenes (mean and spread over them).")] = None,
    seeds: Annotated[Optional[str], typer.Option(help="Instead of --dataset: the demo's synthetic scene for each of these seeds, comma-separated (e.g. 0,1,2; made once and cached), each run with that config seed.")] = None,
    agents: Annotated[int, typer.Option(min=1, help="With --seeds: agents of each scene.")] = 2,
    frames: Annotated[int, typer.Option(min=10, help="With --seeds: frames per agent.")] = 300,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override KEY=VALUE for every cell (repeatable).")] = None,
    modes: Annotated[str, typer.Option(help="Transmission modes, comma-separated.")] = "pcd,rd,cd",
    report_only: Annotated[bool, typer.Option("--report-only", help="Only re-make the tables from the cells already run.")] = False,
    cells: Annotated[Optional[str], typer.Option(help="Run only these cells, in this order (e.g. pcd-noK-noC,rd-K-C); the table shows every cell with results.")] = None,
) -> None:
    """The paper's ablation grid {pcd, rd, cd} x keyframing x compaction: one whole run per cell
    (cells already run are read back), then one table of MB per agent with PSNR per cell. With
    several scenes (--dataset repeated, or --seeds), each scene's grid goes to OUT/<scene>/ and
    OUT/ablation_seeds.md has the mean and spread per cell.

    Example: coko ablation synthetic --dataset out/demo_scene --out runs/ablation --set dataset.stride=2
    Example: coko ablation synthetic --seeds 0,1,2 --cells pcd-noK-noC,rd-K-C --out runs/ablation-seeds
    """
    from cokoslam.launch import ablation_scenes, run_ablation, run_ablation_over_scenes

    kwargs = dict(modes=tuple(m.strip() for m in modes.split(",") if m.strip()), report_only=report_only,
                  cells=[c.strip() for c in cells.split(",") if c.strip()] if cells else None)
    if dataset and len(dataset) == 1 and not seeds:  # one scene: its grid straight in OUT/
        run_ablation(config, list(set_ or []) + [f"dataset.path={dataset[0]}"], out, **kwargs)
    else:  # --report-only reads results back, it makes no scene
        run_ablation_over_scenes(config, list(set_ or []), out, ablation_scenes(dataset or [], seeds, agents, frames, make=not report_only),
                                 **kwargs)


@app.command("eval")
def eval_(
    run_dir: Annotated[Path, typer.Argument(help="A finished run folder.")],
    dataset: Annotated[Optional[Path], typer.Option(help="Dataset folder (default: the run's config).")] = None,
) -> None:
    """Compute metrics for a finished run against ground truth; writes metrics.json, report.md, plots/.

    Example: coko eval runs/demo-2a
    """
    from cokoslam.evaluation.report import format_table
    from cokoslam.evaluation.run_eval import evaluate_run

    metrics = evaluate_run(run_dir, dataset)
    typer.echo(format_table(metrics))


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="A finished run folder (with map.ply).")],
    format_: Annotated[str, typer.Option("--format", help="ply (Inria 3DGS layout) or splat (antimatter15 WebGL viewer).")] = "ply",
    out: Annotated[Optional[Path], typer.Option(help="Output file (default RUN_DIR/export/map.<format>).")] = None,
) -> None:
    """Export the merged map for 3DGS viewers.

    Example: coko export runs/demo-2a --format splat --out demo.splat
    """
    from cokoslam.export import export_map

    path = export_map(run_dir, format_, out)
    typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")


@app.command()
def view(
    run_dir: Annotated[Path, typer.Argument(help="A finished run folder (with map.ply).")],
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port to serve on.")] = 8080,
    host: Annotated[str, typer.Option(help="Address to listen on (0.0.0.0 to reach it from other machines).")] = "127.0.0.1",
) -> None:
    """Show the merged map and the agents' keyframe trajectories in the browser (needs the [view] extra).

    Example: coko view runs/demo-2a --port 8080, then open http://127.0.0.1:8080
    """
    from cokoslam.viewer import serve_run

    serve_run(run_dir, host=host, port=port)


@app.command()
def synth(
    out: Annotated[Path, typer.Argument(help="Output folder (ReplicaMultiagent layout).")],
    agents: Annotated[int, typer.Option(help="Number of agents.")] = 2,
    frames: Annotated[int, typer.Option(help="Frames per agent.")] = 300,
    size: Annotated[str, typer.Option(help="Frame size WIDTHxHEIGHT.")] = "320x240",
    seed: Annotated[int, typer.Option(help="Scene and path seed (deterministic).")] = 0,
    noise: Annotated[bool, typer.Option("--noise", help="Add Kinect-like depth noise and dropout.")] = False,
    reuse: Annotated[bool, typer.Option("--reuse", help="Keep an existing dataset made with the same settings.")] = False,
    test_views: Annotated[int, typer.Option(min=0, help="Held-out test views per agent, off its path (agent_<i>/test).")] = 20,
) -> None:
    """Write a synthetic multi-agent RGB-D dataset with exact ground truth.

    Example: coko synth out/scene --agents 3 --frames 200 --size 320x240 --seed 1
    """
    from cokoslam.synth import generate_dataset, matches_manifest

    width, height = _parse_size(size)
    if reuse and matches_manifest(out, agents=agents, frames=frames, width=width, height=height, seed=seed, depth_noise=noise,
                                  test_views=test_views):
        typer.echo(f"reusing {out} (same settings)")
        return
    summary = generate_dataset(out, agents=agents, frames=frames, width=width, height=height, seed=seed, depth_noise=noise,
                               test_views=test_views)
    typer.echo(f"wrote {summary.agents} agents x {summary.frames} frames at {width}x{height} to {out} in {summary.seconds:.1f} s")
    typer.echo(f"  contact sheet: {summary.contact_sheet}\n  trajectories:  {summary.topview}")


@dataset_app.command("info")
def dataset_info(
    path: Annotated[Path, typer.Argument(help="Dataset folder, ROS bag (.bag, .mcap, ROS 2 bag folder) or folder of bags.")],
    kind: Annotated[str, typer.Option(help="Loader name, or auto to detect it.")] = "auto",
    resize: Annotated[Optional[str], typer.Option(help="Downscale to WIDTHxHEIGHT.")] = None,
    stride: Annotated[int, typer.Option(min=1, help="Use every k-th frame.")] = 1,
    frame_limit: Annotated[Optional[int], typer.Option(min=1, help="At most this many frames per agent.")] = None,
    depth_scale: Annotated[Optional[float], typer.Option(help="Raw depth units per metre (overrides the loader's).")] = None,
    intrinsics: Annotated[Optional[str], typer.Option(help="fx,fy,cx,cy for folders that ship none.")] = None,
    option: Annotated[
        Optional[list[str]],
        typer.Option("--option", "-o", help="Loader option KEY=VALUE (repeatable, YAML value), e.g. rgb_topic=/camera/color/image_raw."),
    ] = None,
) -> None:
    """Summarise a dataset: agents, frames, intrinsics, depth range, ground truth. For a ROS bag, first
    its topics (type, count, rate, encoding, size), then the rgb/depth association per agent.

    Example: coko dataset info ../shared/data/icl_livingroom1_micro --resize 160x120

    Example: coko dataset info my.bag -o gt_frame=camera_color_optical_frame
    """
    from cokoslam.datasets import describe, detect_kind, load_dataset

    kwargs = {**_loader_kwargs(depth_scale, intrinsics), **_loader_options(option)}
    if (detect_kind(path) if kind == "auto" else kind) == "rosbag":
        from cokoslam.datasets import rosbag

        inventories = rosbag.scan_bags(path, kwargs.get("bags"))
        for inventory in inventories:
            typer.echo(rosbag.format_inventory(inventory))
        kwargs["inventories"] = inventories
        kind = "rosbag"
    ds = load_dataset(kind, path, resize=resize, stride=stride, frame_limit=frame_limit, **kwargs)
    typer.echo(describe(ds))


def _loader_options(options: list[str] | None) -> dict:
    import yaml

    kwargs: dict = {}
    for item in options or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise typer.BadParameter(f"--option expects KEY=VALUE, got {item!r}")
        kwargs[key.strip()] = yaml.safe_load(value)
    return kwargs


def _loader_kwargs(depth_scale: float | None, intrinsics: str | None) -> dict:
    kwargs: dict = {}
    if depth_scale is not None:
        kwargs["depth_scale"] = depth_scale
    if intrinsics is not None:
        try:
            fx, fy, cx, cy = (float(v) for v in intrinsics.split(","))
        except ValueError:
            raise typer.BadParameter(f"--intrinsics expects fx,fy,cx,cy, got {intrinsics!r}") from None
        kwargs.update(fx=fx, fy=fy, cx=cx, cy=cy)
    return kwargs


@config_app.command("dump")
def config_dump(
    config: Annotated[str, typer.Argument(help="Shipped config name (e.g. synthetic) or YAML path.")],
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override KEY=VALUE (repeatable).")] = None,
) -> None:
    """Print the resolved configuration (all keys, defaults included).

    Example: coko config dump synthetic --set tracking.iterations=20
    """
    from cokoslam.config import dump_config, load_config

    typer.echo(dump_config(load_config(config, set_ or [])), nl=False)


@config_app.command("list")
def config_list() -> None:
    """List the shipped configs."""
    from cokoslam.config import shipped_config_names

    for name in shipped_config_names():
        typer.echo(name)


bench_app = typer.Typer(help="Benchmarks (tables with ratios against a baseline in the same run).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("raster")
def bench_raster(
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON rows instead of a table.")] = False,
    quick: Annotated[bool, typer.Option("--quick", help="Only the 50k Gaussians / 320x240 case.")] = False,
    threads: Annotated[int, typer.Option(help="Native threads (0 = all cores).")] = 0,
) -> None:
    """Rasterizer benchmark: forward and forward+backward, cpu vs torch backends.

    Example: coko bench raster --json > raster.json
    """
    import json

    from cokoslam.rasterizer.benchmark import DEFAULT_RESOLUTIONS, DEFAULT_SIZES, format_table, run_raster_benchmark

    sizes, resolutions = ((50_000,), ((320, 240),)) if quick else (DEFAULT_SIZES, DEFAULT_RESOLUTIONS)
    rows = run_raster_benchmark(sizes=sizes, resolutions=resolutions, num_threads=threads, torch_max_gaussians=50_000)
    typer.echo(json.dumps(rows, indent=2) if json_out else format_table(rows))


def main() -> None:
    """Console entry point: library errors become one line on stderr and exit code 2.

    CokoError is ours; ValueError is what library functions raise for bad arguments, and OSError
    what the file system raises. Everything else is a bug and keeps its traceback.
    """
    try:
        app()
    except (CokoError, ValueError, OSError) as exc:
        if _state["debug"]:
            raise
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":  # pragma: no cover
    main()
