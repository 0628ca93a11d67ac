"""Choosing each agent's colour, depth and CameraInfo topics of a bag (given, or found by message
type and encoding: see the package docstring)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from cokoslam.errors import DatasetError

from .decode import COLOR_ENCODINGS, COMPRESSED, IMAGE
from .inventory import Inventory

TopicOption = str | Sequence[str] | None


def namespace(topic: str) -> str:
    """The first name component: /robot1 of /robot1/camera/image_raw ("/" for a one-component name)."""
    parts = topic.strip("/").split("/")
    return "/" + parts[0] if len(parts) > 1 else "/"


def _prefer(topics: list[str], inv: Inventory, role: str) -> list[str]:
    """Drop compressed twins of raw topics, mono8 beside colour, and non-aligned depth beside aligned."""
    kept = [t for t in topics if not any(t == o + "/compressed" or t == o + "/compressedDepth" for o in topics)]
    by_ns: dict[str, list[str]] = {}
    for t in kept:
        by_ns.setdefault(namespace(t), []).append(t)
    out = []
    for group in by_ns.values():
        if role == "rgb":
            colour = [t for t in group if inv.streams[t].encoding != "mono8"]
            group = colour or group
        else:
            aligned = [t for t in group if "aligned" in t]
            group = aligned if len(aligned) == 1 else group
        out += group
    return sorted(out)


def per_agent(value: TopicOption, n: int, what: str, bag: Path) -> list[str | None]:
    """A topic option as one entry per agent (one name for all, or a list of exactly n)."""
    if value is None or isinstance(value, str):
        return [value] * n
    names = list(value)
    if len(names) != n:
        raise DatasetError(f"{bag}: {what} lists {len(names)} names for {n} agents")
    return names


def require_topic(inv: Inventory, topic: str, roles: tuple[str, ...], what: str) -> str:
    """`topic`, checked to be in the bag with one of `roles` (else a DatasetError naming the candidates)."""
    stream = inv.streams.get(topic)
    if stream is None:
        have = [t for r in roles for t in inv.of_role(r)] or sorted(inv.streams)
        raise DatasetError(f"{inv.bag.path}: {what} {topic} not in the bag (candidates: {', '.join(have) or 'none'})")
    if stream.role not in roles:
        if stream.role == "unsupported":
            raise DatasetError(f"{inv.bag.path}: {topic}: unsupported encoding {stream.encoding!r} for {what} "
                               f"(colour: {', '.join(COLOR_ENCODINGS)}, JPEG/PNG; depth: 16UC1, 32FC1, compressedDepth)")
        raise DatasetError(f"{inv.bag.path}: {what} {topic} is a {stream.msgtype} ({stream.role}), not {' or '.join(roles)}")
    return topic


def _missing(inv: Inventory, role: str, where: str) -> DatasetError:
    images = [t for t in inv.streams if inv.streams[t].msgtype in (IMAGE, COMPRESSED)]
    unsupported = [f"{t} ({inv.streams[t].encoding})" for t in inv.of_role("unsupported")]
    word = "colour" if role == "rgb" else "depth"
    extra = f"; unsupported encodings: {', '.join(unsupported)}" if unsupported else ""
    return DatasetError(f"{inv.bag.path}: no {word} image topic{where} (image topics: {', '.join(sorted(images)) or 'none'}"
                        f"{extra}); name one with {role}_topic")


def choose_streams(inv: Inventory, rgb_topic: TopicOption, depth_topic: TopicOption) -> list[tuple[str, str]]:
    """(rgb topic, depth topic) per agent of this bag."""
    bag = inv.bag.path
    if rgb_topic is not None:
        rgbs = [require_topic(inv, t, ("rgb",), "rgb_topic") for t in ([rgb_topic] if isinstance(rgb_topic, str) else rgb_topic)]
        depths = per_agent(depth_topic, len(rgbs), "depth_topic", bag)
        pairs = []
        for rgb, depth in zip(rgbs, depths):
            if depth is None:
                found = _prefer([t for t in inv.of_role("depth") if namespace(t) == namespace(rgb)], inv, "depth")
                if len(found) != 1:
                    if not found:
                        raise _missing(inv, "depth", f" in {namespace(rgb)}")
                    raise DatasetError(f"{bag}: ambiguous depth topics in {namespace(rgb)}: {', '.join(found)}; name one with depth_topic")
                depth = found[0]
            pairs.append((rgb, require_topic(inv, depth, ("depth",), "depth_topic")))
        return pairs
    if depth_topic is not None:
        raise DatasetError(f"{bag}: depth_topic given without rgb_topic; name both")
    rgbs, depths = _prefer(inv.of_role("rgb"), inv, "rgb"), _prefer(inv.of_role("depth"), inv, "depth")
    if not rgbs:
        raise _missing(inv, "rgb", "")
    if not depths:
        raise _missing(inv, "depth", "")
    if len(rgbs) == 1 and len(depths) == 1:
        return [(rgbs[0], depths[0])]
    pairs = []
    for ns in sorted({namespace(t) for t in rgbs + depths}):
        r = [t for t in rgbs if namespace(t) == ns]
        d = [t for t in depths if namespace(t) == ns]
        for found, role in ((r, "rgb"), (d, "depth")):
            if len(found) > 1:
                word = "colour" if role == "rgb" else "depth"
                raise DatasetError(f"{bag}: ambiguous {word} topics in {ns}: {', '.join(found)}; name one with {role}_topic")
            if not found:
                raise _missing(inv, role, f" in {ns}")
        pairs.append((r[0], d[0]))
    return pairs


def choose_camera_info(inv: Inventory, rgb: str) -> str | None:
    """The CameraInfo topic whose folder is the deepest prefix of the colour topic, or None."""
    best, depth = None, -1
    rgb_parts = rgb.strip("/").split("/")
    for topic in inv.of_role("camera_info"):
        folder = topic.strip("/").split("/")[:-1]
        if rgb_parts[: len(folder)] == folder and len(folder) > depth:
            best, depth = topic, len(folder)
    return best
