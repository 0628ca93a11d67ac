"""The machine line every benchmark prints (CPU model and family, vector extensions, cores, threads
used, torch, Python). The extensions matter: the compositing kernels pick AVX-512 or AVX2 at run
time and the descriptor bf16 where the CPU has bf16 instructions, and two CPUs that both call
themselves "AMD EPYC" (a Zen 3 without AVX-512, a Zen 4 with it) differ by ~1.6x in the agent."""

from __future__ import annotations

import os
import platform
from pathlib import Path

# Flags of /proc/cpuinfo that change which code paths run, in the order printed.
SIMD_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_description() -> str:
    """'MODEL (family F model M; avx2 fma ...)' from /proc/cpuinfo, or 'unknown CPU'."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model", "flags") and key not in fields:
                fields[key] = value.strip()
            if line.strip() == "":
                break  # the first processor's block is enough
    except OSError:
        pass
    if "model name" not in fields:
        return "unknown CPU"
    flags = set(fields.get("flags", "").split())
    simd = " ".join(f for f in SIMD_FLAGS if f in flags) or "no AVX2"
    return f"{fields['model name']} (family {fields.get('cpu family', '?')} model {fields.get('model', '?')}; {simd})"


def machine(threads: int) -> str:
    import torch

    return f"{cpu_description()}, {os.cpu_count()} cores, {threads} thread(s) used, torch {torch.__version__}, Python {platform.python_version()}"
