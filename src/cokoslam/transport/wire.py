"""Wire format: a small versioned JSON header plus a safetensors payload. No pickle, no eval.

    b"COKO" | u8 frame version | u32 LE header length | header JSON (utf-8) | safetensors payload

The header carries schema version, kind, run id, agent id, submap id, a content hash
(sha256 over the canonical meta JSON and the payload) and kind-specific `meta`. `decode` treats its
input as hostile: sizes are checked against `WireLimits` before anything is allocated, the
safetensors header is parsed and checked by hand before the library reads the tensors, and every
tensor's dtype, shape, count and finiteness is validated before a message object is built.
Every rejection raises `WireError` with a short machine-readable `reason`.

Optional HMAC signatures (`secret=`): the header then also carries `signature`, the hex
HMAC-SHA256 under a shared secret of (8-byte LE length of the canonical header JSON, the canonical
header JSON, the payload), where the canonical header is the received header without `signature`,
re-serialised with sorted keys and no spaces. A receiver with a secret checks it right after the
header JSON is parsed, before any other field is interpreted or the payload is touched, and
rejects with `unsigned` or `bad_signature`. A receiver without a secret ignores the field.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import math
import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from cokoslam.errors import ConfigError, TransportError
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

log = logging.getLogger(__name__)

MAGIC = b"COKO"
FRAME_VERSION = 1
_PREFIX = struct.Struct("<4sBI")  # magic, frame version, header length
_ST_DTYPES = {"F16": np.float16, "F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32, "U8": np.uint8}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SIGNATURE_FIELD = "signature"
_HEX_DIGITS = frozenset("0123456789abcdef")
SECRET_ENV = "COKO_HMAC_SECRET"
MIN_SECRET_BYTES = 16
_MAX_JSON_DEPTH = 8
_MAX_COORD_M = 1e6  # |coordinate| in metres beyond which a value is corrupt, not a place
_LOG_SCALE_RANGE = (-50.0, 20.0)  # natural log of a Gaussian's scale in metres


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


def content_hash(meta: dict, payload: bytes | memoryview) -> str:
    h = hashlib.sha256(json.dumps(meta, sort_keys=True, separators=(",", ":")).encode())
    h.update(payload)  # a memoryview is hashed in place: no copy of a large payload
    return "sha256:" + h.hexdigest()


def encode(msg: Message, precision: str = "fp32", secret: bytes | None = None) -> bytes:
    """Serialise a message. `precision` ("fp32" | "fp16") applies to Gaussians, features and clouds;
    with `secret`, the header carries an HMAC signature."""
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
    if secret is not None:
        header[SIGNATURE_FIELD] = frame_signature(header, payload, secret)
    hjson = json.dumps(header, separators=(",", ":")).encode()
    return _PREFIX.pack(MAGIC, FRAME_VERSION, len(hjson)) + hjson + payload


def split_sizes(data: bytes) -> tuple[int, int]:
    """(framing bytes, payload bytes) of an encoded message: framing = prefix + JSON header."""
    _, _, hlen = _PREFIX.unpack_from(data, 0)
    framing = _PREFIX.size + hlen
    return framing, len(data) - framing


# ----------------------------------------------------------------------------------------------
# signatures (optional shared-secret HMAC)
# ----------------------------------------------------------------------------------------------
def _check_secret(secret: bytes) -> None:
    if not isinstance(secret, bytes) or not secret:
        raise ValueError("an HMAC secret must be non-empty bytes")


def frame_signature(header: dict, payload: bytes | memoryview, secret: bytes) -> str:
    """Hex HMAC-SHA256 over the canonical header (without `signature`) and the payload.

    Canonical = re-serialised from the parsed header, so what is verified is exactly what the
    receiver goes on to use (a duplicated JSON key, for instance, cannot smuggle in another value).
    The header length is mixed in first so that header and payload bytes cannot trade places.
    """
    _check_secret(secret)
    unsigned = {k: v for k, v in header.items() if k != SIGNATURE_FIELD}
    canonical = json.dumps(unsigned, sort_keys=True, separators=(",", ":")).encode()
    mac = hmac.new(secret, digestmod=hashlib.sha256)
    mac.update(struct.pack("<Q", len(canonical)))
    mac.update(canonical)
    mac.update(payload)
    return mac.hexdigest()


def _verify_signature(header: dict, payload: memoryview, secret: bytes) -> None:
    given = header.get(SIGNATURE_FIELD)
    _require(given is not None, "unsigned", "message carries no signature and this receiver requires one")
    # hex digits only: hmac.compare_digest raises TypeError on non-ASCII strings
    _require(isinstance(given, str) and len(given) == 64 and all(c in _HEX_DIGITS for c in given), "bad_signature",
             "signature is not 64 lowercase hex digits")
    try:
        expected = frame_signature(header, payload, secret)
    except RecursionError:  # a header nested too deeply to re-serialise
        raise WireError("bad_header", "header is nested too deeply") from None
    _require(hmac.compare_digest(given, expected), "bad_signature", "signature does not match (wrong secret or altered message)")


def read_secret_file(path: Path | str) -> bytes:
    """The secret in a file: its bytes without surrounding whitespace (a trailing newline is fine)."""
    path = Path(path)
    try:
        secret = path.read_bytes().strip()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the HMAC secret file ({exc.strerror})") from None
    try:
        if os.stat(path).st_mode & 0o077:
            log.warning("%s: the HMAC secret file is readable by other users (chmod 600 it)", path)
    except OSError:
        pass
    return secret


def resolve_secret(secret_file: Path | str | None, environ: Mapping[str, str] = os.environ) -> bytes | None:
    """The HMAC secret to sign and verify with, or None (signatures off).

    The environment variable COKO_HMAC_SECRET (the secret itself) wins over `secret_file`
    (`transport.hmac_secret_file`, a path): an operator can override a run's config without editing
    it, and neither puts the secret into config.yaml. Raises ConfigError for a secret shorter
    than MIN_SECRET_BYTES.
    """
    env_value = environ.get(SECRET_ENV, "")
    if env_value:
        secret, source = env_value.strip().encode(), SECRET_ENV
    elif secret_file is not None:
        secret, source = read_secret_file(secret_file), str(secret_file)
    else:
        return None
    if len(secret) < MIN_SECRET_BYTES:
        raise ConfigError(f"{source}: the HMAC secret is {len(secret)} bytes; use at least {MIN_SECRET_BYTES} (e.g. `openssl rand -hex 32`)")
    log.info("messages are signed and verified with the HMAC secret from %s", source)
    return secret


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
    _require(isinstance(v, (int, float)) and not isinstance(v, bool), "bad_header", f"{where}.{key} must be a finite number")
    try:
        value = float(v)  # a JSON integer of 400 digits does not fit a float
    except OverflowError:
        raise WireError("bad_header", f"{where}.{key} is too large") from None
    _require(math.isfinite(value), "bad_header", f"{where}.{key} must be a finite number")
    return value


def _parse_json(raw: memoryview | bytes, reason: str, what: str) -> object:
    """json.loads for hostile bytes: every failure is a WireError (ValueError also covers integers
    with more digits than Python converts; RecursionError covers nesting deeper than the stack)."""
    try:
        value = json.loads(bytes(raw).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise WireError(reason, f"{what} is not UTF-8 JSON ({exc.__class__.__name__})") from None
    # Ours nest 3 deep. Deeper values could still overflow the stack later (repr in an error
    # message, the canonical re-serialisation), so they are refused here, walked without recursion.
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else ()
        for child in children:
            if isinstance(child, (dict, list)):
                _require(depth < _MAX_JSON_DEPTH, reason, f"{what} nests deeper than {_MAX_JSON_DEPTH} levels")
                stack.append((child, depth + 1))
    return value


def parse_header(data: bytes, limits: WireLimits = WireLimits(), secret: bytes | None = None) -> tuple[dict, memoryview]:
    """Validate the frame and JSON header (and, with `secret`, its signature first); return
    (header, payload view). No tensor is touched."""
    _require(isinstance(data, (bytes, bytearray, memoryview)), "bad_frame", "message is not bytes")
    _require(len(data) <= limits.max_message_bytes, "too_large", f"message of {len(data)} bytes exceeds {limits.max_message_bytes}")
    _require(len(data) >= _PREFIX.size, "truncated", f"message of {len(data)} bytes is shorter than the frame prefix")
    magic, version, hlen = _PREFIX.unpack_from(data, 0)
    _require(magic == MAGIC, "bad_frame", "wrong magic bytes")
    _require(version == FRAME_VERSION, "bad_version", f"frame version {version}, expected {FRAME_VERSION}")
    _require(hlen <= limits.max_header_bytes, "too_large", f"header of {hlen} bytes exceeds {limits.max_header_bytes}")
    _require(_PREFIX.size + hlen <= len(data), "truncated", "header extends past the end of the message")
    header = _parse_json(memoryview(data)[_PREFIX.size : _PREFIX.size + hlen], "bad_header", "header")
    _require(isinstance(header, dict), "bad_header", "header is not a JSON object")
    payload = memoryview(data)[_PREFIX.size + hlen :]
    if secret is not None:  # authenticate before interpreting anything else
        _verify_signature(header, payload, secret)
    schema = header.get("schema")
    _require(schema == SCHEMA_VERSION, "bad_version", f"schema version {schema!r}, expected {SCHEMA_VERSION}"[:120])
    kind = header.get("kind")
    _require(kind in ("submap", "done", "ack", "poses", "heartbeat"), "bad_header", f"unknown kind {kind!r}"[:100])
    _str_field(header, "run_id")
    _int_field(header, "agent_id", 0, limits.max_id)
    _int_field(header, "submap_id", -1, limits.max_id)
    _str_field(header, "content_hash", 80)
    _require(isinstance(header.get("meta"), dict), "bad_header", "header.meta must be an object")
    _require(header.get("payload_bytes") == len(payload), "truncated", f"payload is {len(payload)} bytes, header says {header.get('payload_bytes')!r}"[:120])
    try:
        actual_hash = content_hash(header["meta"], payload)
    except RecursionError:
        raise WireError("bad_header", "header.meta is nested too deeply") from None
    _require(actual_hash == header["content_hash"], "bad_hash", "content hash does not match the payload")
    return header, payload


def _check_safetensors(payload: memoryview, limits: WireLimits) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Parse the safetensors header by hand: dtypes, shapes, offsets, before the library allocates.

    The rules are the library's own (header starts with '{', `__metadata__` maps strings to
    strings, tensors tile the data buffer exactly with no gap, overlap or trailing bytes), so that
    a payload passing here is one the library loads: any disagreement is caught in `_load_tensors`.
    """
    if len(payload) == 0:
        return {}
    _require(len(payload) >= 8, "truncated", "payload shorter than the safetensors header length")
    (n,) = struct.unpack_from("<Q", payload, 0)
    _require(n <= limits.max_header_bytes and 8 + n <= len(payload), "bad_payload", f"safetensors header length {n} is invalid")
    _require(n > 0 and payload[8] == ord("{"), "bad_payload", "safetensors header does not start with '{'")
    st_header = _parse_json(payload[8 : 8 + n], "bad_payload", "safetensors header")
    _require(isinstance(st_header, dict), "bad_payload", "safetensors header is not an object")
    data_len = len(payload) - 8 - n
    spans, out = [], {}
    for name, entry in st_header.items():
        if name == "__metadata__":
            _require(entry is None or (isinstance(entry, dict) and all(isinstance(v, str) for v in entry.values())),
                     "bad_payload", "safetensors __metadata__ must map strings to strings")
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
    end = 0
    for start, stop in sorted(spans):
        _require(start == end, "bad_payload", "tensor data overlap or leave a gap")
        end = stop
    _require(end == data_len, "bad_payload", f"{data_len - end} bytes after the last tensor")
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
    _require(len(png) >= 33 and png[:8] == _PNG_SIGNATURE and png[12:16] == b"IHDR", "bad_image", "depth_png is not a PNG")
    w, h, depth, ctype = struct.unpack(">IIBB", png[16:26])
    return w, h, depth, ctype


