"""PLY export in the Inria 3DGS layout: exact round trip and the property layout viewers expect."""

import numpy as np
import pytest
import torch
from plyfile import PlyData

from cokoslam.gaussians.ply import PLY_PROPERTIES, read_ply, write_ply

INRIA_ORDER = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
               "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def random_gaussians(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32),  # unnormalised, as the optimiser leaves them
        "log_scales": rng.uniform(-6, -1, size=(n, 3)).astype(np.float32),
        "opacity_logits": rng.normal(size=n).astype(np.float32),
        "f_dc": rng.normal(size=(n, 3)).astype(np.float32),
    }


def test_round_trip_is_exact(tmp_path):
    g = random_gaussians(257)
    path = tmp_path / "map.ply"
    write_ply(path, g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["f_dc"])
    back = read_ply(path)
    assert set(back) == set(g)
    for k, v in g.items():
        assert back[k].dtype == np.float32
        np.testing.assert_array_equal(back[k], v, err_msg=k)


def test_accepts_torch_tensors_and_empty_maps(tmp_path):
    g = {k: torch.from_numpy(v) for k, v in random_gaussians(5, seed=1).items()}
    write_ply(tmp_path / "t.ply", g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["f_dc"])
    np.testing.assert_array_equal(read_ply(tmp_path / "t.ply")["quats"], g["quats"].numpy())
    e = random_gaussians(0)
    write_ply(tmp_path / "e.ply", e["means"], e["quats"], e["log_scales"], e["opacity_logits"], e["f_dc"])
    assert read_ply(tmp_path / "e.ply")["means"].shape == (0, 3)


def test_inria_layout(tmp_path):
    g = random_gaussians(3)
    path = tmp_path / "map.ply"
    write_ply(path, g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["f_dc"])
    assert list(PLY_PROPERTIES) == INRIA_ORDER
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header
    assert "element vertex 3" in header
    assert [line.split()[2] for line in header.splitlines() if line.startswith("property")] == INRIA_ORDER
    assert all(line.split()[1] == "float" for line in header.splitlines() if line.startswith("property"))
    v = PlyData.read(str(path))["vertex"].data
    np.testing.assert_array_equal(v["rot_0"], g["quats"][:, 0])  # w first (wxyz)
    np.testing.assert_array_equal(v["opacity"], g["opacity_logits"])  # logit, not sigmoid
    np.testing.assert_array_equal(v["scale_2"], g["log_scales"][:, 2])  # log, not exp
    assert not np.any(v["nx"]) and not np.any(v["ny"]) and not np.any(v["nz"])


def test_rejects_bad_shapes_and_foreign_files(tmp_path):
    g = random_gaussians(4)
    with pytest.raises(ValueError, match="quats"):
        write_ply(tmp_path / "bad.ply", g["means"], g["quats"][:3], g["log_scales"], g["opacity_logits"], g["f_dc"])
    with pytest.raises(ValueError, match="non-finite"):
        m = g["means"].copy()
        m[0, 0] = np.nan
        write_ply(tmp_path / "bad.ply", m, g["quats"], g["log_scales"], g["opacity_logits"], g["f_dc"])
    from plyfile import PlyElement

    pts = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    PlyData([PlyElement.describe(pts, "vertex")]).write(str(tmp_path / "points.ply"))
    with pytest.raises(ValueError, match="not a 3DGS PLY"):
        read_ply(tmp_path / "points.ply")
