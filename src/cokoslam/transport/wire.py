"""Wire format: a small versioned JSON header plus a safetensors payload. No pickle, no eval.

    b"COKO" | u8 frame version | u32 LE header length | header JSON (utf-8) | safetensors payload

The header carries schema version, kind, run id, agent id, submap id, a content hash
(sha256 over the canonical meta JSON and the payload) and kind-specific `meta`. `decode` treats its
input as hostile: sizes are checked against `WireLimits` before anything is allocated, the
safetensors header is parsed and checked by hand before the library reads the tensors, and every
tensor's dtype, shape, count and finiteness is validated before a message object is built.
Every rejection raises `WireError` with a short machine-readable `reason`.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass

import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from cokoslam.errors import TransportError
from cokoslam.transport.messages import (
    GAUSSIAN_FIELDS,
    SCHEMA_VERSION,
    AckMessage,
    DoneMessage,
    HeartbeatMessage,
    Message,
    PoseCorrectionMessage,
    SubmapMessage,
)
from cokoslam.types import Intrinsics

MAGIC = b"COKO"
FRAME_VERSION = 1
_PREFIX = struct.Struct("<4sBI")  # magic, frame version, header length
_ST_DTYPES = {"F16": np.float16, "F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32, "U8": np.uint8}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class WireError(TransportError):
    """A message was rejected; `reason` is a short code (for counting rejections by reason)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class WireLimits:
    """Caps checked before allocation. Defaults fit the largest reference scenes with headroom."""

    max_message_bytes: int = 256 * 1024 * 1024
    max_header_bytes: int = 64 * 1024
    max_gaussians: int = 4_000_000
    max_keyframes: int = 4096
    max_feature_dim: int = 4096
    max_image_pixels: int = 4096 * 4096
    max_points: int = 4_000_000
    max_submaps: int = 1_000_000
    max_id: int = 2**31 - 1


# ----------------------------------------------------------------------------------------------
# encoding
# ----------------------------------------------------------------------------------------------
def _float(a: np.ndarray, precision: str) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float16 if precision == "fp16" else np.float32)


def _payload_and_meta(msg: Message, precision: str) -> tuple[dict[str, np.ndarray], dict]:
    if isinstance(msg, SubmapMessage):
        tensors = {f"gaussians.{k}": _float(msg.gaussians[k], precision) for k in GAUSSIAN_FIELDS}
        tensors["keyframe_ids"] = np.ascontiguousarray(msg.keyframe_ids, dtype=np.int64)
        tensors["keyframe_poses"] = np.ascontiguousarray(msg.keyframe_poses, dtype=np.float64)
        tensors["keyframe_features"] = _float(msg.keyframe_features, precision)
        if msg.depth_png is not None:
            tensors["depth_png"] = np.frombuffer(msg.depth_png, dtype=np.uint8).copy()
        if msg.point_cloud is not None:
            tensors["point_cloud"] = _float(msg.point_cloud, precision)
        meta = {"mode": msg.mode, "intrinsics": msg.intrinsics.to_dict(), "depth_scale": float(msg.depth_scale), "precision": precision}
        return tensors, meta
    if isinstance(msg, PoseCorrectionMessage):
        tensors = {
            "submap_ids": np.ascontiguousarray(msg.submap_ids, dtype=np.int64),
            "poses": np.ascontiguousarray(msg.poses, dtype=np.float64),
        }
        return tensors, {"merged": bool(msg.merged)}
    if isinstance(msg, DoneMessage):
        return {}, {"n_submaps": int(msg.n_submaps), "frames": int(msg.frames)}
    if isinstance(msg, AckMessage):
        return {}, {"acked_hash": msg.content_hash}
    if isinstance(msg, HeartbeatMessage):
        return {}, {"sequence": int(msg.sequence), "status": str(msg.status)}
    raise TypeError(f"not a message: {type(msg).__name__}")


def content_hash(meta: dict, payload: bytes) -> str:
    h = hashlib.sha256(json.dumps(meta, sort_keys=True, separators=(",", ":")).encode())
    h.update(payload)
    return "sha256:" + h.hexdigest()


def encode(msg: Message, precision: str = "fp32") -> bytes:
    """Serialise a message. `precision` ("fp32" | "fp16") applies to Gaussians, features and clouds."""
    if precision not in ("fp32", "fp16"):
        raise ValueError(f"precision must be fp32 or fp16, got {precision!r}")
    tensors, meta = _payload_and_meta(msg, precision)
    payload = st_save(tensors) if tensors else b""
    header = {
        "schema": SCHEMA_VERSION,
        "kind": msg.kind,
        "run_id": msg.run_id,
        "agent_id": int(msg.agent_id),
        "submap_id": int(getattr(msg, "submap_id", -1)),
        "content_hash": content_hash(meta, payload),
        "payload_bytes": len(payload),
        "meta": meta,
    }
    hjson = json.dumps(header, separators=(",", ":")).encode()
    return _PREFIX.pack(MAGIC, FRAME_VERSION, len(hjson)) + hjson + payload