def _check_depth_png(png: bytes, width: int, height: int) -> None:
    """The header's size and format first (checked against the intrinsics, themselves capped), and only
    then a full decode: a PNG that passed here also decodes in the server's pipeline. Decoding
    allocates width x height x 2 bytes, at most 2 x max_image_pixels."""
    w, h, bit_depth, ctype = _png_size(png)
    _require((w, h) == (width, height) and bit_depth == 16 and ctype == 0, "bad_image", f"depth_png is {w}x{h} {bit_depth}-bit type {ctype}, expected {width}x{height} 16-bit grey")
    import cv2  # here, not at module level: only cd messages need it

    image = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    _require(image is not None and image.dtype == np.uint16 and image.shape == (height, width), "bad_image", "depth_png does not decode to its declared 16-bit image")


def _check_gaussian_values(gaussians: dict[str, np.ndarray]) -> None:
    """Finite is not enough for the server's maths: a zero quaternion cannot be normalised and
    exp(log_scale) overflows. The bounds are far outside anything a real map holds."""
    quats = gaussians["quats"]
    _require(bool((np.einsum("ij,ij->i", quats, quats) > 0).all()), "bad_value", "a Gaussian has a zero quaternion")
    log_scales = gaussians["log_scales"]
    _require(bool(((log_scales >= _LOG_SCALE_RANGE[0]) & (log_scales <= _LOG_SCALE_RANGE[1])).all()), "bad_value",
             f"log_scales outside [{_LOG_SCALE_RANGE[0]}, {_LOG_SCALE_RANGE[1]}]")
    _require(bool((np.abs(gaussians["means"]) <= _MAX_COORD_M).all()), "bad_value", f"Gaussian means beyond {_MAX_COORD_M:g} m")


