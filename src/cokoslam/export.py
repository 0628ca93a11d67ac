"""Export a run's merged map for 3DGS viewers: `export_map(RUN_DIR, "ply" | "splat", out)` (DESIGN §10).

- `ply`: RUN_DIR/map.ply read and written again in the Inria layout (gaussians/ply.py), so the
  output has exactly the properties every 3DGS viewer reads.
- `splat`: the antimatter15 WebGL viewer's `.splat` file: no header, 32 bytes per Gaussian,
  little-endian:

      offset  0  3 x float32  position x, y, z
      offset 12  3 x float32  scale = exp(log_scale), per axis
      offset 24  4 x uint8    R, G, B = (0.5 + SH_C0 * f_dc) * 255 and A = sigmoid(opacity) * 255,
                              clipped to [0, 255] then truncated
      offset 28  4 x uint8    quaternion w, x, y, z normalised, then q * 128 + 128 clipped to [0, 255]

  Gaussians are ordered by -(scale_x * scale_y * scale_z) * alpha, large opaque ones first, as
  antimatter15's PLY converter orders them (its viewer streams the file front to back).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cokoslam.errors import CokoError
from cokoslam.gaussians.ply import read_ply, write_ply

EXPORT_FORMATS = ("ply", "splat")
SH_C0 = 0.28209479177387814  # as gaussians/model.py; repeated so that exporting needs no torch
SPLAT_DTYPE = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rotation", "u1", 4)])
assert SPLAT_DTYPE.itemsize == 32


class ExportError(CokoError):
    """The run folder or its map cannot be exported as asked."""


def splat_records(raw: dict[str, np.ndarray]) -> np.ndarray:
    """Raw Gaussian parameters (read_ply's keys) -> [N] records of SPLAT_DTYPE, in the viewer's order."""
    log_scales = raw["log_scales"].astype(np.float64)
    alpha = 1.0 / (1.0 + np.exp(-raw["opacity_logits"].astype(np.float64)))
    order = np.argsort(-np.exp(log_scales.sum(axis=1)) * alpha, kind="stable")

    quats = raw["quats"].astype(np.float64)
    norms = np.linalg.norm(quats, axis=1, keepdims=True)
    # A zero quaternion has no rotation to normalise; the rasterizer treats it as identity too.
    safe_norms = np.where(norms > 0, norms, 1.0)
    quats = np.where(norms > 0, quats / safe_norms, np.array([1.0, 0.0, 0.0, 0.0]))
    rgba = np.concatenate([0.5 + SH_C0 * raw["f_dc"].astype(np.float64), alpha[:, None]], axis=1)

    records = np.zeros(len(order), dtype=SPLAT_DTYPE)
    records["position"] = raw["means"][order]
    records["scale"] = np.exp(log_scales[order])
    records["rgba"] = np.clip(rgba[order] * 255.0, 0, 255).astype(np.uint8)
    records["rotation"] = np.clip(quats[order] * 128.0 + 128.0, 0, 255).astype(np.uint8)
    return records


def write_splat(path: Path | str, raw: dict[str, np.ndarray]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(splat_records(raw).tobytes())


def export_map(run_dir: Path | str, fmt: str, out: Path | str | None = None) -> Path:
    """Write RUN_DIR/map.ply as `fmt` to `out` (default RUN_DIR/export/map.<fmt>); returns the path."""
    run_dir = Path(run_dir)
    if fmt not in EXPORT_FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; choose one of {', '.join(EXPORT_FORMATS)}")
    if not run_dir.is_dir():
        raise ExportError(f"run folder {run_dir} does not exist")
    map_path = run_dir / "map.ply"
    if not map_path.is_file():
        raise ExportError(f"{map_path} not found: the run has no merged map (did the server finish?)")
    out = Path(out) if out is not None else run_dir / "export" / f"map.{fmt}"
    raw = read_ply(map_path)
    if fmt == "ply":
        write_ply(out, raw["means"], raw["quats"], raw["log_scales"], raw["opacity_logits"], raw["f_dc"])
    else:
        write_splat(out, raw)
    return out