def split_sizes(data: bytes) -> tuple[int, int]:
    """(framing bytes, payload bytes) of an encoded message: framing = prefix + JSON header."""
    _, _, hlen = _PREFIX.unpack_from(data, 0)
    framing = _PREFIX.size + hlen
    return framing, len(data) - framing


# ----------------------------------------------------------------------------------------------
# decoding (hostile input)
# ----------------------------------------------------------------------------------------------
def _require(cond: bool, reason: str, detail: str) -> None:
    if not cond:
        raise WireError(reason, detail)


def _int_field(obj: dict, key: str, lo: int, hi: int, where: str = "header") -> int:
    v = obj.get(key)
    _require(isinstance(v, int) and not isinstance(v, bool), "bad_header", f"{where}.{key} must be an integer, got {v!r}"[:200])
    _require(lo <= v <= hi, "bad_header", f"{where}.{key}={v} outside [{lo}, {hi}]")
    return v


def _str_field(obj: dict, key: str, max_len: int = 128, where: str = "header") -> str:
    v = obj.get(key)
    _require(isinstance(v, str) and 0 < len(v) <= max_len, "bad_header", f"{where}.{key} must be a non-empty string <= {max_len} chars")
    return v


def _num_field(obj: dict, key: str, where: str) -> float:
    v = obj.get(key)
    _require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), "bad_header", f"{where}.{key} must be a finite number")
    return float(v)


