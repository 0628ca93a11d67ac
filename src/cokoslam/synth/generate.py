"""Write a synthetic multi-agent RGB-D dataset in the ReplicaMultiagent layout.

OUT/manifest.json
OUT/agent_<i>/results/frame%06d.jpg   RGB, JPEG quality 95 (BGR on disk, as cv2 writes it)
OUT/agent_<i>/results/depth%06d.png   uint16, round(depth_m * 6553.5), 0 = invalid
OUT/agent_<i>/traj.txt                per frame one row-major 4x4 camera-to-world pose, world frame
OUT/agent_<i>/test/results/, test/traj.txt   held-out test views of the agent (`synth.test_views`):
                                      the same files, at poses off its path; never given to an agent
OUT/contact_sheet.png, OUT/trajectories_topview.png

Depth that cannot be stored (10 m and beyond: 65535 / 6553.5 = 10.0) is written as 0 (invalid)
rather than saturated, so no pixel carries a wrong depth; the room is small enough that this
does not happen with the default scene.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import re
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEPTH_SCALE = 6553.5
MAX_DEPTH_M = 65535 / DEPTH_SCALE  # 10.0
MAX_AGENTS = 8
MIN_SIZE = (32, 24)
MAX_SIZE = (4096, 4096)
SAMPLES_PER_AGENT = 4  # frames per agent on the contact sheet
_CHUNK = 25  # frames per rendering task
TEST_VIEWS = 20  # held-out test views per agent (the default)
_TEST_FOLDER = "test"
_OWNED = ("manifest.json", "contact_sheet.png", "trajectories_topview.png")


@dataclass(frozen=True)
class SynthSummary:
    out_dir: Path
    agents: int
    frames: int
    width: int
    height: int
    seconds: float  # wall time of the whole generation
    manifest: Path
    contact_sheet: Path
    topview: Path


def encode_depth(depth: np.ndarray) -> np.ndarray:
    """Depth [H, W] metres (0 = invalid) -> uint16 [H, W] in units of 1 / 6553.5 m."""
    valid = (depth > 0) & (depth < MAX_DEPTH_M) & np.isfinite(depth)
    out = np.zeros(depth.shape, np.uint16)
    out[valid] = np.round(depth[valid].astype(np.float64) * DEPTH_SCALE).astype(np.uint16)
    return out


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _check_args(out_dir: Path, agents: int, frames: int, width: int, height: int, seed: int, workers) -> None:
    if not _is_int(agents) or not 1 <= agents <= MAX_AGENTS:
        raise ValueError(f"agents must be an integer from 1 to {MAX_AGENTS}, got {agents!r}")
    if not _is_int(frames) or frames < 2:
        raise ValueError(f"frames must be an integer of at least 2, got {frames!r}")
    if not (_is_int(width) and _is_int(height)
            and MIN_SIZE[0] <= width <= MAX_SIZE[0] and MIN_SIZE[1] <= height <= MAX_SIZE[1]):
        raise ValueError(f"image size must be between {MIN_SIZE[0]}x{MIN_SIZE[1]} and "
                         f"{MAX_SIZE[0]}x{MAX_SIZE[1]} pixels, got {width!r}x{height!r}")
    if workers is not None and (not _is_int(workers) or workers < 1):
        raise ValueError(f"workers must be a positive integer or None, got {workers!r}")
    if not _is_int(seed) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"output path {out_dir} exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not is_synth_output(out_dir):
        raise ValueError(f"output folder {out_dir} is not empty and is not a coko-synth dataset; "
                         "choose an empty or new folder")


def is_synth_output(folder: Path) -> bool:
    """True when `folder` holds a manifest.json written by this generator."""
    try:
        return json.loads((folder / "manifest.json").read_text()).get("format") == "coko-synth"
    except (OSError, ValueError, AttributeError):
        return False


def matches_manifest(out_dir: Path, *, agents: int, frames: int, width: int, height: int, seed: int, depth_noise: bool,
                     test_views: int = TEST_VIEWS) -> bool:
    """True when `out_dir` holds a complete synth output made with exactly these settings (for reuse)."""
    path = Path(out_dir) / "manifest.json"
    if not path.is_file():
        return False
    try:
        m = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    wanted = {"format": "coko-synth", "seed": seed, "width": width, "height": height, "frames": frames, "depth_noise": depth_noise,
              "test_views": test_views}
    return all(m.get(k) == v for k, v in wanted.items()) and len(m.get("agents", [])) == agents


def _clear_previous(out_dir: Path) -> None:
    """Remove what an earlier run wrote (agent folders, manifest, plots); leave anything else."""
    for child in out_dir.iterdir():
        if child.is_dir() and re.fullmatch(r"agent_\d+", child.name):
            shutil.rmtree(child)
        elif child.name in _OWNED:
            child.unlink()


@dataclass(frozen=True)
class _Chunk:
    """Frames [start, stop) of one agent: everything a worker needs to render and write them."""

    seed: int
    width: int
    height: int
    depth_noise: bool
    agent: int
    start: int
    stop: int
    poses: np.ndarray  # [stop - start, 4, 4]
    results: Path
    samples: tuple[int, ...]  # frame indices to hand back for the contact sheet
    noise_stream: int = 3  # random stream of the depth noise: the agent's frames and its test views differ


_WORKER_RENDERER = None  # the Renderer of a worker process, made once by _init_worker


def _init_worker(seed: int, width: int, height: int, offsets: np.ndarray, atlas: np.ndarray) -> None:
    from cokoslam.synth.render import Camera, Renderer
    from cokoslam.synth.scene import build_scene

    global _WORKER_RENDERER
    _WORKER_RENDERER = Renderer(build_scene(seed), Camera.for_size(width, height))
    _WORKER_RENDERER.texturer.load_baked(offsets, atlas)


def _render_chunk(chunk: _Chunk, renderer=None, on_frame=None) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """Render and write one chunk; return [(agent, frame, rgb, depth metres)] of its sample frames.

    Every frame depends only on (seed, agent, frame index), so chunks may run in any order or
    process and the files are still identical.
    """
    import cv2

    from cokoslam.synth.render import depth_noise as corrupt

    renderer = renderer or _WORKER_RENDERER
    samples = []
    for i, T_wc in zip(range(chunk.start, chunk.stop), chunk.poses):
        rgb, depth, hits = renderer.render(T_wc)
        if chunk.depth_noise:
            depth = corrupt(depth, hits.cos_incidence, np.random.default_rng([chunk.seed, chunk.noise_stream, chunk.agent, i]))
        depth_png = encode_depth(depth)
        # cv2 reports failure only by returning False: raise rather than leave a missing frame.
        for name, image, params in ((f"frame{i:06d}.jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95]),
                                    (f"depth{i:06d}.png", depth_png, [cv2.IMWRITE_PNG_COMPRESSION, 1])):
            if not cv2.imwrite(str(chunk.results / name), image, params):
                raise OSError(f"could not write {chunk.results / name}")
        if i in chunk.samples:
            samples.append((chunk.agent, i, rgb, depth_png.astype(np.float32) / np.float32(DEPTH_SCALE)))
        if on_frame is not None:
            on_frame()
    return samples


def _auto_workers(total_frames: int) -> int:
    # Worker start-up (imports, scene, texture baking) costs a few seconds: only worth it for long runs.
    return 1 if total_frames < 240 else max(1, min(2, os.cpu_count() or 1))


def generate_dataset(
    out_dir: Path,
    agents: int = 2,
    frames: int = 300,
    width: int = 320,
    height: int = 240,
    seed: int = 0,
    depth_noise: bool = False,
    progress: bool = True,
    *,
    test_views: int = TEST_VIEWS,
    workers: int | None = None,
) -> SynthSummary:
    """Render `agents` RGB-D sequences of `frames` frames of the procedural room for `seed`.

    The same arguments always give byte-identical files, whatever `workers` is (rendering
    processes; None = 2 for long runs when the machine has 2 cores, else 1). An output folder
    from an earlier run is overwritten; any other non-empty folder is refused (ValueError).
    `test_views` held-out views per agent go to agent_<i>/test (0: none).
    Over 80 lines: plan the paths and test views, render (here or in worker processes), write the
    manifest and plots, as one sequence that reads in order.
    """
    from tqdm import tqdm

    from cokoslam.synth.paths import plan_paths
    from cokoslam.synth.plots import contact_sheet, topview
    from cokoslam.synth.render import Camera, Renderer
    from cokoslam.synth.scene import build_scene
    from cokoslam.synth.test_views import plan_test_views

    out_dir = Path(out_dir)
    _check_args(out_dir, agents, frames, width, height, seed, workers)
    if not _is_int(test_views) or test_views < 0:
        raise ValueError(f"test_views must be a non-negative integer, got {test_views!r}")
    t0 = time.perf_counter()
    if out_dir.is_dir():
        _clear_previous(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    scene = build_scene(seed)
    camera = Camera.for_size(width, height)
    paths = plan_paths(scene, agents, frames, seed)
    sample_ids = tuple(int(i) for i in np.unique(np.linspace(0, frames - 1, SAMPLES_PER_AGENT).round()))
    chunks, tests = [], []
    for agent, path in enumerate(paths):
        folder = out_dir / f"agent_{agent}"
        (folder / "results").mkdir(parents=True)
        np.savetxt(folder / "traj.txt", path.poses.reshape(frames, 16), fmt="%.9e")
        for start in range(0, frames, _CHUNK):
            stop = min(frames, start + _CHUNK)
            chunks.append(_Chunk(int(seed), int(width), int(height), bool(depth_noise), agent, start, stop,
                                 path.poses[start:stop], folder / "results", sample_ids))
        tv = plan_test_views(scene, path.poses, int(test_views), int(seed), agent)
        tests.append(tv)
        if len(tv.poses):
            (folder / _TEST_FOLDER / "results").mkdir(parents=True)
            np.savetxt(folder / _TEST_FOLDER / "traj.txt", tv.poses.reshape(-1, 16), fmt="%.9e")
            chunks.append(_Chunk(int(seed), int(width), int(height), bool(depth_noise), agent, 0, len(tv.poses),
                                 tv.poses, folder / _TEST_FOLDER / "results", (), noise_stream=4))
    total = agents * frames + sum(len(tv.poses) for tv in tests)

    n_workers = _auto_workers(total) if workers is None else int(workers)
    samples = []
    with tqdm(total=total, desc="coko synth", unit="frame", disable=not progress) as bar:
        renderer = Renderer(scene, camera)
        if n_workers == 1:
            for chunk in chunks:
                samples += _render_chunk(chunk, renderer, on_frame=lambda: bar.update(1))
        else:
            # Bake the textures once here rather than in every worker; spawn, not fork: a forked
            # copy of Open3D's thread pools can deadlock.
            baked = renderer.texturer.bake_all()
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=context, initializer=_init_worker,
                                     initargs=(int(seed), int(width), int(height), *baked)) as pool:
                futures = {pool.submit(_render_chunk, chunk): chunk for chunk in chunks}
                for future in as_completed(futures):
                    samples += future.result()
                    bar.update(futures[future].stop - futures[future].start)
    samples.sort(key=lambda s: (s[0], s[1]))
    per_agent = [[(i, rgb, depth) for a, i, rgb, depth in samples if a == agent] for agent in range(agents)]

    manifest = {
        "format": "coko-synth",
        "version": 1,
        "seed": int(seed),
        "width": int(width),
        "height": int(height),
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
        "depth_scale": DEPTH_SCALE,
        "frames": int(frames),
        "depth_noise": bool(depth_noise),
        "test_views": int(test_views),
        "agents": [
            {"id": a, "folder": f"agent_{a}", "T_world_first": p.poses[0].tolist(),
             **({"test_folder": f"agent_{a}/{_TEST_FOLDER}", "test_source_frames": tv.source_frames.tolist(),
                 "test_coverage": np.round(tv.coverage, 3).tolist()} if len(tv.poses) else {})}
            for a, (p, tv) in enumerate(zip(paths, tests))
        ],
        "scene": scene.describe(),
    }
    sheet = contact_sheet(out_dir / "contact_sheet.png", per_agent)
    top = topview(out_dir / "trajectories_topview.png", scene, paths)
    manifest_path = out_dir / "manifest.json"
    manifest_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return SynthSummary(out_dir, int(agents), int(frames), int(width), int(height),
                        time.perf_counter() - t0, manifest_path, sheet, top)
