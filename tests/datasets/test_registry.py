"""The registry: DATASETS, detect_kind on every layout, load_dataset("auto")."""

from __future__ import annotations

import json

import pytest

from cokoslam.datasets import DATASETS, detect_kind, known_kinds, load_dataset
from cokoslam.errors import CokoError, DatasetError


def test_registry_is_a_plain_dict():
    assert list(DATASETS) == ["replica_multiagent", "aria_multiagent", "tum", "icl", "pose_txt", "folder", "rosbag"]
    assert known_kinds().startswith("auto, replica_multiagent")


def test_detect_replica_and_aria(make_replica, tmp_path):
    scene, _ = make_replica(agents=2, frames=1, name="replica")
    assert detect_kind(scene) == "replica_multiagent"
    aria, _ = make_replica(agents=1, frames=1, size=(512, 512), name="aria")
    assert detect_kind(aria) == "aria_multiagent"
    assert load_dataset("auto", aria).kind == "aria_multiagent"


def test_detect_manifest(make_replica):
    scene, _ = make_replica(agents=2, frames=1, size=(512, 512), manifest={"fx": 9.0, "fy": 9.0, "cx": 255.5, "cy": 255.5})
    assert detect_kind(scene) == "replica_multiagent"  # the manifest decides, not the image size
    assert load_dataset("auto", scene).agents[1].intrinsics.fx == 9.0


def test_detect_single_sequence_layouts(make_tum, make_icl, make_pose_txt, make_folder):
    assert detect_kind(make_tum(frames=2)[0].root) == "tum"
    assert detect_kind(make_icl(frames=2).root) == "icl"
    assert detect_kind(make_pose_txt(frames=2).root) == "pose_txt"
    assert detect_kind(make_folder(frames=2).root) == "folder"


def test_auto_load_forwards_options_and_kwargs(make_pose_txt):
    w = make_pose_txt(frames=4)
    ds = load_dataset("auto", str(w.root), stride=2, fx=30.0, fy=30.0, cx=15.5, cy=11.5)
    assert ds.kind == "pose_txt" and len(ds.agents[0]) == 2 and ds.agents[0].intrinsics.fx == 30.0


def test_unknown_kind_lists_known_kinds(tmp_path):
    with pytest.raises(DatasetError) as info:
        load_dataset("scannet", tmp_path)
    message = str(info.value)
    assert str(tmp_path) in message and "'scannet'" in message
    for kind in ("auto", *DATASETS):
        assert kind in message
    assert "\n" not in message


def test_unrecognised_layout(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "readme.txt").write_text("hi")
    with pytest.raises(DatasetError, match=r"unrecognised dataset layout \(contains images/, readme.txt\)"):
        detect_kind(tmp_path)
    with pytest.raises(CokoError, match="unrecognised"):
        load_dataset("auto", tmp_path)


def test_missing_path(tmp_path):
    with pytest.raises(DatasetError, match=r"nowhere: dataset folder not found"):
        detect_kind(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match=r"file: dataset folder is not a folder"):
        load_dataset("auto", tmp_path / "file")


def test_malformed_manifest_is_reported(make_replica):
    scene, _ = make_replica(agents=1, frames=1)
    (scene / "manifest.json").write_text(json.dumps({"format": "coko-synth", "width": 32}))
    with pytest.raises(DatasetError, match=r"manifest.json: missing keys \['height'"):
        detect_kind(scene)
