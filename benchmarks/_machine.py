"""The machine line every benchmark prints (CPU model, cores, threads used, torch, Python)."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def machine(threads: int) -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return f"{model}, {os.cpu_count()} cores, {threads} thread(s) used, torch {torch.__version__}, Python {platform.python_version()}"
