#!/usr/bin/env python3
"""Write stretches of an ICL-NUIM folder as ROS bags, one bag per agent, into one folder.

Each bag holds sensor_msgs/Image colour (rgb8) and depth (16UC1, millimetres) at
/camera/color/image_raw and /camera/depth/image_raw, a sensor_msgs/CameraInfo per frame at
/camera/color/camera_info, and the ground truth (the folder's trajectory, camera-to-world) as
geometry_msgs/PoseStamped at /camera/gt_pose. Stamps are 30 Hz on one clock (frame i at
T0 + i / 30 s, depth 4 ms after colour), so bags of overlapping stretches share stamps. A folder of
bags is a multi-agent dataset (`dataset.kind=rosbag`; bags in name order are agents 0, 1, ...):

    .venv/bin/python scripts/icl-to-bags.py ../shared/data/icl_livingroom1_micro /tmp/icl_bags \
        --agent 0:129:ros1 --agent 80:210:mcap
    coko run icl --dataset /tmp/icl_bags --set dataset.kind=rosbag --set dataset.rosbag.gt_topic=gt_pose

--agent FIRST:LAST:FORMAT (inclusive frame range; FORMAT ros1 = a ROS 1 .bag, mcap or sqlite3 = a
ROS 2 bag folder); the default is the two agents above. --size WxH downscales the frames as the
folder loader's resize does (colour INTER_AREA, depth INTER_NEAREST_EXACT); default: as stored.
The bag writer here is deliberately small; tests/datasets/test_rosbag.py has the full one
(compressed images, Odometry, TF, other encodings).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cokoslam.datasets import load_dataset
from cokoslam.errors import CokoError

T0_NS = 1_700_000_000 * 10**9
PERIOD_NS = 33_333_333  # 30 Hz
DEPTH_OFFSET_NS = 4_000_000
LATENCY_NS = 7_000_000  # receive (bag) time after the header stamp
FORMATS = ("ros1", "mcap", "sqlite3")


class Writer:
    """One bag written with rosbags: Image, CameraInfo and PoseStamped messages."""

    def __init__(self, path: Path, fmt: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = fmt == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer as Ros1Writer

            self.writer = Ros1Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Ros2Writer

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.writer = Ros2Writer(path, version=9, storage_plugin=plugin)
        self.writer.open()
        self.connections: dict[str, object] = {}

    def make(self, typename: str, **values):
        """A message; keys match field names case-insensitively (ROS 1's K vs ROS 2's k)."""
        fields = {name.lower(): name for name, _ in self.ts.fielddefs[typename][1]}
        if "seq" in fields:
            values.setdefault("seq", 0)
        return self.ts.types[typename](**{fields[k.lower()]: v for k, v in values.items()})

    def header(self, stamp_ns: int, frame_id: str):
        time = self.make("builtin_interfaces/msg/Time", sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        return self.make("std_msgs/msg/Header", stamp=time, frame_id=frame_id)

    def write(self, topic: str, typename: str, stamp_ns: int, msg) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, typename, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, typename) if self.ros1 else self.ts.serialize_cdr(msg, typename)
        self.writer.write(self.connections[topic], stamp_ns + LATENCY_NS, data)

    def image(self, topic: str, stamp_ns: int, array: np.ndarray, encoding: str) -> None:
        height, width = array.shape[:2]
        data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        msg = self.make("sensor_msgs/msg/Image", header=self.header(stamp_ns, "camera_optical"), height=height,
                        width=width, encoding=encoding, is_bigendian=0, step=data.size // height, data=data)
        self.write(topic, "sensor_msgs/msg/Image", stamp_ns, msg)

    def camera_info(self, topic: str, stamp_ns: int, fx: float, fy: float, cx: float, cy: float,
                    width: int, height: int) -> None:
        roi = self.make("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = self.make("sensor_msgs/msg/CameraInfo", header=self.header(stamp_ns, "camera_optical"), height=height,
                        width=width, distortion_model="plumb_bob", d=np.zeros(5),
                        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0]), r=np.eye(3).reshape(-1),
                        p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0, roi=roi)
        self.write(topic, "sensor_msgs/msg/CameraInfo", stamp_ns, msg)

    def pose(self, topic: str, stamp_ns: int, T: np.ndarray) -> None:
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        pose = self.make("geometry_msgs/msg/Pose",
                         position=self.make("geometry_msgs/msg/Point", x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                         orientation=self.make("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))
        msg = self.make("geometry_msgs/msg/PoseStamped", header=self.header(stamp_ns, "world"), pose=pose)
        self.write(topic, "geometry_msgs/msg/PoseStamped", stamp_ns, msg)

    def close(self) -> None:
        self.writer.close()


def parse_agent(text: str) -> tuple[int, int, str]:
    try:
        first, last, fmt = text.split(":")
        first_i, last_i = int(first), int(last)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FIRST:LAST:FORMAT, got {text!r}") from None
    if fmt not in FORMATS or not 0 <= first_i <= last_i:
        raise argparse.ArgumentTypeError(f"expected 0 <= FIRST <= LAST and FORMAT in {FORMATS}, got {text!r}")
    return first_i, last_i, fmt


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}") from None
    return w, h


def bag_name(agent: int, first: int, last: int, fmt: str) -> str:
    return f"agent{agent}_frames{first:03d}-{last:03d}" + (".bag" if fmt == "ros1" else "")


def write_bags(icl: Path, out: Path, agents: list[tuple[int, int, str]], size: tuple[int, int] | None = None) -> list[Path]:
    """One bag per (first, last, format) in `out` (replacing bags of the same name); returns their paths."""
    full = load_dataset("icl", icl).agents[0]
    K = full.intrinsics if size is None else load_dataset("icl", icl, resize=size).agents[0].intrinsics
    world = full.world_from_first @ np.asarray(full.gt_poses)  # the trajectory file's camera-to-world poses
    for first, last, _ in agents:
        if last >= len(full):
            raise SystemExit(f"{icl}: frame {last} requested, the folder has {len(full)} frames")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for agent, (first, last, fmt) in enumerate(agents):
        path = out / bag_name(agent, first, last, fmt)
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        w = Writer(path, fmt)
        for i in range(first, last + 1):
            rgb = cv2.cvtColor(cv2.imread(str(full.rgb_path(i)), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            depth = cv2.imread(str(full.depth_path(i)), cv2.IMREAD_UNCHANGED)
            if depth.dtype != np.uint16:
                raise SystemExit(f"{full.depth_path(i)}: expected uint16 millimetres, got {depth.dtype}")
            if size is not None:
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
                depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
            t = T0_NS + i * PERIOD_NS
            w.image("/camera/color/image_raw", t, rgb, "rgb8")
            w.image("/camera/depth/image_raw", t + DEPTH_OFFSET_NS, depth, "16UC1")
            w.camera_info("/camera/color/camera_info", t, K.fx, K.fy, K.cx, K.cy, rgb.shape[1], rgb.shape[0])
            w.pose("/camera/gt_pose", t, world[i])
        w.close()
        print(f"agent {agent}: frames {first}-{last} ({last - first + 1}) -> {path} ({fmt})")
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("icl", type=Path, help="ICL-NUIM folder (rgb/, depth/, intrinsics.json, trajectory.log)")
    parser.add_argument("out", type=Path, help="folder to write the bags into")
    parser.add_argument("--agent", type=parse_agent, action="append",
                        help="FIRST:LAST:FORMAT, repeatable (default: 0:129:ros1 80:210:mcap)")
    parser.add_argument("--size", type=parse_size, default=None, help="downscale to WxH (default: as stored)")
    args = parser.parse_args(argv)
    try:
        write_bags(args.icl, args.out, args.agent or [(0, 129, "ros1"), (80, 210, "mcap")], args.size)
    except CokoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
