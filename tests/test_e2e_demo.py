"""End to end, as `coko demo` runs it: a server process and one process per agent over real Zenoh
on loopback, on a small synthetic scene, then the offline evaluation; metrics.json is checked
against ground truth (both agents merged, relative-pose error and PSNR bounds)."""

import json

import pytest

from cokoslam.config import load_config
from cokoslam.launch import run_and_evaluate
from cokoslam.synth import generate_dataset


@pytest.mark.slow
def test_two_agents_merge_over_zenoh(tmp_path):
    scene = tmp_path / "scene"
    # The demo scene's paths at 160x120, every 3rd frame: the agents start ~5 m apart at ~168
    # degrees and overlap in a corridor, so merging needs loops found and registered from scratch.
    generate_dataset(scene, agents=2, frames=300, width=160, height=120, seed=0, progress=False)
    # Half the default's width, so Gauss-Newton on every 2nd row and column: the default's 80x60 samples.
    cfg = load_config("synthetic", [f"dataset.path={scene}", "dataset.resize=null", "dataset.stride=3", "tracking.gn_pixel_step=2",
                                    "merge.refine_min_passes=0", "merge.refine_iterations=100"])
    run = tmp_path / "run"
    metrics = run_and_evaluate(cfg, run, progress=False, timeout_s=900)

    assert json.loads((run / "metrics.json").read_text()) == metrics
    assert metrics["merge"]["merged_agents"] == [0, 1], metrics["merge"]
    assert metrics["merge"]["loops_accepted"] >= 1
    # Bounds at about twice the errors measured with this setting (two runs: RPE 5.25 and 4.63 cm,
    # 0.57 and 0.53 deg; merged keyframe ATE 1.99 and 1.79 cm; own-frame ATE 1.62 / 1.04 and
    # 1.57 / 1.09 cm; PSNR 29.0 dB at the keyframes and 26.1 / 26.0 at the held-out views: the PSNR
    # bounds 2 dB below), so that a real regression fails. Two later CI runs of unchanged code gave
    # 23.27 and 23.92 dB at the held-out views (28.75-28.77 at the keyframes, RPE up to 5.7 cm):
    # the held-out bound sits under the lowest seen; a failed merge renders far lower.
    rpe = metrics["merge"]["relative_pose_error"]["1"]
    assert rpe["trans_cm"] < 10.0 and rpe["rot_deg"] < 1.2, rpe
    assert metrics["merge"]["keyframe_ate"]["rmse_cm"] < 4.0, metrics["merge"]["keyframe_ate"]
    assert metrics["render"]["train"]["psnr"] > 27.0, metrics["render"]
    assert metrics["render"]["held_out"]["psnr"] > 22.5 and metrics["render"]["held_out"]["views"] >= 30, metrics["render"]
    for agent in ("0", "1"):
        a = metrics["agents"][agent]
        assert a["bytes_sent"] > 0 and a["keyframes"] > 0 and a["ate_rmse_cm"] < 3.2, a
    for name in ("map.ply", "map_coarse.ply", "report.md", "trajectories/agent_0.tum", "trajectories/agent_1.tum"):
        assert (run / name).stat().st_size > 0, name
    assert list((run / "plots").glob("*.png"))
