"""The dataset contract: FileRGBDSequence options, lazy reads, MultiAgentDataset, describe."""

from __future__ import annotations

import numpy as np
import pytest

from cokoslam.datasets import FileRGBDSequence, LoadOptions, MultiAgentDataset, RGBDDataset, describe
from cokoslam.datasets._io import list_images
from cokoslam.datasets.base import single_agent
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert, is_rigid
from cokoslam.types import Intrinsics

INTRINSICS = Intrinsics(30.0, 31.0, 15.5, 11.5, 32, 24)


def _sequence(written, options=LoadOptions(), poses=None, timestamps=None, scale=1000.0):
    rgb = list_images(written.root / "rgb", (".png",), "rgb")
    depth = list_images(written.root / "depth", (".png",), "depth")
    return FileRGBDSequence(
        "seq", rgb, depth, scale, INTRINSICS, world_poses=poses, timestamps=timestamps, options=options
    )


def test_frames_come_back_as_written(make_image_folder):
    w = make_image_folder(frames=3)
    seq = _sequence(w)
    assert isinstance(seq, RGBDDataset)
    assert len(seq) == 3 and seq.intrinsics == INTRINSICS
    for i, frame in enumerate(seq):
        assert frame.index == i
        assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (24, 32, 3)
        np.testing.assert_array_equal(frame.rgb, w.rgb[i])  # RGB order, not cv2's BGR
        assert frame.depth.dtype == np.float32
        np.testing.assert_allclose(frame.depth, w.depth_raw[i] / 1000.0, rtol=1e-6)
        assert (frame.depth[w.depth_raw[i] == 0] == 0).all()
        assert frame.gt_pose is None and frame.timestamp is None
    np.testing.assert_array_equal(seq[-1].rgb, w.rgb[2])
    with pytest.raises(IndexError):
        seq[3]


def test_reads_are_lazy(make_image_folder):
    w = make_image_folder(frames=3)
    seq = _sequence(w)
    (w.root / "rgb" / "00002.png").unlink()  # after construction: only frame 2 fails, on access
    seq[1]
    with pytest.raises(DatasetError, match="00002.png"):
        seq[2]


def test_stride_frame_limit_and_relative_poses(make_image_folder, make_poses):
    w = make_image_folder(frames=7)
    poses = make_poses(7)
    stamps = np.arange(7) * 0.1
    seq = _sequence(w, LoadOptions(stride=2, frame_limit=3), poses=poses, timestamps=stamps)
    assert len(seq) == 3
    np.testing.assert_array_equal(seq.source_indices, [0, 2, 4])
    np.testing.assert_array_equal(seq[1].rgb, w.rgb[2])
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.2, 0.4])
    assert seq[2].timestamp == pytest.approx(0.4)
    np.testing.assert_array_equal(seq.gt_poses[0], np.eye(4))
    for k, i in enumerate([0, 2, 4]):
        np.testing.assert_allclose(seq.gt_poses[k], invert(poses[0]) @ poses[i], atol=1e-12)
        assert is_rigid(seq.gt_poses[k])
    np.testing.assert_allclose(seq.world_from_first, poses[0])
    np.testing.assert_allclose(seq[1].gt_pose, seq.gt_poses[1])
    with pytest.raises(ValueError):
        seq.gt_poses[0, 0, 0] = 2.0  # read-only: nobody edits ground truth in place


def test_frame_limit_larger_than_sequence(make_image_folder):
    seq = _sequence(make_image_folder(frames=3), LoadOptions(stride=2, frame_limit=10))
    assert len(seq) == 2


@pytest.mark.parametrize("resize", [(16, 12), [16, 12], "16x12", 0.5])
def test_resize_scales_intrinsics_and_images(make_image_folder, resize):
    w = make_image_folder(frames=2)
    seq = _sequence(w, LoadOptions(resize=resize))
    assert seq.intrinsics == INTRINSICS.scaled(16, 12)
    assert seq.native_intrinsics == INTRINSICS
    frame = seq[0]
    assert frame.rgb.shape == (12, 16, 3) and frame.depth.shape == (12, 16)
    assert frame.intrinsics == seq.intrinsics
    # nearest-neighbour depth: every value is one of the measured ones, none blended
    assert set(np.unique(frame.depth)) <= set(np.unique(w.depth_raw[0].astype(np.float32) / np.float32(1000.0)))


