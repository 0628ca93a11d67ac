"""The rosbag kind on real bags written with the `rosbags` writers (ROS 1, ROS 2 sqlite3 and MCAP)
from ICL-NUIM frames in ../shared/data: frames, intrinsics and ground truth must equal what the ICL
folder loader reads from the same files, and every bad input is a one-line DatasetError."""

from __future__ import annotations

import pickle
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.datasets import detect_kind, load_dataset
from cokoslam.datasets.rosbag import Bag, format_inventory, scan
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert

from .test_errors import expect_error

pytestmark = pytest.mark.shared_data

ICL = "icl_livingroom1_micro"
SIZE = (160, 120)  # unit-test bags hold the frames at this size (the folder loader's resize=SIZE)
T0_NS = 1_700_000_000 * 10**9  # an epoch-like start: stamps must survive float seconds
PERIOD_NS = 33_333_333  # 30 Hz
LATENCY_NS = 7_000_000  # receive (bag) time after the header stamp
DEPTH_OFFSET_NS = 4_000_000  # depth stamps 4 ms after the colour stamps


@dataclass
class Frames:
    rgb: np.ndarray  # [F, H, W, 3] uint8 RGB
    depth_raw: np.ndarray  # [F, H, W] uint16 millimetres
    camera: tuple[float, float, float, float]  # fx, fy, cx, cy at this size
    poses: np.ndarray  # [F, 4, 4] camera-to-world in the trajectory's world frame
    reference: object  # the ICL folder loader's sequence of the same frames at the same size


