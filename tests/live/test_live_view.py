"""The live view (cokoslam.live): a real two-agent run over Zenoh with live.enabled writes one Rerun
recording per process, read back with Rerun's own reader and checked against the run's outputs;
with the view off nothing imports rerun; without rerun-sdk the CLI says how to install it."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from cokoslam.agent.node import run_agent_node
from cokoslam.config import load_config
from cokoslam.datasets import load_dataset
from cokoslam.geometry.trajectory_io import read_tum
from cokoslam.launch import free_tcp_port
from cokoslam.live import APPLICATION_ID, LiveRecorder, thumbnail
from cokoslam.server.node import run_server

RUN = "live-test"
MAP_POINTS = 3000  # below the merged map's ~20000 Gaussians, so the cap is what the last map shows
# A small run that still has several submaps per agent and both an accepted and rejected loops:
# 24 frames at 96x72, a keyframe every 4th frame, a submap every 8; small optimisation budgets;
# a looser RMSE bound, under which agent 0's last submap registers with its first one.
SMALL_RUN = ["dataset.resize=null", "dataset.frame_limit=24", "keyframing.mode=every_n", "keyframing.every_n=4",
             "keyframing.new_submap_every=8", "mapping.new_submap_iterations=30", "mapping.iterations=5", "tracking.iterations=0",
             "compaction.enabled=false", "registration.ransac_iterations=5000", "registration.icp_iterations=100",
             "registration.rd_views=2", "registration.max_inlier_rmse_ratio=0.9", "server.max_candidates_per_submap=2",
             "merge.refine_min_passes=0", "merge.refine_iterations=5", "transport.ack_timeout_s=1.0", "live.enabled=true", f"live.map_points={MAP_POINTS}"]


def entity_rows(path: Path) -> dict[str, list[dict]]:
    """Every row logged on the timelines (static styles left out) of a .rrd by entity path (no
    leading /), in the order they were logged."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            rows[chunk.entity_path.lstrip("/")].extend(chunk.to_record_batch().to_pylist())
    for entity in rows.values():
        entity.sort(key=lambda row: row["log_time"])
    return dict(rows)


def recording_ids(path: Path) -> list[tuple[str, str]]:
    return [(r.application_id, r.recording_id) for r in RrdReader(path).recordings()]


