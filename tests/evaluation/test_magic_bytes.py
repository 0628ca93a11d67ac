"""MAGiC-SLAM's bytes of our submaps (evaluation.magic_bytes) on a tiny real run folder.

The size is the torch.save (legacy) length of MAGiC-SLAM's submap dict; these tests hold it to the
per-field byte arithmetic (tensors raw, numpy arrays with protocol 2's two bytes for every byte
>= 0x80) within the pickle's bookkeeping, and check how it grows with Gaussians and anchor pixels.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cokoslam.geometry.trajectory_io import write_tum
from cokoslam.config.loader import dump_config, load_config
from cokoslam.datasets import load_dataset
from cokoslam.evaluation.magic_bytes import (
    anchor_point_cloud,
    data_bytes,
    field_bytes,
    format_submaps,
    magic_equivalent_of_run,
    magic_submap_dict,
    serialised_size,
)
from cokoslam.synth import generate_dataset
from cokoslam.transport.messages import SubmapMessage
from cokoslam.transport.wire import encode

FRAMES = 20
SUBMAPS = {0: [[0, 4, 8], [12, 16, 19]], 1: [[0, 4, 8], [12, 16]]}  # agent 0's last submap ends on a keyframe (frame 19)
GAUSSIANS = {0: [3000, 1700], 1: [900, 2500]}
# Pickle bookkeeping of one submap dict (keys, opcodes, tensor records, Adam's param_groups), bytes:
# about 2.9 kB, 4.9 kB with the 18 tensors of Adam's state.
OVERHEAD = {False: 3000, True: 5000}


def _gaussians(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    q = rng.normal(size=(n, 4)).astype(np.float32)
    return {"means": rng.normal(size=(n, 3)).astype(np.float32), "quats": q / np.linalg.norm(q, axis=1, keepdims=True),
            "log_scales": rng.normal(-4, 0.5, size=(n, 3)).astype(np.float32), "opacity_logits": rng.normal(size=n).astype(np.float32),
            "f_dc": rng.normal(size=(n, 3)).astype(np.float32)}


def _message(agent: int, k: int, keyframes: list[int], n: int, seq, rng) -> SubmapMessage:
    return SubmapMessage(run_id="magic", agent_id=agent, submap_id=k, mode="rd", intrinsics=seq.intrinsics,
                         gaussians=_gaussians(n, rng), keyframe_ids=np.array(keyframes, np.int64),
                         keyframe_poses=np.stack([seq.gt_poses[f] for f in keyframes]),
                         keyframe_features=rng.normal(size=(len(keyframes), 384)).astype(np.float32))


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A run folder with what magic_bytes and evaluate_run read: config, trajectories, store, server.json."""
    base = tmp_path_factory.mktemp("magic")
    scene = base / "scene"
    generate_dataset(scene, agents=2, frames=FRAMES, width=96, height=72, seed=0, progress=False)
    ds = load_dataset("auto", scene)
    run = base / "run"
    run.mkdir()
    cfg = load_config("synthetic", [f"dataset.path={scene}", "dataset.resize=null", "raster.backend=auto"])
    dump_config(cfg, run / "config.yaml")
    rng = np.random.default_rng(0)
    for a, submaps in SUBMAPS.items():
        seq = ds.agents[a]
        (run / f"agent_{a}").mkdir()
        write_tum(run / f"agent_{a}" / "trajectory.tum", [float(i) for i in range(FRAMES)], list(seq.gt_poses))
        store = run / "store" / f"agent_{a}"
        store.mkdir(parents=True)
        for k, kfs in enumerate(submaps):
            (store / f"submap_{k}.coko").write_bytes(encode(_message(a, k, kfs, GAUSSIANS[a][k], seq, rng)))
    (run / "server.json").write_text(json.dumps({"run_id": "magic", "mode": "rd", "reference_agent": 0, "merged_agents": [0],
                                                 "unmerged_agents": [1], "agent_to_merged": {"0": np.eye(4).tolist()}}))
    return run


@pytest.fixture(scope="module")
def entry(run) -> dict:
    return magic_equivalent_of_run(run)


def test_every_submap_is_its_torch_save_length_explained_field_by_field(run, entry):
    ds = load_dataset("auto", Path(load_config(run / "config.yaml").dataset.path))
    assert set(entry["agents"]) == {"0", "1"} and entry["total"] == sum(v["bytes"] for v in entry["agents"].values())
    for a, v in entry["agents"].items():
        seq = ds.agents[int(a)]
        assert v["frames"] == FRAMES and [r["submap"] for r in v["submaps"]] == [0, 1]
        for r, kfs, n in zip(v["submaps"], SUBMAPS[int(a)], GAUSSIANS[int(a)]):
            f = r["fields"]
            assert r["gaussians"] == n and r["ours"] == (run / "store" / f"agent_{a}" / f"submap_{r['submap']}.coko").stat().st_size
            assert r["magic"] == sum(f.values()) + r["pickle_overhead"] and 0 < r["pickle_overhead"] < OVERHEAD[r["adam_moments"]]
            assert f["gaussians"] == 56 * n  # xyz, SH DC, log-scales, quaternion, opacity: fp32, raw
            assert f["training_state"] == 12 * n + 8 * round(n / len(kfs))  # radii, two accumulators; last batch's int64 ids
            adam = int(a) == 0 and r["submap"] == 1  # the agent's last frame (19) is a keyframe of its last submap
            assert r["adam_moments"] is adam and f["optimizer"] == (112 * n + 6 * 4 if adam else 0)  # + six float32 steps
            m = int((seq[kfs[0]].depth > 0).sum())
            assert r["point_cloud_points"] == m > 0 and 48 * m < f["point_cloud"] < 96 * m  # float64 in UTF-8'd latin-1
            stop = SUBMAPS[int(a)][1][0] if r["submap"] == 0 else FRAMES - 1  # the last submap stops before the last frame
            assert r["frames"] == [kfs[0], stop - 1]
            frames = stop - kfs[0]
            assert 2 * 64 * frames <= f["poses"] <= 2 * 128 * frames
            assert r["dominant"] == max(f, key=f.get)
    table = format_submaps(entry)
    assert table.count("\n") == 2 + 4 + 2 and "| 0 | 1 | 12-18 | 3 | 1,700 |" in table and "| yes |" in table


