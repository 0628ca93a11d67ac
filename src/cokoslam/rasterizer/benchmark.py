"""Rasterizer benchmark: cpu vs torch backends on a SLAM-like room scene.

`run_raster_benchmark` measures each (backend, N, resolution) case in a fresh subprocess so that
peak memory can be read per case: peak resident set size (VmHWM, reset through
/proc/self/clear_refs) minus the resident size just before the first forward+backward, i.e. the
memory one cold forward+backward needs on top of the scene itself. Timings are best-of and
median over `repeats` runs after one warm-up.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from typing import Any

import torch

from cokoslam.geometry.torch_ops import rotmat_to_quat
from cokoslam.rasterizer.camera import Camera

DEFAULT_SIZES = (10_000, 50_000, 200_000)
DEFAULT_RESOLUTIONS = ((160, 120), (320, 240), (640, 480))

# The room, in a world frame with y down: x in [-3, 3], y in [-1.4, 1.4] (floor at +1.4), z in [-3, 3].
_ROOM_MIN = (-3.0, -1.4, -3.0)
_ROOM_MAX = (3.0, 1.4, 3.0)
# Furniture as boxes (min corner, max corner): a table, a cabinet, a sofa, a box on the table.
_OBJECTS = (
    ((0.2, 0.65, 1.2), (1.4, 1.4, 2.0)),
    ((-2.8, -0.4, 1.0), (-2.0, 1.4, 2.4)),
    ((-1.6, 0.8, 2.2), (0.0, 1.4, 2.9)),
    ((0.5, 0.35, 1.4), (0.9, 0.65, 1.8)),
)


def _cast(origins: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest hit of rays [M, 3] with the room (from inside) and the furniture. Returns points, normals."""
    lo, hi = torch.tensor(_ROOM_MIN), torch.tensor(_ROOM_MAX)
    safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t_walls = torch.maximum((lo - origins) / safe, (hi - origins) / safe)  # exit distance per axis
    t_best, axis = t_walls.min(dim=-1)
    normal = torch.zeros_like(dirs)
    normal[torch.arange(len(dirs)), axis] = -torch.sign(safe[torch.arange(len(dirs)), axis])
    for bmin, bmax in _OBJECTS:
        bmin_t, bmax_t = torch.tensor(bmin), torch.tensor(bmax)
        t0, t1 = (bmin_t - origins) / safe, (bmax_t - origins) / safe
        t_near, near_axis = torch.minimum(t0, t1).max(dim=-1)
        t_far = torch.maximum(t0, t1).min(dim=-1).values
        hit = (t_near <= t_far) & (t_near > 1e-3) & (t_near < t_best)
        t_best = torch.where(hit, t_near, t_best)
        n_obj = torch.zeros_like(dirs)
        n_obj[torch.arange(len(dirs)), near_axis] = -torch.sign(safe[torch.arange(len(dirs)), near_axis])
        normal = torch.where(hit[:, None], n_obj, normal)
    return origins + t_best[:, None] * dirs, normal


