"""Decoding messages from hostile bytes (DESIGN §6, RELIABILITY.md "Wire decoder fuzzing").

Sizes are checked against `WireLimits` before anything is allocated, the safetensors header is
parsed and checked by hand before the library reads the tensors, and every tensor's dtype, shape,
count and finiteness is validated before a message object is built. Every rejection raises
`WireError` with a short machine-readable `reason`. A submap whose meta says
`gaussian_codec: quantized` carries its Gaussians as one U8 tensor, decoded under the same rules
by `cokoslam.transport.gaussian_codec.decode_gaussians`.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as st_load

from cokoslam.transport.frame import int_field, num_field, parse_header, parse_json, str_field
from cokoslam.transport.gaussian_codec import WIRE_TENSOR, decode_gaussians
from cokoslam.transport.limits import WireError, WireLimits, require
from cokoslam.transport.messages import (
    GAUSSIAN_FIELDS,
    AckMessage,
    DoneMessage,
    HeartbeatMessage,
    Message,
    PoseCorrectionMessage,
    SubmapMessage,
)
from cokoslam.types import Intrinsics

_ST_DTYPES = {"F16": np.float16, "F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32, "U8": np.uint8}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_MAX_COORD_M = 1e6  # |coordinate| in metres beyond which a value is corrupt, not a place
_LOG_SCALE_RANGE = (-50.0, 20.0)  # natural log of a Gaussian's scale in metres
_MAX_VERSION = 2**62


def _check_safetensors(payload: memoryview, limits: WireLimits) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Parse the safetensors header by hand: dtypes, shapes, offsets, before the library allocates.

    The rules are the library's own (header starts with '{', `__metadata__` maps strings to
    strings, tensors tile the data buffer exactly with no gap, overlap or trailing bytes), so that
    a payload passing here is one the library loads: any disagreement is caught in `_load_tensors`.
    """
    if len(payload) == 0:
        return {}
    require(len(payload) >= 8, "truncated", "payload shorter than the safetensors header length")
    (n,) = struct.unpack_from("<Q", payload, 0)
    require(n <= limits.max_header_bytes and 8 + n <= len(payload), "bad_payload", f"safetensors header length {n} is invalid")
    require(n > 0 and payload[8] == ord("{"), "bad_payload", "safetensors header does not start with '{'")
    st_header = parse_json(payload[8 : 8 + n], "bad_payload", "safetensors header")
    require(isinstance(st_header, dict), "bad_payload", "safetensors header is not an object")
    data_len = len(payload) - 8 - n
    spans, out = [], {}
    for name, entry in st_header.items():
        if name == "__metadata__":
            require(entry is None or (isinstance(entry, dict) and all(isinstance(v, str) for v in entry.values())),
                     "bad_payload", "safetensors __metadata__ must map strings to strings")
            continue
        require(isinstance(entry, dict), "bad_payload", f"tensor {name!r} entry is not an object"[:100])
        dtype, shape, offs = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
        require(dtype in _ST_DTYPES, "bad_dtype", f"tensor {name!r} has unsupported dtype {dtype!r}"[:120])
        require(
            isinstance(shape, list) and len(shape) <= 4 and all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= 2**40 for s in shape),
            "bad_shape",
            f"tensor {name!r} has an invalid shape"[:100],
        )
        require(
            isinstance(offs, list) and len(offs) == 2 and all(isinstance(o, int) and not isinstance(o, bool) for o in offs),
            "bad_payload",
            f"tensor {name!r} has invalid offsets"[:100],
        )
        count = math.prod(shape)
        nbytes = count * np.dtype(_ST_DTYPES[dtype]).itemsize
        require(0 <= offs[0] <= offs[1] <= data_len and offs[1] - offs[0] == nbytes, "bad_payload", f"tensor {name!r} offsets do not match its shape"[:100])
        spans.append((offs[0], offs[1]))
        out[name] = (dtype, tuple(shape))
    end = 0
    for start, stop in sorted(spans):
        require(start == end, "bad_payload", "tensor data overlap or leave a gap")
        end = stop
    require(end == data_len, "bad_payload", f"{data_len - end} bytes after the last tensor")
    return out


def _load_tensors(payload: memoryview) -> dict[str, np.ndarray]:
    """The library's load, after `_check_safetensors` passed. Its own errors still become WireError:
    a parser disagreement must reject the message, never crash the receiver."""
    try:
        return st_load(bytes(payload))
    except SafetensorError as exc:
        raise WireError("bad_payload", f"safetensors rejected the payload ({str(exc)[:80]})") from None


def _finite(name: str, a: np.ndarray) -> np.ndarray:
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise WireError("non_finite", f"tensor {name!r} holds NaN or Inf")
    return a