def _expect(specs: dict, name: str, dtypes: tuple[str, ...], ndim: int) -> tuple[int, ...]:
    _require(name in specs, "missing_tensor", f"required tensor {name!r} missing")
    dtype, shape = specs[name]
    _require(dtype in dtypes, "bad_dtype", f"tensor {name!r} has dtype {dtype}, expected one of {dtypes}")
    _require(len(shape) == ndim, "bad_shape", f"tensor {name!r} has shape {list(shape)}")
    return shape


def decode(data: bytes, limits: WireLimits = WireLimits(), secret: bytes | None = None) -> Message:
    """Validate and decode a message; raises WireError (with `.reason`) on anything malformed.
    With `secret`, an unsigned or wrongly signed message is rejected before its payload is parsed."""
    header, payload = parse_header(data, limits, secret)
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
    _require(set(specs) == {"submap_ids", "poses"}, "bad_payload", f"unexpected tensors {sorted(set(specs) - {'submap_ids', 'poses'})[:3]}")
    merged = meta.get("merged")
    _require(isinstance(merged, bool), "bad_header", "meta.merged must be a boolean")
    tensors = _load_tensors(payload)
    ids, poses = tensors["submap_ids"], _finite("poses", tensors["poses"])
    _require(bool((ids >= 0).all()), "bad_payload", "submap ids must be non-negative")
    _require(_rigid(poses), "bad_pose", "corrected poses are not rigid transforms")
    return PoseCorrectionMessage(header["run_id"], header["agent_id"], ids, poses, merged)