@pytest.mark.slow
def test_a_run_with_the_live_view_records_what_the_server_and_agents_did(tiny_scene, tmp_path):
    cfg = load_config("synthetic", SMALL_RUN)
    ds = load_dataset("auto", tiny_scene, frame_limit=cfg.dataset.frame_limit)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    run = tmp_path / "run"
    result: dict = {}

    def serve() -> None:
        result["summary"] = run_server(cfg, endpoint, run, expect=2, run_id=RUN, progress=False, idle_timeout_s=120)

    threads = [threading.Thread(target=serve, daemon=True)]
    threads += [threading.Thread(target=run_agent_node, args=(cfg, ds.agents[a], a, endpoint, run, RUN), kwargs={"progress": False},
                                 daemon=True) for a in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert "summary" in result and not any(t.is_alive() for t in threads), "the run did not finish"
    summary = result["summary"]

    # One recording id (the run id) in every process's file, so that rerun shows them as one.
    files = [run / "live.rrd", run / "agent_0" / "live.rrd", run / "agent_1" / "live.rrd"]
    assert [recording_ids(f) for f in files] == [[(APPLICATION_ID, RUN)]] * 3

    # Agents: one thumbnail per keyframe, on the frame timeline, 80 px wide (96x72 -> 80x60).
    for agent in (0, 1):
        rows = entity_rows(run / f"agent_{agent}" / "live.rrd")
        keyframes = json.loads((run / f"agent_{agent}" / "keyframes.json").read_text())
        thumbs = rows[f"agent_{agent}/keyframe"]
        assert [r["frame"] for r in thumbs] == [k["frame"] for k in keyframes]
        assert len(thumbs[0]["Image:buffer"][0]) == 80 * 60 * 3
        assert not [e for e in rows if e.startswith("world/")]  # the map is the server's

    rows = entity_rows(run / "live.rrd")
    n_submaps = len(summary["submaps"])
    # The map: refreshed after each registered submap, then the refined map, capped.
    maps = rows["world/map"]
    assert len(maps) == n_submaps + 1
    assert [r["submaps"] for r in maps] == [*range(1, n_submaps + 1), n_submaps]
    assert summary["gaussians"]["refined"] > MAP_POINTS
    assert len(maps[-1]["Points3D:positions"]) == min(MAP_POINTS, summary["gaussians"]["refined"])
    assert all(0 < len(r["Points3D:positions"]) <= MAP_POINTS for r in maps)
    assert [r["Scalars:scalars"][0] for r in rows["server/map_gaussians"]][-1] == summary["gaussians"]["refined"]

    # Loops: the counts are the server's own records; the lines those with both anchors merged.
    loops = summary["loops"]
    accepted = sum(rec["accepted"] for rec in loops)
    assert accepted >= 1 and len(loops) - accepted >= 1, loops  # the run exercises both kinds
    assert rows["server/loops_accepted"][-1]["Scalars:scalars"] == [accepted]
    assert rows["server/loops_rejected"][-1]["Scalars:scalars"] == [len(loops) - accepted]
    assert [r["Scalars:scalars"][0] for r in rows["server/submaps"]] == [*range(1, n_submaps + 1), n_submaps]
    merged = {(s["agent"], s["submap"]): np.array(s["anchor_pose_merged"])[:3, 3] for s in summary["submaps"] if s["anchor_pose_merged"]}
    for kind, is_accepted in (("accepted", True), ("rejected", False)):
        drawn = rows[f"world/loops/{kind}"][-1]["LineStrips3D:strips"]
        expected = [np.stack([merged[tuple(rec["source"])], merged[tuple(rec["target"])]]) for rec in loops
                    if rec["accepted"] == is_accepted and tuple(rec["source"]) in merged and tuple(rec["target"]) in merged]
        assert len(drawn) == len(expected), kind
        for line, want in zip(drawn, expected):
            np.testing.assert_allclose(np.array(line), want, atol=1e-5)

    # Trajectories: the merged agents' keyframes, the same positions as trajectories/agent_<i>.tum.
    # An agent drawn earlier and out of the merged frame at the end (e.g. the reference while agent
    # 0's first submap had not arrived yet) ends with a Clear.
    trajectories = {e: r for e, r in rows.items() if e.startswith("world/agent_")}
    shown = {e for e, r in trajectories.items() if r[-1].get("Clear:is_recursive") is None}
    assert shown == {f"world/agent_{a}/trajectory" for a in summary["merged_agents"]}
    assert all(r[-1].get("Clear:is_recursive") is not None for e, r in trajectories.items() if e not in shown)
    for agent in summary["merged_agents"]:
        _, poses = read_tum(run / "trajectories" / f"agent_{agent}.tum")
        strip = np.array(rows[f"world/agent_{agent}/trajectory"][-1]["LineStrips3D:strips"][0])
        np.testing.assert_allclose(strip, np.array([T[:3, 3] for T in poses]), atol=1e-5)


def test_with_the_live_view_off_nothing_imports_rerun(tmp_path):
    code = f"""
import sys
from pathlib import Path
import cokoslam.cli.app, cokoslam.launch, cokoslam.server.node, cokoslam.live
from cokoslam.agent.run import agent_live_recorder
from cokoslam.config import load_config
from cokoslam.launch import start_live_view
from cokoslam.server.live_view import server_live_view
cfg = load_config("synthetic")
start_live_view(cfg)
assert server_live_view(cfg, Path({str(tmp_path)!r}), "r") is None
assert agent_live_recorder(cfg, Path({str(tmp_path)!r}), "r", 0) is None
assert "rerun" not in sys.modules, "rerun was imported"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_without_rerun_the_cli_says_how_to_install_it(tiny_scene, tmp_path):
    # rerun made unimportable in the child process (sys.modules[name] = None makes `import` fail).
    code = "import sys; sys.modules['rerun'] = None; from cokoslam.cli.app import main; main()"
    args = ["run", "synthetic", "--dataset", str(tiny_scene), "--out", str(tmp_path / "run"), "--set", "dataset.resize=null", "--live"]
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert lines[-1].startswith("error: live view") and "pip install coko-slam[live]" in lines[-1], out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists()  # it failed before starting any process


def test_a_logging_error_is_reported_once_and_the_recording_still_closes(tmp_path, caplog):
    recorder = LiveRecorder(tmp_path / "live.rrd", "r")
    recorder.log_keyframe(0, 0, np.zeros((6, 8, 3), np.uint8))
    with caplog.at_level(logging.WARNING, logger="cokoslam.live.recorder"):
        recorder.log_keyframe(0, 1, np.zeros((6, 8, 3, 2, 2), np.uint8))  # not an image: rerun raises
        recorder.log_keyframe(0, 2, np.zeros((6, 8, 3), np.uint8))  # off from here on: nothing logged
    recorder.close()
    assert recorder.failed and len(caplog.records) == 1 and "nothing more goes to" in caplog.records[0].getMessage()
    assert [r["frame"] for r in entity_rows(tmp_path / "live.rrd")["agent_0/keyframe"]] == [0]


def test_thumbnail_keeps_the_aspect_and_small_images():
    rgb = np.arange(240 * 320 * 3, dtype=np.uint32).reshape(240, 320, 3).astype(np.uint8)
    small = thumbnail(rgb, 80)
    assert small.shape == (60, 80, 3) and small.dtype == np.uint8
    np.testing.assert_array_equal(small[1, 2], rgb[4, 8])  # every 4th pixel
    assert thumbnail(rgb[:30, :40], 80).shape == (30, 40, 3)


def test_a_bad_recording_name_is_a_one_line_config_error():
    from cokoslam.errors import ConfigError

    with pytest.raises(ConfigError, match="live.recording must be a file name ending in .rrd"):
        load_config("synthetic", ["live.recording=../elsewhere/live.rrd"])