def icl_frames(root: Path, n: int, size: tuple[int, int] | None = SIZE, first: int = 0) -> Frames:
    """Frames first..first+n-1 of the ICL folder, downscaled as FileRGBDSequence does for resize=size."""
    full = load_dataset("icl", root).agents[0]
    reference = load_dataset("icl", root, resize=size).agents[0]
    rgb, depth = [], []
    for i in range(first, first + n):
        image = cv2.cvtColor(cv2.imread(str(full.rgb_path(i)), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        raw = cv2.imread(str(full.depth_path(i)), cv2.IMREAD_UNCHANGED)
        if size is not None:
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            raw = cv2.resize(raw, size, interpolation=cv2.INTER_NEAREST_EXACT)
        rgb.append(image)
        depth.append(raw)
    K = reference.intrinsics
    poses = (full.world_from_first @ full.gt_poses)[first : first + n]
    return Frames(np.stack(rgb), np.stack(depth), (K.fx, K.fy, K.cx, K.cy), poses, reference)


@pytest.fixture(scope="module")
def icl_root():
    from .conftest import SHARED_DATA

    root = SHARED_DATA / ICL
    if not root.is_dir():
        pytest.skip(f"../shared/data not found: {root}")
    return root


@pytest.fixture(scope="module")
def frames(icl_root) -> Frames:
    return icl_frames(icl_root, 12)


# --- writing bags ---------------------------------------------------------------------------------


class BagWriter:
    """One bag written with rosbags: fmt "ros1" (.bag), "sqlite3" or "mcap" (ROS 2 folders)."""

    def __init__(self, path: Path, fmt: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = fmt == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:  # the Noetic store lacks tf2_msgs; its definition, as realsense-ros bags embed it
            from rosbags.typesys import get_types_from_msg

            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer(path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.connections: dict[str, object] = {}
        self.seq = 0

    def make(self, typename: str, **values):
        """A message of `typename`; keys match field names case-insensitively (ROS 1's K vs ROS 2's k)."""
        fields = {name.lower(): name for name, _ in self.ts.fielddefs[typename][1]}
        if "seq" in fields and "seq" not in values:
            values["seq"] = 0
        return self.ts.types[typename](**{fields[k.lower()]: v for k, v in values.items()})

    def header(self, stamp_ns: int, frame_id: str = "camera"):
        time = self.make("builtin_interfaces/msg/Time", sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        return self.make("std_msgs/msg/Header", stamp=time, frame_id=frame_id)

    def write(self, topic: str, typename: str, receive_ns: int, msg) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, typename, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, typename) if self.ros1 else self.ts.serialize_cdr(msg, typename)
        self.writer.write(self.connections[topic], receive_ns, data)

    def image(self, topic: str, stamp_ns: int, array: np.ndarray, encoding: str) -> None:
        height, width = array.shape[:2]
        data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        msg = self.make("sensor_msgs/msg/Image", header=self.header(stamp_ns), height=height, width=width,
                        encoding=encoding, is_bigendian=0, step=data.size // height, data=data)
        self.write(topic, "sensor_msgs/msg/Image", stamp_ns + LATENCY_NS, msg)

    def compressed(self, topic: str, stamp_ns: int, data: bytes, fmt: str) -> None:
        msg = self.make("sensor_msgs/msg/CompressedImage", header=self.header(stamp_ns), format=fmt,
                        data=np.frombuffer(data, dtype=np.uint8))
        self.write(topic, "sensor_msgs/msg/CompressedImage", stamp_ns + LATENCY_NS, msg)

    def camera_info(self, topic: str, stamp_ns: int, camera, size) -> None:
        fx, fy, cx, cy = camera
        roi = self.make("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = self.make("sensor_msgs/msg/CameraInfo", header=self.header(stamp_ns), height=size[1], width=size[0],
                        distortion_model="plumb_bob", d=np.zeros(5), k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]),
                        r=np.eye(3).reshape(-1), p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]),
                        binning_x=0, binning_y=0, roi=roi)
        self.write(topic, "sensor_msgs/msg/CameraInfo", stamp_ns + LATENCY_NS, msg)

    def _pose(self, T: np.ndarray):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        point = self.make("geometry_msgs/msg/Point", x=T[0, 3], y=T[1, 3], z=T[2, 3])
        quat = self.make("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])
        return self.make("geometry_msgs/msg/Pose", position=point, orientation=quat)

    def pose(self, topic: str, stamp_ns: int, T: np.ndarray) -> None:
        msg = self.make("geometry_msgs/msg/PoseStamped", header=self.header(stamp_ns, "world"), pose=self._pose(T))
        self.write(topic, "geometry_msgs/msg/PoseStamped", stamp_ns + LATENCY_NS, msg)

    def odometry(self, topic: str, stamp_ns: int, T: np.ndarray) -> None:
        zero = self.make("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        twist = self.make("geometry_msgs/msg/Twist", linear=zero, angular=zero)
        msg = self.make("nav_msgs/msg/Odometry", header=self.header(stamp_ns, "world"), child_frame_id="camera",
                        pose=self.make("geometry_msgs/msg/PoseWithCovariance", pose=self._pose(T), covariance=np.zeros(36)),
                        twist=self.make("geometry_msgs/msg/TwistWithCovariance", twist=twist, covariance=np.zeros(36)))
        self.write(topic, "nav_msgs/msg/Odometry", stamp_ns + LATENCY_NS, msg)

    def tf(self, topic: str, stamp_ns: int, edges: list[tuple[str, str, np.ndarray]]) -> None:
        transforms = []
        for parent, child, T in edges:
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            transform = self.make(
                "geometry_msgs/msg/Transform",
                translation=self.make("geometry_msgs/msg/Vector3", x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                rotation=self.make("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))
            transforms.append(self.make("geometry_msgs/msg/TransformStamped", header=self.header(stamp_ns, parent),
                                        child_frame_id=child, transform=transform))
        self.write(topic, "tf2_msgs/msg/TFMessage", stamp_ns + LATENCY_NS, self.make("tf2_msgs/msg/TFMessage", transforms=transforms))

    def close(self) -> None:
        self.writer.close()


def stamp(i: int) -> int:
    return T0_NS + i * PERIOD_NS


def jpeg(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return data.tobytes()


def compressed_depth(raw: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", raw)
    assert ok
    return struct.pack("<iff", 0, 0.0, 0.0) + data.tobytes()


def write_camera(w: BagWriter, f: Frames, ns: str = "/camera", *, rgb: str = "rgb8", depth: str = "16UC1",
                 gt: str | None = "pose", rgb_topic: str = "color/image_raw", depth_topic: str = "depth/image_raw",
                 info_topic: str = "color/camera_info", depth_offset_ns: int = DEPTH_OFFSET_NS) -> None:
    """f's frames as one camera under `ns`: colour (rgb8 / bgr8 / rgba8 / bgra8 / mono8 / jpeg), depth
    (16UC1 / 32FC1 / compressedDepth), CameraInfo, and ground truth (pose / odom / None)."""
    size = (f.rgb.shape[2], f.rgb.shape[1])
    for i in range(len(f.rgb)):
        t = stamp(i)
        image = f.rgb[i]
        if rgb == "jpeg":
            w.compressed(f"{ns}/{rgb_topic}/compressed", t, jpeg(image), "rgb8; jpeg compressed bgr8")
        else:
            converted = {"rgb8": image, "bgr8": image[..., ::-1],
                         "rgba8": np.dstack([image, np.full(image.shape[:2], 255, np.uint8)]),
                         "bgra8": np.dstack([image[..., ::-1], np.full(image.shape[:2], 7, np.uint8)]),
                         "mono8": image[..., 1]}[rgb]
            w.image(f"{ns}/{rgb_topic}", t, converted, rgb)
        td = t + depth_offset_ns
        if depth == "compressedDepth":
            w.compressed(f"{ns}/{depth_topic}/compressedDepth", td, compressed_depth(f.depth_raw[i]), "16UC1; compressedDepth png")
        elif depth == "32FC1":
            metres = f.depth_raw[i].astype(np.float32) / np.float32(1000.0)
            metres[f.depth_raw[i] == 0] = np.nan
            w.image(f"{ns}/{depth_topic}", td, metres, "32FC1")
        else:
            w.image(f"{ns}/{depth_topic}", td, f.depth_raw[i], depth)
        w.camera_info(f"{ns}/{info_topic}", t, f.camera, size)
        if gt == "pose":
            w.pose(f"{ns}/gt_pose", t, f.poses[i])
        elif gt == "odom":
            w.odometry(f"{ns}/odom", t, f.poses[i])


def write_bag(path: Path, fmt: str, f: Frames, **kwargs) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    w = BagWriter(path, fmt)
    write_camera(w, f, **kwargs)
    w.close()
    return path


# RealSense (realsense-ros / the SDK's rosbag recorder) topic layout, ROS 1
RS_COLOR = "/camera/color/image_raw"
RS_ALIGNED = "/camera/aligned_depth_to_color/image_raw"
RS_OPTICAL = "camera_color_optical_frame"
LINK_TO_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.015], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def write_realsense_bag(path: Path, f: Frames, frames: int | None = None) -> Path:
    """What realsense-ros records: colour rgb8, raw depth and depth aligned to colour (16UC1), infra1
    mono8, a CameraInfo per stream, static TF from camera_link to the optical frames, and (our
    ground truth) dynamic TF world -> camera_link."""
    w = BagWriter(path, "ros1")
    n = len(f.rgb) if frames is None else frames
    size = (f.rgb.shape[2], f.rgb.shape[1])
    w.tf("/tf_static", stamp(0), [("camera_link", "camera_color_frame", np.eye(4)),
                                  ("camera_color_frame", RS_OPTICAL, LINK_TO_OPTICAL)])
    for i in range(n):
        t = stamp(i)
        w.image(RS_COLOR, t, f.rgb[i], "rgb8")
        w.camera_info("/camera/color/camera_info", t, f.camera, size)
        w.image(RS_ALIGNED, t + DEPTH_OFFSET_NS, f.depth_raw[i], "16UC1")
        w.camera_info("/camera/aligned_depth_to_color/camera_info", t + DEPTH_OFFSET_NS, f.camera, size)
        w.image("/camera/depth/image_rect_raw", t + DEPTH_OFFSET_NS, f.depth_raw[i][::-1].copy(), "16UC1")  # not aligned
        w.camera_info("/camera/depth/camera_info", t + DEPTH_OFFSET_NS, (1.0, 1.0, 1.0, 1.0), size)
        w.image("/camera/infra1/image_rect_raw", t, f.rgb[i][..., 0].copy(), "mono8")
        w.tf("/tf", t, [("world", "camera_link", f.poses[i] @ invert(LINK_TO_OPTICAL))])
    w.close()
    return path


# --- checks -----------------------------------------------------------------------------------------


def assert_same_frames(seq, f: Frames, *, jpeg_bound: tuple[float, int] | None = None) -> None:
    """seq's frames equal the folder loader's (the reference) frame by frame; JPEG colour within
    (mean, max) absolute error bounds."""
    assert len(seq) == len(f.rgb)
    assert seq.intrinsics == f.reference.intrinsics
    for i in range(len(seq)):
        frame, ref = seq[i], f.reference[i]
        assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == ref.rgb.shape
        if jpeg_bound is None:
            np.testing.assert_array_equal(frame.rgb, ref.rgb)
        else:
            err = np.abs(frame.rgb.astype(int) - ref.rgb.astype(int))
            assert err.mean() < jpeg_bound[0] and err.max() <= jpeg_bound[1], (err.mean(), err.max())
        assert frame.depth.dtype == np.float32
        np.testing.assert_array_equal(frame.depth, ref.depth)


def assert_same_gt(seq, f: Frames) -> None:
    assert seq.gt_poses is not None
    np.testing.assert_allclose(seq.gt_poses, f.reference.gt_poses[: len(seq)], atol=1e-9)
    np.testing.assert_allclose(seq.world_from_first, f.poses[0], atol=1e-9)


# --- the cases --------------------------------------------------------------------------------------


def test_ros2_mcap_raw_image_camera_info_pose_ground_truth(tmp_path, frames):
    bag = write_bag(tmp_path / "cam_mcap", "mcap", frames)
    assert detect_kind(bag) == "rosbag"
    ds = load_dataset("auto", bag, gt_topic="/camera/gt_pose")
    assert ds.kind == "rosbag" and list(ds.agents) == [0]
    seq = ds.agents[0]
    assert_same_frames(seq, frames)
    assert_same_gt(seq, frames)
    np.testing.assert_allclose(seq.timestamps, (T0_NS + np.arange(12) * PERIOD_NS) * 1e-9, rtol=0, atol=1e-6)
    assert "12 pairs within 0.02 s (max |dt| 4.0 ms), 0 rgb and 0 depth unpaired" in ds.notes[0]
    assert "intrinsics from CameraInfo /camera/color/camera_info" in ds.notes[0]
    assert "GT PoseStamped /camera/gt_pose" in ds.notes[0]


def test_lone_mcap_file_and_relative_gt_topic(tmp_path, frames):
    write_bag(tmp_path / "cam", "mcap", frames)
    lone = tmp_path / "cam.mcap"
    next((tmp_path / "cam").glob("*.mcap")).rename(lone)
    assert detect_kind(lone) == "rosbag"
    seq = load_dataset("rosbag", lone, gt_topic="gt_pose").agents[0]  # inside the agent's namespace
    assert_same_gt(seq, frames)


def test_ros1_realsense_layout_with_tf_ground_truth(tmp_path, frames):
    bag = write_realsense_bag(tmp_path / "realsense.bag", frames)
    assert detect_kind(bag) == "rosbag"
    # aligned depth wins over depth/image_rect_raw, colour over infra1 mono8
    ds = load_dataset("auto", bag, gt_frame=RS_OPTICAL)
    seq = ds.agents[0]
    assert seq.topics == (RS_COLOR, RS_ALIGNED)
    assert_same_frames(seq, frames)
    assert_same_gt(seq, frames)
    assert f"GT TF world -> {RS_OPTICAL} (3 links)" in ds.notes[0]
    # the chain can start below the root: camera_link -> optical is the static LINK_TO_OPTICAL
    seq = load_dataset("rosbag", bag, gt_frame=RS_OPTICAL, gt_parent_frame="camera_link").agents[0]
    assert seq.gt_poses is not None and np.allclose(seq.world_from_first, LINK_TO_OPTICAL)


def test_ros2_sqlite3_jpeg_colour_and_compressed_depth(tmp_path, frames):
    bag = write_bag(tmp_path / "cam_sqlite", "sqlite3", frames, rgb="jpeg", depth="compressedDepth", gt="odom")
    ds = load_dataset("auto", bag, gt_topic="/camera/odom")
    seq = ds.agents[0]
    assert seq.topics == ("/camera/color/image_raw/compressed", "/camera/depth/image_raw/compressedDepth")
    assert_same_frames(seq, frames, jpeg_bound=(2.5, 56))  # depth exact (PNG); JPEG q95 measured <= 2.16 mean, <= 46 max
    assert_same_gt(seq, frames)


@pytest.mark.parametrize("encoding", ["bgr8", "rgba8", "bgra8", "mono8"])
def test_colour_encodings(tmp_path, frames, encoding):
    f = Frames(frames.rgb[:2], frames.depth_raw[:2], frames.camera, frames.poses[:2], frames.reference)
    seq = load_dataset("rosbag", write_bag(tmp_path / "b", "mcap", f, rgb=encoding, gt=None)).agents[0]
    expected = f.reference[1].rgb
    if encoding == "mono8":
        expected = np.repeat(expected[..., 1:2], 3, axis=2)
    np.testing.assert_array_equal(seq[1].rgb, expected)


def test_depth_32fc1_in_metres_nan_invalid(tmp_path, frames):
    f = Frames(frames.rgb[:3], frames.depth_raw[:3], frames.camera, frames.poses[:3], frames.reference)
    seq = load_dataset("rosbag", write_bag(tmp_path / "b.bag", "ros1", f, depth="32FC1", gt=None)).agents[0]
    for i in range(3):
        np.testing.assert_array_equal(seq[i].depth, f.reference[i].depth)  # NaN -> 0, metres kept


def test_load_options_and_depth_scale(tmp_path, frames):
    bag = write_bag(tmp_path / "b", "mcap", frames)
    seq = load_dataset("rosbag", bag, stride=3, frame_limit=3, resize=(80, 60), gt_topic="gt_pose").agents[0]
    assert len(seq) == 3 and list(seq.source_indices) == [0, 3, 6]
    assert (seq.intrinsics.width, seq.intrinsics.height) == (80, 60)
    assert seq.intrinsics == frames.reference.intrinsics.scaled(80, 60)
    assert seq[2].rgb.shape == (60, 80, 3) and seq[2].depth.shape == (60, 80)
    np.testing.assert_allclose(seq.gt_poses[2], invert(frames.poses[0]) @ frames.poses[6], atol=1e-9)
    half = load_dataset("rosbag", bag, depth_scale=2000.0).agents[0]
    np.testing.assert_allclose(half[0].depth * 2, frames.reference[0].depth, rtol=1e-6)


def test_intrinsics_override_without_camera_info(tmp_path, frames):
    bag = write_bag(tmp_path / "b", "mcap", frames, info_topic="other/camera_info", gt=None)
    expect_error(bag, r"no CameraInfo beside /camera/color/image_raw \(CameraInfo topics: /camera/other/camera_info\)",
                 load_dataset, "rosbag", bag)
    seq = load_dataset("rosbag", bag, fx=100.0, fy=101.0, cx=80.0, cy=60.0).agents[0]
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.cx, seq.intrinsics.cy) == (100.0, 101.0, 80.0, 60.0)
    seq = load_dataset("rosbag", bag, camera_info_topic="/camera/other/camera_info").agents[0]
    assert seq.intrinsics == frames.reference.intrinsics


def test_two_namespaces_in_one_bag_are_two_agents(tmp_path, icl_root, frames):
    second = icl_frames(icl_root, 8, first=40)
    w = BagWriter(tmp_path / "two", "mcap")
    write_camera(w, frames, "/robot1")
    write_camera(w, second, "/robot2")
    w.close()
    ds = load_dataset("auto", tmp_path / "two", gt_topic="gt_pose")
    assert sorted(ds.agents) == [0, 1]
    a, b = ds.agents[0], ds.agents[1]
    assert a.topics[0] == "/robot1/color/image_raw" and b.topics[0] == "/robot2/color/image_raw"
    assert len(a) == 12 and len(b) == 8
    for k in range(8):
        np.testing.assert_array_equal(b[k].rgb, frames.reference[40 + k].rgb)
        np.testing.assert_array_equal(b[k].depth, frames.reference[40 + k].depth)
    np.testing.assert_allclose(ds.relative_gt(0, 1), invert(frames.poses[0]) @ second.poses[0], atol=1e-9)
    # naming the topics per agent gives the same split (and can reorder it)
    ds = load_dataset("rosbag", tmp_path / "two", rgb_topic=["/robot2/color/image_raw", "/robot1/color/image_raw"])
    assert ds.agents[0].topics == ("/robot2/color/image_raw", "/robot2/depth/image_raw") and len(ds.agents[1]) == 12


def test_folder_of_bags_and_bag_list(tmp_path, icl_root, frames):
    second = icl_frames(icl_root, 6, first=30)
    write_bag(tmp_path / "bags" / "a.bag", "ros1", frames)
    write_bag(tmp_path / "bags" / "b", "mcap", second)
    assert detect_kind(tmp_path / "bags") == "rosbag"
    ds = load_dataset("auto", tmp_path / "bags", gt_topic="gt_pose")
    assert [len(ds.agents[i]) for i in (0, 1)] == [12, 6]
    np.testing.assert_allclose(ds.relative_gt(0, 1), invert(frames.poses[0]) @ second.poses[0], atol=1e-9)
    ds = load_dataset("rosbag", tmp_path / "bags", bags=["b"])
    assert len(ds.agents) == 1 and len(ds.agents[0]) == 6


def test_frames_are_read_lazily_and_the_sequence_pickles(tmp_path, frames):
    bag = write_bag(tmp_path / "b.bag", "ros1", frames)
    seq = load_dataset("rosbag", bag).agents[0]
    assert seq._keys.nbytes == 12 * 4 * 8  # an index of times, no image bytes
    copy = pickle.loads(pickle.dumps(seq))
    assert copy.bag._reader is None
    np.testing.assert_array_equal(copy[5].rgb, frames.reference[5].rgb)


def test_association_tolerance_and_unpaired_frames(tmp_path, frames):
    w = BagWriter(tmp_path / "b", "mcap")
    write_camera(w, frames, gt=None)
    w.image("/camera/depth/image_raw", stamp(30), frames.depth_raw[0], "16UC1")  # a depth with no colour near it
    w.close()
    ds = load_dataset("rosbag", tmp_path / "b")
    assert len(ds.agents[0]) == 12 and "0 rgb and 1 depth unpaired" in ds.notes[0]
    bag = write_bag(tmp_path / "late", "mcap", frames, depth_offset_ns=15_000_000, gt=None)
    assert len(load_dataset("rosbag", bag).agents[0]) == 12
    expect_error(bag, r"no /camera/depth/image_raw message within 0.01 s of any /camera/color/image_raw message",
                 load_dataset, "rosbag", bag, max_dt=0.01)


def test_frames_without_ground_truth_are_dropped(tmp_path, frames):
    w = BagWriter(tmp_path / "b", "mcap")
    write_camera(w, frames, gt=None)
    for i in range(2, 12):  # no pose for frames 0 and 1
        w.pose("/camera/gt_pose", stamp(i), frames.poses[i])
    w.close()
    ds = load_dataset("rosbag", tmp_path / "b", gt_topic="/camera/gt_pose")
    assert len(ds.agents[0]) == 10
    assert any("2 of 12 frames dropped" in n for n in ds.notes)
    np.testing.assert_allclose(ds.agents[0].world_from_first, frames.poses[2], atol=1e-9)


def test_inventory_lists_topics(tmp_path, frames):
    inv = scan(Bag(write_realsense_bag(tmp_path / "rs.bag", frames, frames=4)))
    text = format_inventory(inv)
    assert f"{RS_ALIGNED}" in text and "16UC1" in text and "160x120" in text and "30.0 Hz" in text
    assert "camera_color_frame -> camera_color_optical_frame (static)" in text and "world -> camera_link (4)" in text
    assert inv.streams["/camera/infra1/image_rect_raw"].role == "rgb" and inv.streams[RS_COLOR].count == 4


def test_cli_dataset_info_on_a_bag(tmp_path, frames):
    from typer.testing import CliRunner

    from cokoslam.cli.app import app

    bag = write_realsense_bag(tmp_path / "rs.bag", frames, frames=4)
    result = CliRunner().invoke(app, ["dataset", "info", str(bag), "-o", f"gt_frame={RS_OPTICAL}"])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "bag: " in out and RS_ALIGNED in out and "sensor_msgs/msg/Image" in out
    assert f"rgb {RS_COLOR} + depth {RS_ALIGNED}: 4 pairs" in out
    assert f"GT TF world -> {RS_OPTICAL}" in out
    assert "agent 0 (rs:camera): 4 frames, 160x120" in out


def test_config_passes_rosbag_options(tmp_path, frames):
    from cokoslam.agent.run import load_configured_dataset
    from cokoslam.config import load_config
    from cokoslam.errors import ConfigError

    bag = write_bag(tmp_path / "b", "mcap", frames)
    cfg = load_config("icl", [f"dataset.path={bag}", "dataset.kind=rosbag", "dataset.resize=null",
                              "dataset.rosbag.gt_topic=gt_pose", "dataset.rosbag.max_dt=0.01"])
    assert cfg.dataset.loader_kwargs() == {"gt_topic": "gt_pose", "max_dt": 0.01}
    ds = load_configured_dataset(cfg)
    assert_same_gt(ds.agents[0], frames)
    cfg = load_config("icl", [f"dataset.path={bag}", "dataset.kind=auto", "dataset.rosbag.intrinsics=[1,2,3,4]"])
    assert cfg.dataset.loader_kwargs() == {"fx": 1.0, "fy": 2.0, "cx": 3.0, "cy": 4.0}
    with pytest.raises((ConfigError, ValueError), match="dataset.rosbag options apply to kind rosbag"):
        load_config("icl", ["dataset.rosbag.gt_topic=/x"])  # icl.yaml says kind: icl


# --- errors -----------------------------------------------------------------------------------------


def test_missing_topics(tmp_path, frames):
    bag = write_bag(tmp_path / "b", "mcap", frames)
    expect_error(bag, r"rgb_topic /cam/rgb not in the bag \(candidates: /camera/color/image_raw\)",
                 load_dataset, "rosbag", bag, rgb_topic="/cam/rgb")
    expect_error(bag, r"depth_topic /cam/depth not in the bag \(candidates: /camera/depth/image_raw\)",
                 load_dataset, "rosbag", bag, rgb_topic="/camera/color/image_raw", depth_topic="/cam/depth")
    expect_error(bag, r"gt_topic /camera/pose not in the bag \(candidates: /camera/gt_pose\)",
                 load_dataset, "rosbag", bag, gt_topic="/camera/pose")
    expect_error(bag, r"rgb_topic /camera/depth/image_raw is a sensor_msgs/msg/Image \(depth\), not rgb",
                 load_dataset, "rosbag", bag, rgb_topic="/camera/depth/image_raw")
    expect_error(bag, r"gt_frame 'optical' given but no TF topic /tf in the bag", load_dataset, "rosbag", bag, gt_frame="optical")
    rs = write_realsense_bag(tmp_path / "rs.bag", frames, frames=2)
    expect_error(rs, r"TF frame 'optical' not found \(frames: camera_color_frame, camera_color_optical_frame, camera_link, world\)",
                 load_dataset, "rosbag", rs, gt_frame="optical")
    expect_error(rs, r"TF frame 'camera_link' is not below 'camera_color_frame'", load_dataset, "rosbag", rs,
                 gt_frame="camera_link", gt_parent_frame="camera_color_frame")
    w = BagWriter(tmp_path / "nodepth", "mcap")
    w.image("/camera/color/image_raw", stamp(0), frames.rgb[0], "rgb8")
    w.close()
    expect_error(tmp_path / "nodepth", r"no depth image topic \(image topics: /camera/color/image_raw\); name one with depth_topic",
                 load_dataset, "rosbag", tmp_path / "nodepth")
    expect_error(tmp_path / "absent.bag", "bag not found", load_dataset, "rosbag", tmp_path / "absent.bag")
    (tmp_path / "empty").mkdir()
    expect_error(tmp_path / "empty", "not a bag and no bags inside", load_dataset, "rosbag", tmp_path / "empty")


def test_ambiguous_topics_name_the_candidates(tmp_path, frames):
    w = BagWriter(tmp_path / "b", "mcap")
    write_camera(w, frames, gt=None)
    write_camera(w, frames, gt=None, rgb_topic="left/image_raw", depth_topic="left_depth/image_raw", info_topic="left/camera_info")
    w.close()
    bag = tmp_path / "b"
    expect_error(bag, r"ambiguous colour topics in /camera: /camera/color/image_raw, /camera/left/image_raw; name one with rgb_topic",
                 load_dataset, "rosbag", bag)
    expect_error(bag, r"ambiguous depth topics in /camera: /camera/depth/image_raw, /camera/left_depth/image_raw; name one with depth_topic",
                 load_dataset, "rosbag", bag, rgb_topic="/camera/left/image_raw")
    seq = load_dataset("rosbag", bag, rgb_topic="/camera/left/image_raw", depth_topic="/camera/left_depth/image_raw").agents[0]
    assert seq.topics == ("/camera/left/image_raw", "/camera/left_depth/image_raw")
    expect_error(bag, r"rgb_topic lists 1 names for 2 agents|depth_topic lists 1 names for 2 agents", load_dataset, "rosbag", bag,
                 rgb_topic=["/camera/left/image_raw", "/camera/color/image_raw"], depth_topic=["/camera/depth/image_raw"])


def test_unsupported_encodings_name_topic_and_encoding(tmp_path, frames):
    w = BagWriter(tmp_path / "b", "mcap")
    write_camera(w, frames, gt=None, depth="mono16")  # mono16 is not a depth encoding we read
    w.image("/camera/color/yuv", stamp(0), frames.rgb[0][..., :2].copy(), "yuv422")
    w.close()
    bag = tmp_path / "b"
    expect_error(bag, r"no depth image topic .*unsupported encodings: /camera/color/yuv \(yuv422\), /camera/depth/image_raw \(mono16\)",
                 load_dataset, "rosbag", bag)
    expect_error(bag, r"/camera/depth/image_raw: unsupported encoding 'mono16' for depth_topic", load_dataset, "rosbag", bag,
                 rgb_topic="/camera/color/image_raw", depth_topic="/camera/depth/image_raw")
    expect_error(bag, r"/camera/color/yuv: unsupported encoding 'yuv422' for rgb_topic", load_dataset, "rosbag", bag,
                 rgb_topic="/camera/color/yuv")


def _truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("fmt", ["ros1", "sqlite3", "mcap"])
def test_truncated_bags_name_the_file(tmp_path, frames, fmt):
    bag = write_bag(tmp_path / ("b.bag" if fmt == "ros1" else "b"), fmt, frames)
    file = bag if fmt == "ros1" else next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    _truncate(file)
    with pytest.raises(DatasetError) as info:
        ds = load_dataset("rosbag", bag)
        for seq in ds.agents.values():  # a reader that opens a damaged file must fail on reading it
            list(seq)
    message = str(info.value)
    assert "\n" not in message and str(bag) in message, message
    assert "truncated or corrupt" in message or "cannot read" in message, message


def test_rosbag_options_for_another_kind(icl_root):
    expect_error(icl_root, r"gt_topic apply to ROS bags only, but this is a icl dataset", load_dataset, "auto", icl_root, gt_topic="/x")


# --- acceptance: an agent on bags reaches the folder loader's ATE ------------------------------------


@pytest.mark.slow
def test_agent_on_mcap_and_ros1_bags_matches_the_folder_loader(tmp_path, icl_root):
    """30 full-size ICL frames as a ROS 2 MCAP bag (PoseStamped ground truth) and as a RealSense-style
    ROS 1 bag (TF ground truth): the agent reads the same frames, so it reaches the same ATE."""
    from cokoslam.config import load_config
    from cokoslam.launch import run_agents_locally

    f = icl_frames(icl_root, 30, size=None)
    mcap = write_bag(tmp_path / "icl_mcap", "mcap", f)
    ros1 = write_realsense_bag(tmp_path / "icl_rs.bag", f)
    common = ["agents=[0]", "dataset.frame_limit=30"]
    runs = {
        "folder": [f"dataset.path={icl_root}"],
        "mcap": [f"dataset.path={mcap}", "dataset.kind=rosbag", "dataset.rosbag.gt_topic=gt_pose"],
        "ros1": [f"dataset.path={ros1}", "dataset.kind=rosbag", f"dataset.rosbag.gt_frame={RS_OPTICAL}"],
    }
    ate = {}
    for name, overrides in runs.items():
        cfg = load_config("icl", common + overrides)
        if name != "folder":  # the same frames, intrinsics and ground truth as the folder loader's
            seq = load_dataset("rosbag", cfg.dataset.path, resize=cfg.dataset.resize, frame_limit=30,
                               **cfg.dataset.loader_kwargs()).agents[0]
            reference = load_dataset("icl", icl_root, resize=cfg.dataset.resize, frame_limit=30).agents[0]
            assert_same_frames(seq, Frames(f.rgb, f.depth_raw, f.camera, f.poses, reference))
            np.testing.assert_allclose(seq.gt_poses, reference.gt_poses, atol=1e-9)
        ate[name] = run_agents_locally(cfg, tmp_path / f"run_{name}", progress=False)[0]["ate_rmse_cm"]
    assert ate["folder"] < 3.0, ate
    # Measured 0.231 / 0.249 / 0.248 cm: the agent itself is not bit-reproducible across runs here
    # (the mcap and ros1 runs, on identical frames, differ by up to 0.9 mm in position).
    assert abs(ate["mcap"] - ate["folder"]) < 0.1 and abs(ate["ros1"] - ate["folder"]) < 0.1, ate


# --- acceptance: two agents from two bags merge ------------------------------------------------------


@pytest.mark.slow
def test_two_agents_from_a_ros1_and_an_mcap_bag_merge(tmp_path, icl_root):
    """A folder with a ROS 1 bag (ICL frames 0-15) and a ROS 2 MCAP bag (frames 8-23), 160x120:
    `coko run icl` on it (a server and two agent processes) merges both agents, and the evaluation's
    ground truth between them is frame 8's pose relative to frame 0's. BENCHMARKS.md has the
    full-size run (frames 0-129 and 80-210)."""
    from cokoslam.config import load_config
    from cokoslam.launch import run_and_evaluate

    first, second = icl_frames(icl_root, 16), icl_frames(icl_root, 16, first=8)
    write_bag(tmp_path / "bags" / "agent0.bag", "ros1", first)
    write_bag(tmp_path / "bags" / "agent1", "mcap", second)
    cfg = load_config("icl", [f"dataset.path={tmp_path / 'bags'}", "dataset.kind=rosbag", "dataset.rosbag.gt_topic=gt_pose",
                              "merge.refine_min_passes=0", "merge.refine_iterations=50"])
    ds = load_dataset("rosbag", cfg.dataset.path, resize=cfg.dataset.resize, **cfg.dataset.loader_kwargs())
    np.testing.assert_allclose(ds.relative_gt(0, 1), invert(first.poses[0]) @ second.poses[0], atol=1e-9)  # frame 8 from frame 0
    metrics = run_and_evaluate(cfg, tmp_path / "run", progress=False, timeout_s=300)
    merge = metrics["merge"]
    assert merge["merged_agents"] == [0, 1] and merge["loops_accepted"] >= 1, merge
    # Measured on these frames (two runs): RPE 0.10 / 0.14 cm and 0.07 deg, own-frame ATE 0.24-0.28 cm;
    # ~47 s on 2 cores. Registration of one loop jitters by a few mm between runs, hence ~3x on the RPE.
    rpe = merge["relative_pose_error"]["1"]
    assert rpe["trans_cm"] < 0.5 and rpe["rot_deg"] < 0.3, rpe
    assert all(metrics["agents"][a]["ate_rmse_cm"] < 0.6 for a in ("0", "1")), metrics["agents"]