def _rigid(poses: np.ndarray) -> bool:
    """Every [4, 4] of poses [K, 4, 4] has an orthonormal rotation and a [0, 0, 0, 1] last row."""
    if len(poses) == 0:
        return True
    rot = poses[:, :3, :3]
    ortho = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max()
    return bool(ortho < 1e-3 and np.allclose(poses[:, 3], [0, 0, 0, 1]))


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

    tensors = _load_tensors(payload)
    gaussians = {f: _finite(f, tensors[f"gaussians.{f}"].astype(np.float32)) for f in GAUSSIAN_FIELDS}
    poses = _finite("keyframe_poses", tensors["keyframe_poses"])
    _require(_rigid(poses), "bad_pose", "keyframe_poses are not rigid transforms")
    ids = tensors["keyframe_ids"]
    _require(bool((ids >= 0).all()), "bad_payload", "keyframe ids must be non-negative")
    _check_gaussian_values(gaussians)
    _require(bool((np.abs(poses[:, :3, 3]) <= _MAX_COORD_M).all()), "bad_value", f"keyframe_poses translate beyond {_MAX_COORD_M:g} m")
    depth_png = None
    if mode == "cd":
        depth_png = tensors["depth_png"].tobytes()
        _check_depth_png(depth_png, width, height)
    cloud = _finite("point_cloud", tensors["point_cloud"].astype(np.float32)) if mode == "pcd" else None
    if cloud is not None:
        _require(bool((np.abs(cloud[:, :3]) <= _MAX_COORD_M).all()), "bad_value", f"point_cloud has points beyond {_MAX_COORD_M:g} m")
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
