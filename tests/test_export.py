"""`coko export`: the .splat byte layout decoded independently with numpy, the PLY rewrite, the
one-line errors; and our TUM trajectories as evo reads them."""

import subprocess
import sys

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from cokoslam.export import ExportError, export_map, splat_records
from cokoslam.gaussians.ply import PLY_PROPERTIES, read_ply, write_ply

SH_C0 = 0.28209479177387814


def random_gaussians(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32),
        "log_scales": rng.uniform(-5, 0, size=(n, 3)).astype(np.float32),
        "opacity_logits": rng.normal(0, 3, size=n).astype(np.float32),
        "f_dc": rng.normal(0, 2, size=(n, 3)).astype(np.float32),  # colours beyond [0, 1] too, to test clipping
    }


def make_run(tmp_path, g: dict[str, np.ndarray]):
    run = tmp_path / "run"
    write_ply(run / "map.ply", g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["f_dc"])
    return run


def decode_splat(data: bytes) -> dict[str, np.ndarray]:
    """The antimatter15 layout, read field by field from raw bytes (not through the exporter's dtype)."""
    assert len(data) % 32 == 0
    rows = np.frombuffer(data, dtype=np.uint8).reshape(-1, 32)
    return {
        "position": rows[:, 0:12].copy().view("<f4"),
        "scale": rows[:, 12:24].copy().view("<f4"),
        "rgba": rows[:, 24:28],
        "rotation": rows[:, 28:32],
    }


def test_splat_bytes_decode_to_the_gaussians_in_viewer_order(tmp_path):
    g = random_gaussians(300)
    g["quats"][7] = 0.0  # a degenerate quaternion exports as identity
    out = export_map(make_run(tmp_path, g), "splat")
    assert out == tmp_path / "run" / "export" / "map.splat"
    data = out.read_bytes()
    assert len(data) == 32 * 300
    d = decode_splat(data)

    alpha = 1 / (1 + np.exp(-g["opacity_logits"].astype(np.float64)))
    key = -np.exp(g["log_scales"].astype(np.float64).sum(1)) * alpha
    order = np.argsort(key, kind="stable")
    assert np.all(np.diff(key[order]) >= 0)  # biggest, most opaque first
    np.testing.assert_array_equal(d["position"], g["means"][order])
    np.testing.assert_allclose(d["scale"], np.exp(g["log_scales"][order]), rtol=1e-6)

    colour = np.clip(0.5 + SH_C0 * g["f_dc"][order], 0, 1)
    assert np.abs(d["rgba"][:, :3] / 255.0 - colour).max() <= 1 / 255 + 1e-6
    assert np.abs(d["rgba"][:, 3] / 255.0 - alpha[order]).max() <= 1 / 255 + 1e-6
    assert d["rgba"][:, :3].min() == 0 and d["rgba"][:, :3].max() == 255  # clipped, not wrapped

    quats = g["quats"][order].astype(np.float64)
    norms = np.linalg.norm(quats, axis=1, keepdims=True)
    unit = np.where(norms > 0, quats / np.where(norms > 0, norms, 1), [1, 0, 0, 0])
    decoded = (d["rotation"].astype(np.float64) - 128) / 128
    assert np.abs(decoded - unit).max() <= 1 / 128 + 1e-6
    degenerate = int(np.flatnonzero(order == 7)[0])
    np.testing.assert_array_equal(d["rotation"][degenerate], [255, 128, 128, 128])


def test_splat_records_round_exactly_as_the_format_says():
    g = {"means": np.array([[1.0, 2.0, 3.0]], np.float32), "quats": np.array([[2.0, 0.0, 0.0, 0.0]], np.float32),
         "log_scales": np.log(np.array([[0.5, 1.0, 2.0]], np.float32)), "opacity_logits": np.array([0.0], np.float32),
         "f_dc": np.array([[0.0, 10.0, -10.0]], np.float32)}
    r = splat_records(g)[0]
    np.testing.assert_allclose(r["scale"], [0.5, 1.0, 2.0], rtol=1e-6)
    assert list(r["rgba"]) == [127, 255, 0, 127]  # 0.5 * 255 = 127.5 truncates to 127; alpha = sigmoid(0)
    assert list(r["rotation"]) == [255, 128, 128, 128]  # 1 * 128 + 128 = 256 clips to 255