def parse_header(data: bytes, limits: WireLimits = WireLimits()) -> tuple[dict, memoryview]:
    """Validate the frame and JSON header; return (header, payload view). No tensor is touched."""
    _require(isinstance(data, (bytes, bytearray, memoryview)), "bad_frame", "message is not bytes")
    _require(len(data) <= limits.max_message_bytes, "too_large", f"message of {len(data)} bytes exceeds {limits.max_message_bytes}")
    _require(len(data) >= _PREFIX.size, "truncated", f"message of {len(data)} bytes is shorter than the frame prefix")
    magic, version, hlen = _PREFIX.unpack_from(data, 0)
    _require(magic == MAGIC, "bad_frame", "wrong magic bytes")
    _require(version == FRAME_VERSION, "bad_version", f"frame version {version}, expected {FRAME_VERSION}")
    _require(hlen <= limits.max_header_bytes, "too_large", f"header of {hlen} bytes exceeds {limits.max_header_bytes}")
    _require(_PREFIX.size + hlen <= len(data), "truncated", "header extends past the end of the message")
    try:
        header = json.loads(bytes(data[_PREFIX.size : _PREFIX.size + hlen]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError("bad_header", f"header is not UTF-8 JSON ({exc.__class__.__name__})") from None
    _require(isinstance(header, dict), "bad_header", "header is not a JSON object")
    schema = header.get("schema")
    _require(schema == SCHEMA_VERSION, "bad_version", f"schema version {schema!r}, expected {SCHEMA_VERSION}")
    kind = header.get("kind")
    _require(kind in ("submap", "done", "ack", "poses", "heartbeat"), "bad_header", f"unknown kind {kind!r}"[:100])
    _str_field(header, "run_id")
    _int_field(header, "agent_id", 0, limits.max_id)
    _int_field(header, "submap_id", -1, limits.max_id)
    _str_field(header, "content_hash", 80)
    _require(isinstance(header.get("meta"), dict), "bad_header", "header.meta must be an object")
    payload = memoryview(data)[_PREFIX.size + hlen :]
    _require(header.get("payload_bytes") == len(payload), "truncated", f"payload is {len(payload)} bytes, header says {header.get('payload_bytes')!r}"[:120])
    _require(content_hash(header["meta"], bytes(payload)) == header["content_hash"], "bad_hash", "content hash does not match the payload")
    return header, payload


def _check_safetensors(payload: memoryview, limits: WireLimits) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Parse the safetensors header by hand: dtypes, shapes, offsets, before the library allocates."""
    if len(payload) == 0:
        return {}
    _require(len(payload) >= 8, "truncated", "payload shorter than the safetensors header length")
    (n,) = struct.unpack_from("<Q", payload, 0)
    _require(n <= limits.max_header_bytes and 8 + n <= len(payload), "bad_payload", f"safetensors header length {n} is invalid")
    try:
        st_header = json.loads(bytes(payload[8 : 8 + n]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise WireError("bad_payload", "safetensors header is not JSON") from None
    _require(isinstance(st_header, dict), "bad_payload", "safetensors header is not an object")
    data_len = len(payload) - 8 - n
    spans, out = [], {}
    for name, entry in st_header.items():
        if name == "__metadata__":
            continue
        _require(isinstance(entry, dict), "bad_payload", f"tensor {name!r} entry is not an object"[:100])
        dtype, shape, offs = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
        _require(dtype in _ST_DTYPES, "bad_dtype", f"tensor {name!r} has unsupported dtype {dtype!r}"[:120])
        _require(
            isinstance(shape, list) and len(shape) <= 4 and all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= 2**40 for s in shape),
            "bad_shape",
            f"tensor {name!r} has an invalid shape"[:100],
        )
        _require(
            isinstance(offs, list) and len(offs) == 2 and all(isinstance(o, int) and not isinstance(o, bool) for o in offs),
            "bad_payload",
            f"tensor {name!r} has invalid offsets"[:100],
        )
        count = math.prod(shape)
        nbytes = count * np.dtype(_ST_DTYPES[dtype]).itemsize
        _require(0 <= offs[0] <= offs[1] <= data_len and offs[1] - offs[0] == nbytes, "bad_payload", f"tensor {name!r} offsets do not match its shape"[:100])
        spans.append((offs[0], offs[1]))
        out[name] = (dtype, tuple(shape))
    spans.sort()
    for (a0, a1), (b0, _) in zip(spans, spans[1:]):
        _require(a1 <= b0, "bad_payload", "tensor data overlap")
    return out


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise WireError("non_finite", f"tensor {name!r} holds NaN or Inf")
    return a


def _png_size(png: bytes) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR chunk, without decoding the image."""
    _require(len(png) >= 33 and png[:8] == _PNG_SIGNATURE and png[12:16] == b"IHDR", "bad_image", "depth_png is not a PNG")
    w, h, depth, ctype = struct.unpack(">IIBB", png[16:26])
    return w, h, depth, ctype


def _expect(specs: dict, name: str, dtypes: tuple[str, ...], ndim: int) -> tuple[int, ...]:
    _require(name in specs, "missing_tensor", f"required tensor {name!r} missing")
    dtype, shape = specs[name]
    _require(dtype in dtypes, "bad_dtype", f"tensor {name!r} has dtype {dtype}, expected one of {dtypes}")
    _require(len(shape) == ndim, "bad_shape", f"tensor {name!r} has shape {list(shape)}")
    return shape


def decode(data: bytes, limits: WireLimits = WireLimits()) -> Message:
    """Validate and decode a message; raises WireError (with `.reason`) on anything malformed."""
    header, payload = parse_header(data, limits)
    specs = _check_safetensors(payload, limits)
    kind, meta = header["kind"], header["meta"]
    if kind == "submap":
        return _decode_submap(header, meta, specs, payload, limits)
    _require(kind == "poses" or not specs, "bad_payload", f"a {kind} message carries no tensors")
    if kind == "done":
        return DoneMessage(header["run_id"], header["agent_id"], _int_field(meta, "n_submaps", 0, limits.max_submaps, "meta"), _int_field(meta, "frames", 0, 10**9, "meta"))
    if kind == "ack":
        return AckMessage(header["run_id"], header["agent_id"], header["submap_id"], _str_field(meta, "acked_hash", 80, "meta"))
    if kind == "heartbeat":
        return HeartbeatMessage(header["run_id"], header["agent_id"], _int_field(meta, "sequence", 0, 2**62, "meta"), _str_field(meta, "status", 32, "meta"))
    # poses
    (s,) = _expect(specs, "submap_ids", ("I64",), 1)
    shape = _expect(specs, "poses", ("F64",), 3)
    _require(s <= limits.max_submaps and shape == (s, 4, 4), "bad_shape", f"poses shape {list(shape)} does not match {s} submap ids")
    merged = meta.get("merged")
    _require(isinstance(merged, bool), "bad_header", "meta.merged must be a boolean")
    tensors = st_load(bytes(payload))
    return PoseCorrectionMessage(header["run_id"], header["agent_id"], tensors["submap_ids"], _finite("poses", tensors["poses"]), merged)


def _decode_submap(header: dict, meta: dict, specs: dict, payload: memoryview, limits: WireLimits) -> SubmapMessage:
    mode = meta.get("mode")
    _require(mode in ("rd", "cd", "pcd"), "bad_header", f"meta.mode {mode!r} is not rd, cd or pcd"[:80])
    intr = meta.get("intrinsics")
    _require(isinstance(intr, dict), "bad_header", "meta.intrinsics must be an object")
    width = _int_field(intr, "width", 1, 1 << 16, "meta.intrinsics")
    height = _int_field(intr, "height", 1, 1 << 16, "meta.intrinsics")
    _require(width * height <= limits.max_image_pixels, "too_large", f"image size {width}x{height} exceeds the cap")
    fx, fy, cx, cy = (_num_field(intr, k, "meta.intrinsics") for k in ("fx", "fy", "cx", "cy"))
    _require(fx > 0 and fy > 0, "bad_header", "focal lengths must be positive")
    depth_scale = _num_field(meta, "depth_scale", "meta")
    _require(depth_scale > 0, "bad_header", "meta.depth_scale must be positive")

    floats = ("F32", "F16")
    widths = {"means": 3, "quats": 4, "log_scales": 3, "f_dc": 3}
    n = _expect(specs, "gaussians.opacity_logits", floats, 1)[0]
    _require(n <= limits.max_gaussians, "too_large", f"{n} Gaussians exceed the cap of {limits.max_gaussians}")
    for name, w in widths.items():
        shape = _expect(specs, f"gaussians.{name}", floats, 2)
        _require(shape == (n, w), "bad_shape", f"gaussians.{name} has shape {list(shape)}, expected [{n}, {w}]")
    (k,) = _expect(specs, "keyframe_ids", ("I64",), 1)
    _require(1 <= k <= limits.max_keyframes, "bad_shape", f"{k} keyframes outside [1, {limits.max_keyframes}]")
    _require(_expect(specs, "keyframe_poses", ("F64",), 3) == (k, 4, 4), "bad_shape", "keyframe_poses must be [K, 4, 4]")
    fk, fd = _expect(specs, "keyframe_features", floats, 2)
    _require(fk == k and 1 <= fd <= limits.max_feature_dim, "bad_shape", f"keyframe_features [{fk}, {fd}] must be [K={k}, D]")
    _require(("depth_png" in specs) == (mode == "cd"), "bad_payload", "depth_png must be present exactly in cd mode")
    _require(("point_cloud" in specs) == (mode == "pcd"), "bad_payload", "point_cloud must be present exactly in pcd mode")
    if mode == "cd":
        _expect(specs, "depth_png", ("U8",), 1)
    if mode == "pcd":
        m, c = _expect(specs, "point_cloud", floats, 2)
        _require(c == 6 and m <= limits.max_points, "bad_shape", f"point_cloud [{m}, {c}] must be [M <= {limits.max_points}, 6]")
    known = {f"gaussians.{f}" for f in GAUSSIAN_FIELDS} | {"keyframe_ids", "keyframe_poses", "keyframe_features", "depth_png", "point_cloud"}
    extra = set(specs) - known
    _require(not extra, "bad_payload", f"unexpected tensors {sorted(extra)[:3]}")

    tensors = st_load(bytes(payload))
    gaussians = {f: _finite(f, tensors[f"gaussians.{f}"].astype(np.float32)) for f in GAUSSIAN_FIELDS}
    poses = _finite("keyframe_poses", tensors["keyframe_poses"])
    rot = poses[:, :3, :3]
    ortho = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max() if k else 0.0
    _require(ortho < 1e-3 and np.allclose(poses[:, 3], [0, 0, 0, 1]), "bad_pose", "keyframe_poses are not rigid transforms")
    ids = tensors["keyframe_ids"]
    _require(bool((ids >= 0).all()), "bad_payload", "keyframe ids must be non-negative")
    depth_png = None
    if mode == "cd":
        depth_png = tensors["depth_png"].tobytes()
        w, h, bit_depth, ctype = _png_size(depth_png)
        _require((w, h) == (width, height) and bit_depth == 16 and ctype == 0, "bad_image", f"depth_png is {w}x{h} {bit_depth}-bit type {ctype}, expected {width}x{height} 16-bit grey")
    cloud = _finite("point_cloud", tensors["point_cloud"].astype(np.float32)) if mode == "pcd" else None
    return SubmapMessage(
        run_id=header["run_id"],
        agent_id=header["agent_id"],
        submap_id=_int_field(header, "submap_id", 0, limits.max_id),
        mode=mode,
        intrinsics=Intrinsics(fx, fy, cx, cy, width, height),
        gaussians=gaussians,
        keyframe_ids=ids,
        keyframe_poses=poses,
        keyframe_features=_finite("keyframe_features", tensors["keyframe_features"].astype(np.float32)),
        depth_png=depth_png,
        depth_scale=depth_scale,
        point_cloud=cloud,
    )
