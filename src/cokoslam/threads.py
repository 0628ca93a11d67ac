"""Open3D under the process's thread budget.

The launcher gives each process its share of the cores through OMP_NUM_THREADS, which torch and
the native kernels follow. Open3D's point-cloud pipelines (normals, FPFH, RANSAC, ICP) run on
oneTBB, which ignores that variable and takes every core: with OMP_NUM_THREADS=1 on 2 cores they
kept 1.8-2.0 cores busy (benchmarks/bm_open3d_threads.py), so the server's registrations, started
on one core beside two one-core agents, ran on both. The agent's RGB-D odometry goes through here
too, so that no Open3D call of either process leaves its budget. `open3d()` imports Open3D with
its thread limit set to OMP_NUM_THREADS (once per process; unset or 0 leaves Open3D's default),
and `set_open3d_threads` changes it later, as the server does when the agents are done and their
cores are free.
"""

from __future__ import annotations

import os

_limited = False


def omp_threads() -> int:
    """OMP_NUM_THREADS as a positive int, or 0 when it is unset or not a positive integer."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    return int(value) if value.isdigit() and int(value) > 0 else 0


def open3d():  # noqa: ANN201 - the open3d module (untyped)
    """The open3d module, its CPU threads limited to OMP_NUM_THREADS the first time it is asked for."""
    global _limited
    import open3d as o3d

    if not _limited:
        _limited = True
        if omp_threads() > 0:
            o3d.utility.set_max_threads(omp_threads())
    return o3d


def set_open3d_threads(n: int) -> None:
    """Limit Open3D to `n` CPU threads from now on (0: its default, every core)."""
    global _limited
    _limited = True
    open3d().utility.set_max_threads(max(0, int(n)))
