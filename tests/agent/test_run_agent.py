"""End to end: one agent over a tiny synthetic sequence writes a complete, decodable run folder."""

import json

import numpy as np
import pytest

from cokoslam.launch import run_agents_locally
from cokoslam.config import load_config
from cokoslam.transport.messages import SubmapMessage
from cokoslam.transport.wire import decode


@pytest.mark.slow
def test_single_agent_run_folder(tiny_scene, tmp_path):
    cfg = load_config("synthetic", [f"dataset.path={tiny_scene}", "dataset.resize=null", "agents=[0]", "dataset.frame_limit=24",
                                    "mapping.new_submap_iterations=120", "agent.transmission=cd"])
    rows = run_agents_locally(cfg, tmp_path / "run", progress=False)
    assert len(rows) == 1
    row = rows[0]
    folder = tmp_path / "run" / "agent_0"
    assert (tmp_path / "run" / "config.yaml").is_file()
    traj = np.loadtxt(folder / "trajectory.tum")
    assert traj.shape == (24, 8)
    kfs = json.loads((folder / "keyframes.json").read_text())
    assert kfs[0]["frame"] == 0 and kfs[0]["decision"] == "new_submap" and len(kfs) == row["keyframes"]
    timings = json.loads((folder / "timings.json").read_text())
    assert {"tracking", "mapping", "descriptor"} <= set(timings["stages"])
    files = sorted((folder / "submaps").glob("submap_*.coko"))
    assert len(files) == row["submaps"] >= 1
    sent = 0
    for f in files:
        data = f.read_bytes()
        sent += len(data)
        msg = decode(data)
        assert isinstance(msg, SubmapMessage) and msg.mode == "cd" and msg.depth_png is not None
        assert msg.keyframe_features.shape[1] == 384
    assert sent == row["bytes_sent"]
    # No ground truth in the live path, yet the trajectory is close to it (measured offline).
    assert row["ate_rmse_cm"] < 3.0, row
    assert row["render"]["psnr"] > 22.0, row