def make_room_scene(
    n: int, width: int, height: int, seed: int = 0, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, Camera]:
    """A mapped room seen from inside: Gaussians on walls, floor, ceiling and furniture.

    85 % lie on surfaces seen from the camera (a margin of 10 % around the image included), 15 %
    on surfaces seen from elsewhere in the room (occluded, behind the camera or off-screen), as in
    a SLAM map. Flat surfels with in-plane standard deviations of 1-3 cm (0.2 cm along the
    normal), opacities 0.3-1, colours of a per-surface albedo with noise. The camera stands
    at (0.3, -0.1, -1.2) looking along +z, so most surfaces are 2-4 m away; fx = 0.8 * width.
    Returns means [N, 3], quats [N, 4], scales [N, 3], opacities [N], colors [N, 3], camera.
    """
    gen = torch.Generator().manual_seed(seed)
    fx = 0.8 * width
    cam_pos = torch.tensor([0.3, -0.1, -1.2])
    yaw = 0.35  # radians, to look into a corner
    R_wc = torch.tensor([[math.cos(yaw), 0.0, math.sin(yaw)], [0.0, 1.0, 0.0], [-math.sin(yaw), 0.0, math.cos(yaw)]])
    n_view = int(round(0.85 * n))
    u = (torch.rand(n_view, generator=gen) * 1.2 - 0.1) * width
    v = (torch.rand(n_view, generator=gen) * 1.2 - 0.1) * height
    d_cam = torch.stack([(u - width / 2) / fx, (v - height / 2) / fx, torch.ones(n_view)], -1)
    d_view = d_cam @ R_wc.T
    d_other = torch.randn(n - n_view, 3, generator=gen)
    origins = torch.cat([cam_pos.expand(n_view, 3), torch.tensor([-1.0, 0.0, 0.5]).expand(n - n_view, 3)])
    points, normals = _cast(origins, torch.cat([d_view, d_other]))

    # Surfel frame: tangent t1, t2 and the normal as the third axis, random in-plane angle.
    helper = torch.where(normals[:, 1:2].abs() > 0.9, torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]))
    t1 = torch.linalg.cross(normals, helper)
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.linalg.cross(normals, t1)
    phi = torch.rand(n, generator=gen) * 2 * math.pi
    a1 = torch.cos(phi)[:, None] * t1 + torch.sin(phi)[:, None] * t2
    a2 = torch.linalg.cross(normals, a1)
    R = torch.stack([a1, a2, normals], dim=-1)  # columns are the Gaussian's axes
    quats = rotmat_to_quat(R)
    s12 = 0.01 + 0.02 * torch.rand(n, 2, generator=gen)
    scales = torch.cat([s12, torch.full((n, 1), 0.002)], dim=-1)
    opacities = 0.3 + 0.7 * torch.rand(n, generator=gen)
    albedo = torch.rand(16, 3, generator=gen) * 0.8 + 0.1
    surface = ((points * 1.7).floor().sum(-1).long() + (normals.abs().argmax(-1) * 5)) % 16
    colors = (albedo[surface] + 0.05 * torch.randn(n, 3, generator=gen)).clamp(0, 1)

    viewmat = torch.eye(4)
    viewmat[:3, :3] = R_wc.T
    viewmat[:3, 3] = -R_wc.T @ cam_pos
    cx, cy = (width - 1) / 2, (height - 1) / 2
    camera = Camera(viewmat.to(dtype), fx=fx, fy=fx, cx=cx, cy=cy, width=width, height=height)
    tensors = (points, quats, scales, opacities, colors)
    return (*(t.to(dtype).contiguous() for t in tensors), camera)  # type: ignore[return-value]


def machine_info(num_threads: int = 0) -> dict[str, Any]:
    """CPU model, cores, threads the cpu backend uses, torch version."""
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    from cokoslam.rasterizer._backend import native_module

    try:
        native = native_module()
        threads, simd = (num_threads or native._max_threads()), native._simd_variant()
    except Exception:  # noqa: BLE001 - a missing native build only blanks these fields
        threads, simd = num_threads, "unavailable"
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "threads": threads,
        "simd": simd,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
    }


def _read_status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def _measure_case(backend: str, n: int, width: int, height: int, repeats: int, num_threads: int) -> dict[str, Any]:
    """One case in this process: peak memory of a cold forward+backward, then the timings."""
    from cokoslam.rasterizer import RasterSettings, render

    if num_threads > 0:
        torch.set_num_threads(num_threads)
    settings = RasterSettings(num_threads=num_threads)
    *tensors, camera = make_room_scene(n, width, height)
    weights = [torch.rand(height, width, 3), torch.rand(height, width), torch.rand(height, width)]

    def fwd_bwd() -> None:
        params = [t.detach().requires_grad_() for t in tensors]
        out = render(*params, camera, settings, backend=backend)
        loss = (out.rgb * weights[0]).sum() + (out.depth * weights[1]).sum() + (out.alpha * weights[2]).sum()
        loss.backward()

    peak_mb = None
    try:
        rss_before = _read_status_kb("VmRSS")
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS
        fwd_bwd()
        peak_mb = (_read_status_kb("VmHWM") - rss_before) / 1024
    except OSError:
        fwd_bwd()

    def timed(fn) -> list[float]:  # noqa: ANN001
        fn()  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
        return times

    def fwd() -> None:
        with torch.no_grad():
            render(*tensors, camera, settings, backend=backend)

    fwd_ms, fwdbwd_ms = timed(fwd), timed(fwd_bwd)
    with torch.no_grad():
        out = render(*tensors, camera, settings, backend=backend)
    vis = out.visible
    return {
        "backend": backend,
        "n": n,
        "width": width,
        "height": height,
        "status": "ok",
        "fwd_ms_best": min(fwd_ms),
        "fwd_ms_median": statistics.median(fwd_ms),
        "fwdbwd_ms_best": min(fwdbwd_ms),
        "fwdbwd_ms_median": statistics.median(fwdbwd_ms),
        "peak_mb": peak_mb,
        "visible": int(vis.sum()),
        "mean_radius_px": float(out.radii[vis].float().mean()) if bool(vis.any()) else 0.0,
        "mean_alpha": float(out.alpha.mean()),
    }