def test_resize_non_uniform(make_image_folder):
    seq = _sequence(make_image_folder(frames=1), LoadOptions(resize=(32, 12)))
    assert seq.intrinsics.fx == pytest.approx(30.0) and seq.intrinsics.fy == pytest.approx(15.5)
    assert seq[0].depth.shape == (12, 32)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"stride": 0},
        {"stride": 1.5},
        {"frame_limit": 0},
        {"resize": "big"},
        {"resize": (0, 10)},
        {"resize": 1.5},
        {"resize": -0.5},
    ],
)
def test_bad_options(kwargs):
    with pytest.raises(ValueError):
        LoadOptions(**kwargs)


def test_resize_cannot_upscale(make_image_folder):
    with pytest.raises(ValueError, match="only downscales"):
        _sequence(make_image_folder(frames=1), LoadOptions(resize=(64, 48)))


def test_multi_agent_relative_gt(make_poses):
    worlds = make_poses(3)
    ds = MultiAgentDataset("x", agents={0: None, 1: None, 2: None}, gt_world_from_agent=dict(enumerate(worlds)))
    np.testing.assert_allclose(ds.relative_gt(0, 2), invert(worlds[0]) @ worlds[2], atol=1e-12)
    np.testing.assert_allclose(ds.relative_gt(1, 1), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(ds.relative_gt(0, 1) @ ds.relative_gt(1, 0), np.eye(4), atol=1e-12)
    with pytest.raises(ValueError):
        ds.relative_gt(0, 5)
    with pytest.raises(DatasetError, match="no ground-truth"):
        MultiAgentDataset("y", agents={0: None}).relative_gt(0, 0)
    with pytest.raises(ValueError, match="0..n-1"):
        MultiAgentDataset("z", agents={1: None})


def test_single_agent_and_describe(make_image_folder, make_poses):
    w = make_image_folder(frames=3)
    poses = make_poses(3)
    ds = single_agent("folder", w.root, _sequence(w, poses=poses), notes=("hello",))
    assert list(ds.agents) == [0]
    np.testing.assert_allclose(ds.gt_world_from_agent[0], poses[0])
    text = describe(ds)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    for expected in ("folder", str(w.root), "3 frames", "32x24", "fx=30.00", "GT poses: yes", f"{steps:.2f} m", "hello"):
        assert expected in text
    depth0 = w.depth_raw[0][w.depth_raw[0] > 0] / 1000.0
    assert f"depth {depth0.min():.2f}-{depth0.max():.2f} m" in text


def test_describe_without_poses(make_image_folder):
    w = make_image_folder(frames=2)
    text = describe(single_agent("folder", w.root, _sequence(w)))
    assert "GT poses: no" in text and "ground-truth agent transforms: no" in text


def test_resized_depth_is_sampled_at_pixel_centres(make_image_folder):
    """Downscaling by 3 keeps the centre pixel of each 3x3 block, where Intrinsics.scaled puts it."""
    import cv2

    w = make_image_folder(frames=1, size=(30, 24))
    columns = np.tile(np.arange(1, 31, dtype=np.uint16) * 100, (24, 1))  # depth encodes its column + 1
    cv2.imwrite(str(w.root / "depth" / "00000.png"), columns)
    rgb = list_images(w.root / "rgb", (".png",), "rgb")
    depth = list_images(w.root / "depth", (".png",), "depth")
    native = Intrinsics(30.0, 30.0, 14.5, 11.5, 30, 24)
    seq = FileRGBDSequence("seq", rgb, depth, 1000.0, native, options=LoadOptions(resize=(10, 8)))
    frame = seq[0]
    np.testing.assert_allclose(frame.depth[0], (3 * np.arange(10) + 1 + 1) * 0.1, rtol=1e-6)
    assert seq.intrinsics.cx == pytest.approx((14.5 + 0.5) / 3 - 0.5)
