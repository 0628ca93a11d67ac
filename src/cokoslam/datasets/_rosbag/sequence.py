"""One agent of a bag as an RGB-D sequence: associated (rgb, depth) messages, read and decoded on access."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics, RGBDFrame

from ..base import LoadOptions
from .bag import Bag
from .decode import decode_depth, decode_rgb


class BagRGBDSequence:
    """One agent of a bag: associated (rgb, depth) messages, read and decoded on access.

    Same attributes as `FileRGBDSequence`: name, intrinsics (after resize), native_intrinsics,
    gt_poses [F, 4, 4] relative to frame 0 (or None), world_from_first, timestamps [F] (rgb stamps, s).
    """

    def __init__(self, name: str, bag: Bag, topics: tuple[str, str], msgtypes: tuple[str, str],
                 keys: np.ndarray, intrinsics: Intrinsics, depth_scale: float, *,
                 world_poses: np.ndarray | None, options: LoadOptions) -> None:
        # keys [N, 4] int64: rgb receive ns, rgb stamp ns, depth receive ns, depth stamp ns
        keep = np.arange(0, len(keys), options.stride)[: options.frame_limit]
        self.name = name
        self.bag = bag
        self.topics, self.msgtypes = topics, msgtypes
        self.source_indices = keep
        self._keys = keys[keep]
        self.depth_scale = float(depth_scale)
        self.native_intrinsics = intrinsics
        width, height = options.target_size(intrinsics.width, intrinsics.height)
        self.intrinsics = intrinsics if (width, height) == (intrinsics.width, intrinsics.height) else intrinsics.scaled(width, height)
        self.timestamps = self._keys[:, 1] * 1e-9
        self.timestamps.setflags(write=False)
        self.world_from_first: np.ndarray | None = None
        self.gt_poses: np.ndarray | None = None
        if world_poses is not None:
            kept = np.asarray(world_poses, dtype=np.float64)[keep]
            self.world_from_first = kept[0].copy()
            relative = invert(kept[0]) @ kept
            relative[0] = np.eye(4)
            relative.setflags(write=False)
            self.world_from_first.setflags(write=False)
            self.gt_poses = relative

    def __len__(self) -> int:
        return len(self._keys)

    def __iter__(self) -> Iterator[RGBDFrame]:
        return (self[i] for i in range(len(self)))

    def __getitem__(self, index: int) -> RGBDFrame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        index %= len(self)
        rgb, depth = self.read_native(index)
        if (self.intrinsics.width, self.intrinsics.height) != (rgb.shape[1], rgb.shape[0]):
            size = (self.intrinsics.width, self.intrinsics.height)
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)  # as FileRGBDSequence
        return RGBDFrame(index=index, rgb=rgb, depth=depth, intrinsics=self.intrinsics,
                         gt_pose=None if self.gt_poses is None else self.gt_poses[index].copy(),
                         timestamp=float(self.timestamps[index]))

    def read_native(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """rgb [H, W, 3] uint8 and depth [H, W] float32 metres as stored, sizes checked."""
        rgb_ns, rgb_stamp, depth_ns, depth_stamp = (int(v) for v in self._keys[index])
        (rgb_topic, depth_topic), (rgb_type, depth_type) = self.topics, self.msgtypes
        path = self.bag.path
        rgb = decode_rgb(self.bag.deserialize(self.bag.read(rgb_topic, rgb_ns, rgb_stamp), rgb_type, rgb_topic), rgb_type, rgb_topic, path)
        depth_msg = self.bag.deserialize(self.bag.read(depth_topic, depth_ns, depth_stamp), depth_type, depth_topic)
        depth = decode_depth(depth_msg, depth_type, depth_topic, path, self.depth_scale)
        native = self.native_intrinsics
        where = f"{path}: frame {index} (t={rgb_stamp * 1e-9:.6f} s)"
        if rgb.shape[:2] != depth.shape:
            raise DatasetError(f"{where}: depth on {depth_topic} is {depth.shape[1]}x{depth.shape[0]} but rgb on "
                               f"{rgb_topic} is {rgb.shape[1]}x{rgb.shape[0]}")
        if (rgb.shape[1], rgb.shape[0]) != (native.width, native.height):
            raise DatasetError(f"{where}: {rgb_topic} image is {rgb.shape[1]}x{rgb.shape[0]} but the intrinsics are for "
                               f"{native.width}x{native.height}")
        return rgb, depth
