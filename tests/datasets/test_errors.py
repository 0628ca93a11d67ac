"""Every bad-input path: a DatasetError whose single-line message names the file and the problem."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from cokoslam.datasets import DATASETS, load_dataset
from cokoslam.errors import DatasetError


def expect_error(names: Path | str, problem: str, load, *args, **kwargs) -> DatasetError:
    """Call `load`; it must raise a one-line DatasetError mentioning `names` (a path) and `problem` (regex)."""
    with pytest.raises(DatasetError, match=problem) as info:
        load(*args, **kwargs)
    message = str(info.value)
    assert str(names) in message, message
    assert "\n" not in message, message
    return info.value


FOLDER_INTRINSICS = {"fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5}


# --- missing and empty ------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", list(DATASETS))
def test_missing_folder(tmp_path, kind):
    expect_error(tmp_path / "absent", "not found", load_dataset, kind, tmp_path / "absent")


def test_missing_files(make_tum, make_pose_txt, make_icl, make_folder):
    w, _ = make_tum(frames=2)
    (w.root / "depth.txt").unlink()
    expect_error(w.root / "depth.txt", "file list not found", load_dataset, "tum", w.root)

    w = make_pose_txt(frames=2)
    (w.root / "pose.txt").unlink()
    expect_error(w.root / "pose.txt", "pose file not found", load_dataset, "pose_txt", w.root, **FOLDER_INTRINSICS)

    w = make_icl(frames=2)
    (w.root / "color").rename(w.root / "pictures")
    expect_error(w.root, r"no rgb folder \(looked for rgb/, color/, image/\)", load_dataset, "icl", w.root)

    w = make_folder(frames=2)
    for p in (w.root / "depth").iterdir():
        p.unlink()
    (w.root / "depth").rmdir()
    expect_error(w.root / "depth", "depth folder not found", load_dataset, "folder", w.root)


def test_empty_image_folder(make_folder):
    w = make_folder(frames=2)
    for p in (w.root / "rgb").iterdir():
        p.unlink()
    expect_error(w.root / "rgb", r"no rgb images \(\*.png", load_dataset, "folder", w.root)


def test_empty_trajectory(make_icl):
    w = make_icl(frames=2)
    (w.root / "trajectory.log").write_text("\n")
    expect_error(w.root / "trajectory.log", "no poses in file", load_dataset, "icl", w.root)


# --- image files --------------------------------------------------------------------------------------


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_truncated_png_fails_on_access(make_folder):
    w = make_folder(frames=3)
    _truncate(w.root / "rgb" / "00002.png")
    agent = load_dataset("folder", w.root).agents[0]
    agent[1]
    expect_error(w.root / "rgb" / "00002.png", "unreadable rgb image", agent.__getitem__, 2)


def test_truncated_depth_on_first_frame_fails_at_load(make_folder):
    w = make_folder(frames=2)
    _truncate(w.root / "depth" / "00000.png")
    expect_error(w.root / "depth" / "00000.png", "unreadable depth image", load_dataset, "folder", w.root)


def test_truncated_jpeg(make_icl, rng):
    w = make_icl(frames=2)
    image = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    for i in range(2):
        (w.root / "color" / f"{i:05d}.png").unlink()
        cv2.imwrite(str(w.root / "color" / f"{i:05d}.jpg"), image)
    _truncate(w.root / "color" / "00001.jpg")
    agent = load_dataset("icl", w.root).agents[0]
    expect_error(w.root / "color" / "00001.jpg", "truncated JPEG", agent.__getitem__, 1)


def test_not_an_image(make_folder):
    w = make_folder(frames=2)
    (w.root / "depth" / "00001.png").write_bytes(b"not a png at all")
    agent = load_dataset("folder", w.root).agents[0]
    expect_error(w.root / "depth" / "00001.png", "unreadable depth image", agent.__getitem__, 1)


def test_count_mismatch(make_folder):
    w = make_folder(frames=3)
    (w.root / "depth" / "00001.png").unlink()
    expect_error(w.root / "depth", r"2 depth images but .*rgb has 3 rgb images", load_dataset, "folder", w.root)


def test_depth_8bit(make_folder):
    w = make_folder(frames=2)
    cv2.imwrite(str(w.root / "depth" / "00000.png"), np.full((24, 32), 200, np.uint8))
    expect_error(w.root / "depth" / "00000.png", "depth image is uint8, expected uint16", load_dataset, "folder", w.root)


def test_depth_three_channels(make_folder):
    w = make_folder(frames=2)
    cv2.imwrite(str(w.root / "depth" / "00001.png"), np.full((24, 32, 3), 900, np.uint16))
    agent = load_dataset("folder", w.root).agents[0]
    expect_error(w.root / "depth" / "00001.png", "depth image has 3 channels", agent.__getitem__, 1)


def test_rgb_and_depth_sizes_differ(make_folder):
    w = make_folder(frames=2)
    cv2.imwrite(str(w.root / "depth" / "00000.png"), np.full((12, 16), 900, np.uint16))
    expect_error(w.root / "depth" / "00000.png", r"depth is 16x12 but rgb 00000.png is 32x24", load_dataset, "folder", w.root)


def test_image_size_changes_mid_sequence(make_folder):
    w = make_folder(frames=2)
    cv2.imwrite(str(w.root / "rgb" / "00001.png"), np.zeros((12, 16, 3), np.uint8))
    cv2.imwrite(str(w.root / "depth" / "00001.png"), np.full((12, 16), 900, np.uint16))
    agent = load_dataset("folder", w.root).agents[0]
    expect_error(w.root / "rgb" / "00001.png", "image is 16x12 but the intrinsics are for 32x24", agent.__getitem__, 1)


# --- poses --------------------------------------------------------------------------------------------


def _replace_line(path: Path, index: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[index] = text
    path.write_text("\n".join(lines) + "\n")


def test_non_finite_pose(make_replica, make_pose_txt):
    scene, _ = make_replica(agents=1, frames=3)
    traj = scene / "agent_0" / "traj.txt"
    values = traj.read_text().splitlines()[1].split()
    values[3] = "nan"
    _replace_line(traj, 1, " ".join(values))
    expect_error(traj, r"line 2: non-finite pose value", load_dataset, "replica_multiagent", scene)

    w = make_pose_txt(frames=3)
    _replace_line(w.root / "pose.txt", 2, "0 0 inf 0 0 0 1")
    expect_error(w.root / "pose.txt", r"line 3: non-finite", load_dataset, "pose_txt", w.root, **FOLDER_INTRINSICS)


def test_non_rigid_pose(make_replica, make_icl):
    scene, written = make_replica(agents=1, frames=3)
    traj = scene / "agent_0" / "traj.txt"
    T = written[0].poses[2].copy()
    T[:3, :3] *= 1.01  # a 1 % scale is not a rotation
    _replace_line(traj, 2, " ".join(f"{v:.17g}" for v in T.reshape(-1)))
    expect_error(traj, r"line 3 \(frame 2\): not a rigid transform \(rigidity error", load_dataset, "auto", scene)

    w = make_icl(frames=3)
    log = w.root / "trajectory.log"
    _replace_line(log, 6, "0 0 0 5")  # frame 1's first matrix row
    expect_error(log, r"line 7 \(frame 1\): not a rigid transform", load_dataset, "icl", w.root)


def test_bad_trajectory_syntax(make_replica, make_icl):
    scene, _ = make_replica(agents=1, frames=2)
    traj = scene / "agent_0" / "traj.txt"
    _replace_line(traj, 1, "1 0 0 0 0 1 0 0 0 0 1 0")
    expect_error(traj, r"line 2: expected 16 numbers \(row-major 4x4\), got 12", load_dataset, "auto", scene)
    _replace_line(traj, 1, "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 one")
    expect_error(traj, r"line 2: not a number: 'one'", load_dataset, "auto", scene)

    w = make_icl(frames=3)
    log = w.root / "trajectory.log"
    original = log.read_text()
    _replace_line(log, 5, "frame one")
    expect_error(log, r"line 6: expected a metadata line of 3 integers", load_dataset, "icl", w.root)
    log.write_text(original)
    _replace_line(log, 8, "0 0 1")
    expect_error(log, r"line 9: expected 4 numbers \(a matrix row\), got 3", load_dataset, "icl", w.root)
    log.write_text("\n".join(original.splitlines()[:-2]) + "\n")
    expect_error(log, r"line 11: file ends inside a 5-line block", load_dataset, "icl", w.root)


def test_bad_quaternion(make_pose_txt):
    w = make_pose_txt(frames=2)
    _replace_line(w.root / "pose.txt", 0, "0 0 0 0.5 0.5 0.5 0.1")
    expect_error(w.root / "pose.txt", r"line 1: quaternion norm 0.8\d* is not 1", load_dataset, "pose_txt", w.root,
                 **FOLDER_INTRINSICS)
    _replace_line(w.root / "pose.txt", 0, "0 0 0 0 0 1")
    expect_error(w.root / "pose.txt", r"line 1: expected 7 numbers \(tx ty tz qx qy qz qw\), got 6", load_dataset,
                 "pose_txt", w.root, **FOLDER_INTRINSICS)


def test_pose_count_mismatch(make_pose_txt, make_folder, make_poses):
    w = make_pose_txt(frames=3)
    lines = (w.root / "pose.txt").read_text().splitlines()
    (w.root / "pose.txt").write_text("\n".join(lines[:2]) + "\n")
    expect_error(w.root / "pose.txt", "2 poses for 3 frames", load_dataset, "pose_txt", w.root, **FOLDER_INTRINSICS)

    w = make_folder(frames=2)
    poses = make_poses(3)
    (w.root / "poses.txt").write_text("".join(" ".join(f"{v:.17g}" for v in T.reshape(-1)) + "\n" for T in poses))
    expect_error(w.root / "poses.txt", "3 poses for 2 frames", load_dataset, "folder", w.root)


# --- intrinsics ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "content, problem",
    [
        ({"fx": 0.0, "fy": 31.0, "cx": 15.5, "cy": 11.5}, "bad intrinsics fx=0.0"),
        ({"fx": 30.0, "fy": -3.0, "cx": 15.5, "cy": 11.5}, "bad intrinsics .*fy=-3.0"),
        ({"fx": 30.0, "fy": 31.0}, r"missing intrinsics keys \['cx', 'cy'\]"),
        ({"fx": "thirty", "fy": 31.0, "cx": 15.5, "cy": 11.5}, "'fx' must be a number"),
        ({"intrinsic_matrix": [1, 2, 3]}, "'intrinsic_matrix' must be a list of 9 numbers"),
        ({**FOLDER_INTRINSICS, "depth_scale": 0}, "depth_scale must be positive"),
    ],
)
def test_bad_intrinsics_json(make_folder, content, problem):
    w = make_folder(frames=1, intrinsics=content)
    expect_error(w.root / "intrinsics.json", problem, load_dataset, "folder", w.root)


def test_invalid_json(make_folder):
    w = make_folder(frames=1)
    (w.root / "intrinsics.json").write_text('{"fx": 30,\n "fy": }')
    expect_error(w.root / "intrinsics.json", "invalid JSON at line 2", load_dataset, "folder", w.root)


def test_bad_intrinsics_txt(make_folder):
    w = make_folder(frames=1)
    (w.root / "intrinsics.json").unlink()
    (w.root / "intrinsics.txt").write_text("30 31 15.5\n")
    expect_error(w.root / "intrinsics.txt", r"expected 4 numbers .* got 3", load_dataset, "folder", w.root)
    (w.root / "intrinsics.txt").write_text("30 0 15.5\n0 31 11.5\n1 0 1\n")
    expect_error(w.root / "intrinsics.txt", "not a pinhole matrix", load_dataset, "folder", w.root)


def test_bad_manifest_intrinsics(make_replica):
    scene, _ = make_replica(agents=1, frames=1, size=(32, 24), manifest={"fx": -1.0, "fy": 9.0, "cx": 15.5, "cy": 11.5})
    expect_error(scene / "manifest.json", "bad intrinsics fx=-1.0", load_dataset, "replica_multiagent", scene)
    (scene / "manifest.json").write_text("{")
    expect_error(scene / "manifest.json", "invalid JSON", load_dataset, "replica_multiagent", scene)


# --- depth scale --------------------------------------------------------------------------------------


def test_absurd_depth_scale_warns(make_folder, caplog):
    w = make_folder(frames=1)  # depth stored in millimetres
    with caplog.at_level(logging.WARNING, logger="cokoslam.datasets.base"):
        load_dataset("folder", w.root, depth_scale=1.0)  # -> median ~2000 m
    assert len(caplog.records) == 1
    message = caplog.records[0].getMessage()
    assert str(w.root / "depth" / "00000.png") in message
    assert "depth_scale=1000 would give" in message

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cokoslam.datasets.base"):
        load_dataset("folder", w.root, depth_scale=1e6)  # -> median ~2 mm
    assert "is the scale wrong?" in caplog.text

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cokoslam.datasets.base"):
        load_dataset("folder", w.root)
    assert caplog.text == ""


def test_bad_option_values_are_value_errors(make_folder):
    w = make_folder(frames=1)
    with pytest.raises(ValueError):
        load_dataset("folder", w.root, stride=0)
    with pytest.raises(ValueError):
        load_dataset("folder", w.root, depth_scale=-5.0)


# --- every loader, the same bad inputs ------------------------------------------------------------
# One small dataset per loader, with where its frames and poses are, so that each kind of damage
# is checked against all five loaders (the tests above each picked one or two).

REPLICA_CAMERA = {"fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5}  # manifest intrinsics for 32x24 frames


@dataclass
class Built:
    kind: str
    root: Path
    rgb: list[Path]  # per frame of agent 0
    depth: list[Path]
    pose_file: Path
    kwargs: dict


@pytest.fixture
def build(make_replica, make_tum, make_icl, make_folder, make_pose_txt, make_poses):
    def make(kind: str, manifest: dict | None = None) -> Built:
        if kind == "replica_multiagent":
            scene, _ = make_replica(agents=2, frames=3, size=(32, 24), manifest={**REPLICA_CAMERA, **(manifest or {})})
            results = scene / "agent_0" / "results"
            return Built(kind, scene, [results / f"frame{i:06d}.png" for i in range(3)],
                         [results / f"depth{i:06d}.png" for i in range(3)], scene / "agent_0" / "traj.txt", {})
        if kind == "tum":
            w, stamps = make_tum(frames=3)
            depth_stamps = stamps + 0.004
            return Built(kind, w.root, [w.root / "rgb" / f"{t:.6f}.png" for t in stamps],
                         [w.root / "depth" / f"{t:.6f}.png" for t in depth_stamps], w.root / "groundtruth.txt", {})
        if kind == "icl":
            w = make_icl(frames=3)
            return Built(kind, w.root, [w.root / "color" / f"{i:05d}.png" for i in range(3)],
                         [w.root / "depth" / f"{i:05d}.png" for i in range(3)], w.root / "trajectory.log", {})
        if kind == "folder":
            w = make_folder(frames=3)
            (w.root / "poses.txt").write_text("".join(" ".join(f"{v:.17g}" for v in T.reshape(-1)) + "\n" for T in make_poses(3)))
            return Built(kind, w.root, [w.root / "rgb" / f"{i:05d}.png" for i in range(3)],
                         [w.root / "depth" / f"{i:05d}.png" for i in range(3)], w.root / "poses.txt", {})
        assert kind == "pose_txt"
        w = make_pose_txt(frames=3)
        return Built(kind, w.root, [w.root / "color" / f"{i + 1}.png" for i in range(3)],
                     [w.root / "depth" / f"{i + 1}.pgm" for i in range(3)], w.root / "pose.txt", dict(FOLDER_INTRINSICS))

    return make


LOADERS = ["replica_multiagent", "tum", "icl", "folder", "pose_txt"]


@pytest.mark.parametrize("kind", LOADERS)
def test_every_loader_frame_deleted_after_loading(build, kind):
    b = build(kind)
    agent = load_dataset(kind, b.root, **b.kwargs).agents[0]
    b.rgb[2].unlink()
    agent[1]
    expect_error(b.rgb[2], "rgb image not found", agent.__getitem__, 2)


MISSING_DEPTH = {  # kind -> (what the message names, the problem): the missing depth image of frame 1
    "replica_multiagent": (lambda b: b.depth[1].parent, r"3 rgb but 2 depth images \(no depth000001.png for frame000001.png\)"),
    "tum": (lambda b: b.depth[1], "image listed in depth.txt not found"),
    "icl": (lambda b: b.depth[1].parent, "2 depth images but .* has 3 rgb images"),
    "folder": (lambda b: b.depth[1].parent, "2 depth images but .* has 3 rgb images"),
    "pose_txt": (lambda b: b.depth[1].parent, "2 depth images but .* has 3 rgb images"),
}


@pytest.mark.parametrize("kind", LOADERS)
def test_every_loader_missing_depth_image(build, kind):
    b = build(kind)
    b.depth[1].unlink()
    names, problem = MISSING_DEPTH[kind]
    expect_error(names(b), problem, load_dataset, kind, b.root, **b.kwargs)


@pytest.mark.parametrize("kind", LOADERS)
def test_every_loader_truncated_depth_image(build, kind):
    b = build(kind)
    agent = load_dataset(kind, b.root, **b.kwargs).agents[0]
    _truncate(b.depth[2])
    expect_error(b.depth[2], "unreadable depth image", agent.__getitem__, 2)
    _truncate(b.depth[0])  # the first frame is read at load time: it fails there
    expect_error(b.depth[0], "unreadable depth image", load_dataset, kind, b.root, **b.kwargs)


WRONG_SCALE = {  # kind -> (load keyword arguments or manifest change, "too far" or "too near")
    "replica_multiagent": ({"manifest": {"depth_scale": 6553.5 * 1000}}, "near"),  # stored / 6553500: ~0.3 mm
    "tum": ({"depth_scale": 1.0}, "far"),  # stored 5000/m read as metres: ~10 km
    "icl": ({"depth_scale": 1e6}, "near"),
    "pose_txt": ({"depth_scale": 1.0}, "far"),
}


@pytest.mark.parametrize("kind", sorted(WRONG_SCALE))
def test_every_loader_warns_once_about_an_absurd_depth_scale(build, kind, caplog):
    change, direction = WRONG_SCALE[kind]
    b = build(kind, manifest=change.get("manifest"))
    kwargs = {**b.kwargs, **{k: v for k, v in change.items() if k != "manifest"}}
    with caplog.at_level(logging.WARNING, logger="cokoslam.datasets.base"):
        ds = load_dataset(kind, b.root, **kwargs)
    warnings = [r.getMessage() for r in caplog.records if "is the scale wrong?" in r.getMessage()]
    assert len(warnings) == 1, warnings  # one per dataset, even with two agents sharing the scale (replica)
    assert str(b.depth[0]) in warnings[0]
    median = float(np.median(ds.agents[0][0].depth[ds.agents[0][0].depth > 0]))
    assert (median > 50.0) if direction == "far" else (median < 0.05)
    assert all(a.depth_scale_suspect for a in ds.agents.values())


NON_RIGID = {  # kind -> (pose-file line index to replace (0-based), its 1-based number in the message, frame, text maker)
    # a reflection: orthonormal, but det = -1 (no rotation does that)
    "replica_multiagent": (1, 2, 1, lambda: " ".join(str(v) for v in np.diag([1.0, 1.0, -1.0, 1.0]).reshape(-1))),
    "folder": (2, 3, 2, lambda: " ".join(str(v) for v in np.diag([-1.0, 1.0, 1.0, 1.0]).reshape(-1))),
    "icl": (11, 12, 2, lambda: "-1 0 0 0"),  # frame 2's first matrix row: a mirrored x axis
}
BAD_QUATERNION = {  # kind -> (line index, 1-based number): a zero quaternion is no rotation at all
    "tum": (2, 3, "100.0000 0 0 0 0 0 0 0"),
    "pose_txt": (1, 2, "0.1 0.2 0.3 0 0 0 0"),
}


@pytest.mark.parametrize("kind", LOADERS)
def test_every_loader_rejects_a_non_rigid_pose_naming_file_and_line(build, kind):
    b = build(kind)
    if kind in NON_RIGID:
        index, line, frame, text = NON_RIGID[kind]
        _replace_line(b.pose_file, index, text())
        expect_error(b.pose_file, rf"line {line} \(frame {frame}\): not a rigid transform", load_dataset, kind, b.root, **b.kwargs)
    else:
        index, line, text = BAD_QUATERNION[kind]
        _replace_line(b.pose_file, index, text)
        expect_error(b.pose_file, rf"line {line}: quaternion norm 0 is not 1", load_dataset, kind, b.root, **b.kwargs)