def _dict(msg: SubmapMessage, seq, depth: np.ndarray | None = None, moments: bool = False) -> dict:
    frame = seq[int(msg.keyframe_ids[0])]
    cloud = anchor_point_cloud(frame.depth if depth is None else depth, frame.rgb, seq.intrinsics)
    poses = np.stack(list(seq.gt_poses[:10]))
    return magic_submap_dict(msg, 0, 9, poses, poses, cloud, with_moments=moments)


def test_size_grows_68_bytes_a_gaussian_and_180_with_adam_moments(run):
    ds = load_dataset("auto", Path(load_config(run / "config.yaml").dataset.path))
    seq, rng = ds.agents[0], np.random.default_rng(1)
    small, large = (_message(0, 0, [0, 4], n, seq, rng) for n in (1000, 3000))
    small.keyframe_features = large.keyframe_features
    for moments, per_gaussian in ((False, 68), (True, 68 + 112)):
        a, b = _dict(small, seq, moments=moments), _dict(large, seq, moments=moments)
        grown = serialised_size(b) - serialised_size(a)
        assert abs(grown - (per_gaussian * 2000 + 8 * (1500 - 500))) <= 16, (moments, grown)
        assert field_bytes(b)["point_cloud"] == field_bytes(a)["point_cloud"]


def test_size_grows_with_the_anchor_frames_valid_pixels(run):
    ds = load_dataset("auto", Path(load_config(run / "config.yaml").dataset.path))
    seq = ds.agents[0]
    msg = _message(0, 0, [0, 4], 500, seq, np.random.default_rng(2))
    depth = seq[0].depth.copy()
    holes = depth.copy()
    holes[::2] = 0.0  # half the rows invalid
    holes[1::4, :10] = np.nan  # and a few NaNs (Open3D drops them too)
    far = depth.copy()
    far[:, :5] = 150.0  # beyond depth_trunc = 100 m
    full, fewer = _dict(msg, seq, depth), _dict(msg, seq, holes)
    m_full, m_fewer = len(full["point_cloud"]), len(fewer["point_cloud"])
    assert m_full == int((depth > 0).sum()) and m_fewer == m_full - int((depth[::2] > 0).sum()) - int((depth[1::4, :10] > 0).sum())
    assert len(_dict(msg, seq, far)["point_cloud"]) == m_full - int((depth[:, :5] > 0).sum())
    shrunk = serialised_size(full) - serialised_size(fewer)
    expected = data_bytes(full["point_cloud"]) - data_bytes(fewer["point_cloud"])
    assert abs(shrunk - expected) <= 16 and 48 * (m_full - m_fewer) < expected < 96 * (m_full - m_fewer)
    assert full["point_cloud"].dtype == np.float64 and full["point_cloud"].shape[1] == 6
    assert 0.0 <= full["point_cloud"][:, 3:].min() and full["point_cloud"][:, 3:].max() <= 1.0


def test_evaluate_run_reports_our_bytes_and_magics(run, entry, tmp_path):
    from cokoslam.evaluation.report import format_table
    from cokoslam.evaluation.run_eval import evaluate_run

    folder = shutil.copytree(run, tmp_path / "run")
    m = evaluate_run(folder, progress=False, plots=False, max_views=2)
    magic = m["bytes"]["magic_equivalent"]
    assert magic["total"] == entry["total"] and magic["agents"]["0"]["submaps"] == entry["agents"]["0"]["submaps"]
    assert json.loads((folder / "metrics.json").read_text())["bytes"]["magic_equivalent"]["total"] == entry["total"]
    report = (folder / "report.md").read_text()
    assert "## Bytes: ours and MAGiC-SLAM's for the same submaps" in report and "| 0 | 1 | 12-18 | 3 | 1,700 |" in report
    assert "MB as MAGiC-SLAM's code sends them" in format_table(m)


def test_ablation_counts_a_cell_made_before_the_column_from_its_run_folder(run, entry, tmp_path):
    from cokoslam.launch import run_ablation

    cell = shutil.copytree(run, tmp_path / "pcd-noK-noC")
    metrics = {"agents": {a: {"bytes_sent": v["ours_submap_bytes"] + 1000, "keyframes": 5, "gaussians_sent": 1,
                              "bytes_by_kind": {"submap": v["ours_submap_bytes"], "heartbeat": 1000}} for a, v in entry["agents"].items()},
               "merge": {"merged_agents": [0, 1], "relative_pose_error": {}}, "render": {"train": {"psnr": 30.0}}}
    (cell / "metrics.json").write_text(json.dumps(metrics))
    [record] = run_ablation("synthetic", [], tmp_path, report_only=True, progress=False)
    assert record["magic_bytes_per_agent"] == {a: v["bytes"] for a, v in entry["agents"].items()}
    assert json.loads((cell / "magic_bytes.json").read_text())["total"] == entry["total"]  # kept, not recomputed next time
    ours = sum(v["ours_submap_bytes"] + 1000 for v in entry["agents"].values())
    table = (tmp_path / "ablation.md").read_text()
    assert f"| {entry['total'] / 1e6:.2f} | {ours / entry['total']:.1%} |" in table
