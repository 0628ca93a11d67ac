"""Finding ROS bags at a path, and one bag opened lazily with the `rosbags` reader."""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from pathlib import Path

from cokoslam.errors import DatasetError

from .._io import require_dir

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def is_bag(path: Path) -> bool:
    """A ROS 1 .bag, a lone .mcap/.db3, or a ROS 2 bag folder (metadata.yaml)."""
    if path.is_file():
        return path.suffix in BAG_SUFFIXES
    return path.is_dir() and (path / "metadata.yaml").is_file()


def bags_in(folder: Path) -> list[Path]:
    """The bags directly inside `folder`, in name order (empty when it holds none)."""
    if not folder.is_dir() or (folder / "metadata.yaml").is_file():
        return []
    return sorted(p for p in folder.iterdir() if not p.name.startswith(".") and is_bag(p))


def bag_paths(path: Path, bags: Sequence[str] | None) -> list[Path]:
    """The bags to load: `path` itself, the bags inside it, or the named `bags` inside it (checked)."""
    if bags is not None:
        if isinstance(bags, str) or not bags:
            raise ValueError(f"bags must be a non-empty list of bag names, got {bags!r}")
        require_dir(path, "folder of bags")
        paths = [path / b for b in bags]
        for p in paths:
            if not p.exists():
                raise DatasetError(f"{p}: bag not found")
            if not is_bag(p):
                raise DatasetError(f"{p}: not a bag (.bag, .mcap, .db3, or a folder with metadata.yaml)")
        return paths
    if not path.exists():
        raise DatasetError(f"{path}: bag not found")
    if is_bag(path):
        return [path]
    found = bags_in(path)
    if not found:
        raise DatasetError(f"{path}: not a bag and no bags inside (.bag, .mcap, .db3, or a folder with metadata.yaml)")
    return found


def one_line(exc: BaseException) -> str:
    """An exception as one short line (rosbags' messages may span several)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]


class Bag:
    """One bag file or folder. The `rosbags` reader opens on first use and stays open; it is not
    pickled (a copy in another process opens its own)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._reader = None

    def __getstate__(self) -> dict:
        return {"path": self.path, "_reader": None}

    def reader(self):
        if self._reader is None:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore

            try:
                reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
                reader.open()
            except Exception as exc:  # rosbags raises many types for a damaged file; all mean the same here
                raise DatasetError(f"{self.path}: cannot read bag (truncated or corrupt?): {one_line(exc)}") from None
            self._reader = reader
        return self._reader

    @property
    def ros2(self) -> bool:
        return bool(self.reader().is2)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def connections(self, topic: str) -> list:
        return [c for c in self.reader().connections if c.topic == topic]

    def iterate(self, topics: Sequence[str]) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, receive time ns, raw bytes) of every message on `topics`, in time order."""
        conns = [c for c in self.reader().connections if c.topic in set(topics)]
        if not conns:
            return
        try:
            for conn, ns, raw in self.reader().messages(connections=conns):
                yield conn.topic, conn.msgtype, ns, raw
        except DatasetError:
            raise
        except Exception as exc:
            raise DatasetError(f"{self.path}: cannot read bag (truncated or corrupt?): {one_line(exc)}") from None

    def read(self, topic: str, ns: int, stamp_ns: int) -> bytes:
        """The raw message of `topic` received at `ns` (the one with header stamp `stamp_ns` when
        several share that receive time)."""
        conns = self.connections(topic)
        found = None
        try:
            for _, _, raw in self.reader().messages(connections=conns, start=ns, stop=ns + 1):
                if found is None or header_stamp_ns(raw, self.ros2) == stamp_ns:
                    found = raw
        except Exception as exc:
            raise DatasetError(f"{self.path}: cannot read {topic} at t={ns * 1e-9:.6f} s: {one_line(exc)}") from None
        if found is None:
            raise DatasetError(f"{self.path}: no message on {topic} at t={ns * 1e-9:.6f} s (bag changed since loading?)")
        return found

    def deserialize(self, raw: bytes, msgtype: str, topic: str):
        try:
            return self.reader().deserialize(raw, msgtype)
        except Exception as exc:
            raise DatasetError(f"{self.path}: cannot decode a {msgtype} on {topic}: {one_line(exc)}") from None


def header_stamp_ns(raw: bytes, ros2: bool) -> int:
    """The header stamp of a serialised message that starts with std_msgs/Header, in ns. ROS 1: uint32
    seq, uint32 sec, uint32 nsec (little-endian); ROS 2 CDR: a 4-byte encapsulation header (its second
    byte 1 = little-endian), int32 sec, uint32 nanosec."""
    if ros2:
        sec, nsec = struct.unpack_from("<iI" if raw[1] == 1 else ">iI", raw, 4)
    else:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return sec * 1_000_000_000 + nsec