def _png_size(png: bytes) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR chunk, without decoding the image."""
    require(len(png) >= 33 and png[:8] == _PNG_SIGNATURE and png[12:16] == b"IHDR", "bad_image", "depth_png is not a PNG")
    w, h, depth, ctype = struct.unpack(">IIBB", png[16:26])
    return w, h, depth, ctype


def _check_depth_png(png: bytes, width: int, height: int) -> None:
    """The header's size and format first (checked against the intrinsics, themselves capped), and only
    then a full decode: a PNG that passed here also decodes in the server's pipeline. Decoding
    allocates width x height x 2 bytes, at most 2 x max_image_pixels."""
    w, h, bit_depth, ctype = _png_size(png)
    require((w, h) == (width, height) and bit_depth == 16 and ctype == 0, "bad_image", f"depth_png is {w}x{h} {bit_depth}-bit type {ctype}, expected {width}x{height} 16-bit grey")
    import cv2  # here, not at module level: only cd messages need it

    image = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    require(image is not None and image.dtype == np.uint16 and image.shape == (height, width), "bad_image", "depth_png does not decode to its declared 16-bit image")


def _check_gaussian_values(gaussians: dict[str, np.ndarray]) -> None:
    """Finite is not enough for the server's maths: a zero quaternion cannot be normalised and
    exp(log_scale) overflows. The bounds are far outside anything a real map holds."""
    quats = gaussians["quats"]
    require(bool((np.einsum("ij,ij->i", quats, quats) > 0).all()), "bad_value", "a Gaussian has a zero quaternion")
    log_scales = gaussians["log_scales"]
    require(bool(((log_scales >= _LOG_SCALE_RANGE[0]) & (log_scales <= _LOG_SCALE_RANGE[1])).all()), "bad_value",
             f"log_scales outside [{_LOG_SCALE_RANGE[0]}, {_LOG_SCALE_RANGE[1]}]")
    require(bool((np.abs(gaussians["means"]) <= _MAX_COORD_M).all()), "bad_value", f"Gaussian means beyond {_MAX_COORD_M:g} m")


def _expect(specs: dict, name: str, dtypes: tuple[str, ...], ndim: int) -> tuple[int, ...]:
    require(name in specs, "missing_tensor", f"required tensor {name!r} missing")
    dtype, shape = specs[name]
    require(dtype in dtypes, "bad_dtype", f"tensor {name!r} has dtype {dtype}, expected one of {dtypes}")
    require(len(shape) == ndim, "bad_shape", f"tensor {name!r} has shape {list(shape)}")
    return shape

def decode(data: bytes, limits: WireLimits = WireLimits(), secret: bytes | None = None) -> Message:
    """Validate and decode a message; raises WireError (with `.reason`) on anything malformed.
    With `secret`, an unsigned or wrongly signed message is rejected before its payload is parsed."""
    header, payload = parse_header(data, limits, secret)
    specs = _check_safetensors(payload, limits)
    kind, meta = header["kind"], header["meta"]
    if kind == "submap":
        return _decode_submap(header, meta, specs, payload, limits)
    require(kind == "poses" or not specs, "bad_payload", f"a {kind} message carries no tensors")
    if kind == "done":
        return DoneMessage(header["run_id"], header["agent_id"], int_field(meta, "n_submaps", 0, limits.max_submaps, "meta"), int_field(meta, "frames", 0, 10**9, "meta"))
    if kind == "ack":
        return AckMessage(header["run_id"], header["agent_id"], header["submap_id"], str_field(meta, "acked_hash", 80, "meta"))
    if kind == "heartbeat":
        return HeartbeatMessage(header["run_id"], header["agent_id"], int_field(meta, "sequence", 0, 2**62, "meta"), str_field(meta, "status", 32, "meta"),
                                int_field(meta, "poses_version", 0, _MAX_VERSION, "meta"))
    # poses
    (s,) = _expect(specs, "submap_ids", ("I64",), 1)
    shape = _expect(specs, "poses", ("F64",), 3)
    require(s <= limits.max_submaps and shape == (s, 4, 4), "bad_shape", f"poses shape {list(shape)} does not match {s} submap ids")
    require(set(specs) == {"submap_ids", "poses"}, "bad_payload", f"unexpected tensors {sorted(set(specs) - {'submap_ids', 'poses'})[:3]}")
    merged = meta.get("merged")
    require(isinstance(merged, bool), "bad_header", "meta.merged must be a boolean")
    version = int_field(meta, "version", 1, _MAX_VERSION, "meta")
    tensors = _load_tensors(payload)
    ids, poses = tensors["submap_ids"], _finite("poses", tensors["poses"])
    require(bool((ids >= 0).all()), "bad_payload", "submap ids must be non-negative")
    require(_rigid(poses), "bad_pose", "corrected poses are not rigid transforms")
    return PoseCorrectionMessage(header["run_id"], header["agent_id"], ids, poses, merged, version)


def _rigid(poses: np.ndarray) -> bool:
    """Every [4, 4] of poses [K, 4, 4] has an orthonormal rotation and a [0, 0, 0, 1] last row."""
    if len(poses) == 0:
        return True
    rot = poses[:, :3, :3]
    ortho = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max()
    return bool(ortho < 1e-3 and np.allclose(poses[:, 3], [0, 0, 0, 1]))


def _decode_submap(header: dict, meta: dict, specs: dict, payload: memoryview, limits: WireLimits) -> SubmapMessage:
    mode = meta.get("mode")
    require(mode in ("rd", "cd", "pcd"), "bad_header", f"meta.mode {mode!r} is not rd, cd or pcd"[:80])
    intr = meta.get("intrinsics")
    require(isinstance(intr, dict), "bad_header", "meta.intrinsics must be an object")
    width = int_field(intr, "width", 1, 1 << 16, "meta.intrinsics")
    height = int_field(intr, "height", 1, 1 << 16, "meta.intrinsics")
    require(width * height <= limits.max_image_pixels, "too_large", f"image size {width}x{height} exceeds the cap")
    fx, fy, cx, cy = (num_field(intr, k, "meta.intrinsics") for k in ("fx", "fy", "cx", "cy"))
    require(fx > 0 and fy > 0, "bad_header", "focal lengths must be positive")
    depth_scale = num_field(meta, "depth_scale", "meta")
    require(depth_scale > 0, "bad_header", "meta.depth_scale must be positive")

    floats = ("F32", "F16")
    codec = meta.get("gaussian_codec", "float")
    require(codec in ("float", "quantized"), "bad_header", f"meta.gaussian_codec {codec!r} is not float or quantized"[:100])
    gaussian_tensors = {f"gaussians.{f}" for f in GAUSSIAN_FIELDS} if codec == "float" else {WIRE_TENSOR}
    if codec == "float":
        widths = {"means": 3, "quats": 4, "log_scales": 3, "f_dc": 3}
        n = _expect(specs, "gaussians.opacity_logits", floats, 1)[0]
        require(n <= limits.max_gaussians, "too_large", f"{n} Gaussians exceed the cap of {limits.max_gaussians}")
        for name, w in widths.items():
            shape = _expect(specs, f"gaussians.{name}", floats, 2)
            require(shape == (n, w), "bad_shape", f"gaussians.{name} has shape {list(shape)}, expected [{n}, {w}]")
    else:  # one U8 tensor, checked by gaussian_codec.decode_gaussians after loading
        _expect(specs, WIRE_TENSOR, ("U8",), 1)
    (k,) = _expect(specs, "keyframe_ids", ("I64",), 1)
    require(1 <= k <= limits.max_keyframes, "bad_shape", f"{k} keyframes outside [1, {limits.max_keyframes}]")
    require(_expect(specs, "keyframe_poses", ("F64",), 3) == (k, 4, 4), "bad_shape", "keyframe_poses must be [K, 4, 4]")
    fk, fd = _expect(specs, "keyframe_features", floats, 2)
    require(fk == k and 1 <= fd <= limits.max_feature_dim, "bad_shape", f"keyframe_features [{fk}, {fd}] must be [K={k}, D]")
    require(("depth_png" in specs) == (mode == "cd"), "bad_payload", "depth_png must be present exactly in cd mode")
    require(("point_cloud" in specs) == (mode == "pcd"), "bad_payload", "point_cloud must be present exactly in pcd mode")
    if mode == "cd":
        _expect(specs, "depth_png", ("U8",), 1)
    if mode == "pcd":
        m, c = _expect(specs, "point_cloud", floats, 2)
        require(c == 6 and m <= limits.max_points, "bad_shape", f"point_cloud [{m}, {c}] must be [M <= {limits.max_points}, 6]")
    known = gaussian_tensors | {"keyframe_ids", "keyframe_poses", "keyframe_features", "depth_png", "point_cloud"}
    extra = set(specs) - known
    require(not extra, "bad_payload", f"unexpected tensors {sorted(extra)[:3]}")

    tensors = _load_tensors(payload)
    if codec == "float":
        gaussians = {f: _finite(f, tensors[f"gaussians.{f}"].astype(np.float32)) for f in GAUSSIAN_FIELDS}
    else:
        gaussians = decode_gaussians(memoryview(tensors[WIRE_TENSOR]), limits)
    poses = _finite("keyframe_poses", tensors["keyframe_poses"])
    require(_rigid(poses), "bad_pose", "keyframe_poses are not rigid transforms")
    ids = tensors["keyframe_ids"]
    require(bool((ids >= 0).all()), "bad_payload", "keyframe ids must be non-negative")
    _check_gaussian_values(gaussians)
    require(bool((np.abs(poses[:, :3, 3]) <= _MAX_COORD_M).all()), "bad_value", f"keyframe_poses translate beyond {_MAX_COORD_M:g} m")
    depth_png = None
    if mode == "cd":
        depth_png = tensors["depth_png"].tobytes()
        _check_depth_png(depth_png, width, height)
    cloud = _finite("point_cloud", tensors["point_cloud"].astype(np.float32)) if mode == "pcd" else None
    if cloud is not None:
        require(bool((np.abs(cloud[:, :3]) <= _MAX_COORD_M).all()), "bad_value", f"point_cloud has points beyond {_MAX_COORD_M:g} m")
    return SubmapMessage(
        run_id=header["run_id"],
        agent_id=header["agent_id"],
        submap_id=int_field(header, "submap_id", 0, limits.max_id),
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