def test_ply_export_rewrites_the_inria_layout(tmp_path):
    g = random_gaussians(50, seed=1)
    run = tmp_path / "run"
    run.mkdir()
    # A map with an extra property (higher-order SH, as other 3DGS tools write): dropped on export.
    vertex = np.zeros(50, dtype=[(p, "<f4") for p in PLY_PROPERTIES] + [("f_rest_0", "<f4")])
    for name, col in zip(("x", "y", "z"), g["means"].T):
        vertex[name] = col
    for i in range(3):
        vertex[f"f_dc_{i}"], vertex[f"scale_{i}"] = g["f_dc"][:, i], g["log_scales"][:, i]
    for i in range(4):
        vertex[f"rot_{i}"] = g["quats"][:, i]
    vertex["opacity"] = g["opacity_logits"]
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(run / "map.ply"))

    out = export_map(run, "ply", tmp_path / "elsewhere" / "exported.ply")
    assert out == tmp_path / "elsewhere" / "exported.ply"
    assert [p.name for p in PlyData.read(str(out))["vertex"].properties] == list(PLY_PROPERTIES)
    back = read_ply(out)
    for k, v in g.items():
        np.testing.assert_array_equal(back[k], v, err_msg=k)


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(ExportError, match="does not exist"):
        export_map(tmp_path / "nope", "ply")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match="map.ply not found"):
        export_map(tmp_path / "empty", "splat")
    with pytest.raises(ExportError, match="unknown export format 'obj'"):
        export_map(tmp_path / "empty", "obj")


def coko(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cokoslam", *args], capture_output=True, text=True, timeout=120)


def test_cli_export_and_its_one_line_errors(tmp_path):
    run = make_run(tmp_path, random_gaussians(10, seed=2))
    ok = coko("export", str(run), "--format", "splat", "--out", str(tmp_path / "m.splat"))
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "m.splat").stat().st_size == 320 and "wrote" in ok.stdout
    for args, words in (((str(tmp_path / "missing"),), "does not exist"), ((str(run), "--format", "obj"), "unknown export format")):
        res = coko("export", *args)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], res.stderr


def random_poses(n: int, seed: int) -> list[np.ndarray]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    poses = []
    for R in Rotation.random(n, random_state=seed).as_matrix():
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        poses.append(T)
    return poses


def test_evo_reads_our_tum_trajectories(tmp_path):
    """trajectories/agent_<i>.tum as the server writes them (geometry.trajectory_io.write_tum) is what evo reads,
    and evo's aligned APE agrees with our ATE."""
    from evo.core import metrics, sync
    from evo.tools.file_interface import read_tum_trajectory_file

    from cokoslam.geometry.trajectory_io import write_tum
    from cokoslam.evaluation.trajectory import ate

    est, gt = random_poses(20, seed=3), random_poses(20, seed=4)
    frames = [float(5 * i) for i in range(20)]
    (tmp_path / "trajectories").mkdir()
    est_path, gt_path = tmp_path / "trajectories" / "agent_0.tum", tmp_path / "gt.tum"
    write_tum(est_path, frames, est)
    write_tum(gt_path, frames, gt)

    traj = read_tum_trajectory_file(est_path)
    np.testing.assert_allclose(traj.timestamps, frames)
    np.testing.assert_allclose(traj.poses_se3, np.stack(est), atol=1e-8)

    ref = read_tum_trajectory_file(gt_path)
    ref, traj = sync.associate_trajectories(ref, traj)
    traj.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, traj))
    ours = ate(np.stack(est), np.stack(gt), align=True)
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(ours.rmse_m, rel=1e-6)