def _case_main() -> None:
    """Entry point of the per-case subprocess: argv[1] is a JSON dict of _measure_case arguments."""
    print(json.dumps(_measure_case(**json.loads(sys.argv[1]))))


def _run_case(
    backend: str, n: int, width: int, height: int, repeats: int, num_threads: int, omp_wait_policy: str | None
) -> dict[str, Any]:
    args = {
        "backend": backend, "n": n, "width": width, "height": height, "repeats": repeats, "num_threads": num_threads
    }
    cmd = [sys.executable, "-c", "from cokoslam.rasterizer.benchmark import _case_main; _case_main()", json.dumps(args)]
    env = dict(os.environ)
    if omp_wait_policy is not None:
        env["OMP_WAIT_POLICY"] = omp_wait_policy
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark case {args} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_raster_benchmark(
    sizes: tuple[int, ...] = DEFAULT_SIZES,
    resolutions: tuple[tuple[int, int], ...] = DEFAULT_RESOLUTIONS,
    backends: tuple[str, ...] = ("cpu", "torch"),
    repeats: int = 5,
    num_threads: int = 0,
    torch_max_gaussians: int | None = None,
    omp_wait_policy: str | None = None,
) -> list[dict[str, Any]]:
    """One row per (backend, N, (width, height)); torch above `torch_max_gaussians` is skipped.

    `omp_wait_policy` ("passive" / "active") sets OMP_WAIT_POLICY in the case subprocesses; None
    keeps this process's environment. On a machine shared with other busy processes, passive
    waiting avoids threads spinning at OpenMP barriers while their partners are descheduled.
    """
    machine = machine_info(num_threads)
    if omp_wait_policy is not None:
        machine["omp_wait_policy"] = omp_wait_policy
    rows = []
    for n in sizes:
        for width, height in resolutions:
            for backend in backends:
                if backend == "torch" and torch_max_gaussians is not None and n > torch_max_gaussians:
                    row = {"backend": backend, "n": n, "width": width, "height": height, "status": "skipped: too slow"}
                else:
                    row = _run_case(backend, n, width, height, repeats, num_threads, omp_wait_policy)
                row["machine"] = machine
                rows.append(row)
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table: one line per (N, resolution), cpu and torch side by side, with ratios."""

    def ms(row: dict[str, Any] | None, key: str) -> str:
        if row is None:
            return "-"
        if row["status"] != "ok":
            return row["status"]
        return f"{row[key + '_best']:.1f} ({row[key + '_median']:.1f})"

    def ratio(cpu: dict[str, Any] | None, ref: dict[str, Any] | None, key: str) -> str:
        if cpu is None or ref is None or cpu["status"] != "ok" or ref["status"] != "ok":
            return "-"
        return f"{ref[key + '_best'] / cpu[key + '_best']:.0f}x"

    def mem(row: dict[str, Any] | None) -> str:
        return "-" if row is None or row.get("peak_mb") is None else f"{row['peak_mb']:.0f}"

    lines = []
    if rows:
        m = rows[0]["machine"]
        lines.append(
            f"Machine: {m['cpu']}, {m['cores']} cores, cpu backend threads: {m['threads']} ({m['simd']} kernels), "
            f"torch {m['torch']}, Python {m['python']}, OMP_WAIT_POLICY={m.get('omp_wait_policy', 'default')}"
        )
        lines.append("Times in ms, best (median); memory = peak RSS increase of one cold forward+backward, MB.")
        lines.append("")
    lines.append(
        "| N | image | visible | cpu fwd | cpu fwd+bwd | torch fwd | torch fwd+bwd | fwd ratio | fwd+bwd ratio "
        "| cpu MB | torch MB |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    cases: dict[tuple[int, int, int], dict[str, dict[str, Any]]] = {}
    for row in rows:
        cases.setdefault((row["n"], row["width"], row["height"]), {})[row["backend"]] = row
    for (n, width, height), by_backend in cases.items():
        cpu, ref = by_backend.get("cpu"), by_backend.get("torch")
        visible = next((f"{r['visible']:,}" for r in by_backend.values() if r["status"] == "ok"), "-")
        lines.append(
            f"| {n:,} | {width}x{height} | {visible} | {ms(cpu, 'fwd_ms')} | {ms(cpu, 'fwdbwd_ms')} | "
            f"{ms(ref, 'fwd_ms')} | {ms(ref, 'fwdbwd_ms')} | {ratio(cpu, ref, 'fwd_ms')} | "
            f"{ratio(cpu, ref, 'fwdbwd_ms')} | {mem(cpu)} | {mem(ref)} |"
        )
    return "\n".join(lines)
