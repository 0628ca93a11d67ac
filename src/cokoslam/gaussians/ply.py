"""Gaussian maps as PLY files in the Inria 3DGS layout, so any standard 3DGS viewer opens them.

One binary little-endian `vertex` element, float32 properties in this order:

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

`opacity` is the logit, `scale_*` the log of the standard deviations, `rot_*` the wxyz quaternion
(unnormalised, as the optimiser left it), `f_dc_*` the SH degree-0 coefficients. The normals are
zero (viewers expect the fields; nothing reads them). These are exactly our raw parameters
(gaussians/model.py), so a round trip is lossless up to float32.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PLY_PROPERTIES = (
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)


def _array(a, name: str, width: int | None, n: int | None) -> np.ndarray:
    """float32 numpy copy of a numpy array or torch tensor, with its shape checked."""
    if hasattr(a, "detach"):  # torch tensor, without importing torch here
        a = a.detach().cpu().numpy()
    a = np.asarray(a, dtype=np.float32)
    expected = (a.shape[0] if n is None else n,) + ((width,) if width else ())
    if a.shape != expected:
        raise ValueError(f"{name} has shape {a.shape}, expected {expected}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite values")
    return a


def write_ply(path: Path | str, means, quats_wxyz, log_scales, opacity_logits, f_dc) -> None:
    """Write N Gaussians (numpy arrays or torch tensors; raw parameters) to `path`."""
    from plyfile import PlyData, PlyElement

    means = _array(means, "means", 3, None)
    n = means.shape[0]
    quats = _array(quats_wxyz, "quats_wxyz", 4, n)
    log_scales = _array(log_scales, "log_scales", 3, n)
    opacity = _array(opacity_logits, "opacity_logits", None, n)
    f_dc = _array(f_dc, "f_dc", 3, n)
    vertex = np.zeros(n, dtype=[(name, "<f4") for name in PLY_PROPERTIES])
    columns = {
        "x": means[:, 0], "y": means[:, 1], "z": means[:, 2],
        "f_dc_0": f_dc[:, 0], "f_dc_1": f_dc[:, 1], "f_dc_2": f_dc[:, 2], "opacity": opacity,
        "scale_0": log_scales[:, 0], "scale_1": log_scales[:, 1], "scale_2": log_scales[:, 2],
        "rot_0": quats[:, 0], "rot_1": quats[:, 1], "rot_2": quats[:, 2], "rot_3": quats[:, 3],
    }
    for name, col in columns.items():
        vertex[name] = col
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(str(path))


def read_ply(path: Path | str) -> dict[str, np.ndarray]:
    """Raw parameters {means, quats (wxyz), log_scales, opacity_logits, f_dc} as float32 arrays.

    Reads any 3DGS PLY that has at least our properties (extra ones such as f_rest_* are ignored).
    """
    from plyfile import PlyData

    ply = PlyData.read(str(path))
    if "vertex" not in ply:
        raise ValueError(f"{path}: no vertex element")
    v = ply["vertex"].data
    missing = [p for p in PLY_PROPERTIES[:3] + PLY_PROPERTIES[6:] if p not in v.dtype.names]
    if missing:
        raise ValueError(f"{path}: not a 3DGS PLY, missing properties {missing}")

    def cols(*names: str) -> np.ndarray:
        return np.stack([np.asarray(v[n], dtype=np.float32) for n in names], 1)

    return {
        "means": cols("x", "y", "z"),
        "quats": cols("rot_0", "rot_1", "rot_2", "rot_3"),
        "log_scales": cols("scale_0", "scale_1", "scale_2"),
        "opacity_logits": np.asarray(v["opacity"], dtype=np.float32),
        "f_dc": cols("f_dc_0", "f_dc_1", "f_dc_2"),
    }
