"""The frame every message travels in, and its header: build it, split it, validate it.

    b"COKO" | u8 frame version | u32 LE header length | header JSON (utf-8) | payload

The header carries schema version, kind, run id, agent id, submap id, a content hash (sha256 over
the canonical meta JSON and the payload), the payload length and kind-specific `meta`; with an
HMAC secret also `signature` (`cokoslam.transport.signing`). `parse_header` treats its input as
hostile and touches no tensor; the payload is decoded by `cokoslam.transport.decoding`.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct

from cokoslam.transport.limits import WireError, WireLimits, require
from cokoslam.transport.messages import SCHEMA_VERSION
from cokoslam.transport.signing import SIGNATURE_FIELD, frame_signature, verify_signature

MAGIC = b"COKO"
FRAME_VERSION = 1
PREFIX = struct.Struct("<4sBI")  # magic, frame version, header length
KINDS = ("submap", "done", "ack", "poses", "heartbeat")
_MAX_JSON_DEPTH = 8


def content_hash(meta: dict, payload: bytes | memoryview) -> str:
    h = hashlib.sha256(json.dumps(meta, sort_keys=True, separators=(",", ":")).encode())
    h.update(payload)  # a memoryview is hashed in place: no copy of a large payload
    return "sha256:" + h.hexdigest()


def pack_frame(kind: str, run_id: str, agent_id: int, submap_id: int, meta: dict, payload: bytes, secret: bytes | None = None) -> bytes:
    """The frame of one message: header (content hash, payload length, signature with `secret`) and payload."""
    header = {
        "schema": SCHEMA_VERSION,
        "kind": kind,
        "run_id": run_id,
        "agent_id": int(agent_id),
        "submap_id": int(submap_id),
        "content_hash": content_hash(meta, payload),
        "payload_bytes": len(payload),
        "meta": meta,
    }
    if secret is not None:
        header[SIGNATURE_FIELD] = frame_signature(header, payload, secret)
    hjson = json.dumps(header, separators=(",", ":")).encode()
    return PREFIX.pack(MAGIC, FRAME_VERSION, len(hjson)) + hjson + payload


def split_sizes(data: bytes) -> tuple[int, int]:
    """(framing bytes, payload bytes) of an encoded message: framing = prefix + JSON header."""
    _, _, hlen = PREFIX.unpack_from(data, 0)
    framing = PREFIX.size + hlen
    return framing, len(data) - framing



# ----------------------------------------------------------------------------------------------
# validating a hostile header
# ----------------------------------------------------------------------------------------------
def int_field(obj: dict, key: str, lo: int, hi: int, where: str = "header") -> int:
    v = obj.get(key)
    require(isinstance(v, int) and not isinstance(v, bool), "bad_header", f"{where}.{key} must be an integer, got {v!r}"[:200])
    require(lo <= v <= hi, "bad_header", f"{where}.{key}={v} outside [{lo}, {hi}]")
    return v


def str_field(obj: dict, key: str, max_len: int = 128, where: str = "header") -> str:
    v = obj.get(key)
    require(isinstance(v, str) and 0 < len(v) <= max_len, "bad_header", f"{where}.{key} must be a non-empty string <= {max_len} chars")
    return v


def num_field(obj: dict, key: str, where: str) -> float:
    v = obj.get(key)
    require(isinstance(v, (int, float)) and not isinstance(v, bool), "bad_header", f"{where}.{key} must be a finite number")
    try:
        value = float(v)  # a JSON integer of 400 digits does not fit a float
    except OverflowError:
        raise WireError("bad_header", f"{where}.{key} is too large") from None
    require(math.isfinite(value), "bad_header", f"{where}.{key} must be a finite number")
    return value


def parse_json(raw: memoryview | bytes, reason: str, what: str) -> object:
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
                require(depth < _MAX_JSON_DEPTH, reason, f"{what} nests deeper than {_MAX_JSON_DEPTH} levels")
                stack.append((child, depth + 1))
    return value


def parse_header(data: bytes, limits: WireLimits = WireLimits(), secret: bytes | None = None) -> tuple[dict, memoryview]:
    """Validate the frame and JSON header (and, with `secret`, its signature first); return
    (header, payload view). No tensor is touched."""
    require(isinstance(data, (bytes, bytearray, memoryview)), "bad_frame", "message is not bytes")
    require(len(data) <= limits.max_message_bytes, "too_large", f"message of {len(data)} bytes exceeds {limits.max_message_bytes}")
    require(len(data) >= PREFIX.size, "truncated", f"message of {len(data)} bytes is shorter than the frame prefix")
    magic, version, hlen = PREFIX.unpack_from(data, 0)
    require(magic == MAGIC, "bad_frame", "wrong magic bytes")
    require(version == FRAME_VERSION, "bad_version", f"frame version {version}, expected {FRAME_VERSION}")
    require(hlen <= limits.max_header_bytes, "too_large", f"header of {hlen} bytes exceeds {limits.max_header_bytes}")
    require(PREFIX.size + hlen <= len(data), "truncated", "header extends past the end of the message")
    header = parse_json(memoryview(data)[PREFIX.size : PREFIX.size + hlen], "bad_header", "header")
    require(isinstance(header, dict), "bad_header", "header is not a JSON object")
    payload = memoryview(data)[PREFIX.size + hlen :]
    if secret is not None:  # authenticate before interpreting anything else
        verify_signature(header, payload, secret)
    schema = header.get("schema")
    require(schema == SCHEMA_VERSION, "bad_version", f"schema version {schema!r}, expected {SCHEMA_VERSION}"[:120])
    kind = header.get("kind")
    require(kind in ("submap", "done", "ack", "poses", "heartbeat"), "bad_header", f"unknown kind {kind!r}"[:100])
    str_field(header, "run_id")
    int_field(header, "agent_id", 0, limits.max_id)
    int_field(header, "submap_id", -1, limits.max_id)
    str_field(header, "content_hash", 80)
    require(isinstance(header.get("meta"), dict), "bad_header", "header.meta must be an object")
    require(header.get("payload_bytes") == len(payload), "truncated", f"payload is {len(payload)} bytes, header says {header.get('payload_bytes')!r}"[:120])
    try:
        actual_hash = content_hash(header["meta"], payload)
    except RecursionError:
        raise WireError("bad_header", "header.meta is nested too deeply") from None
    require(actual_hash == header["content_hash"], "bad_hash", "content hash does not match the payload")
    return header, payload


def sign_frame(data: bytes, secret: bytes) -> bytes:
    """The same message signed with `secret` (an unsigned or otherwise signed frame; header and
    payload are kept as they are, only `signature` is set). For an agent's copies stored by a run
    without the secret, re-sent by a run with one. Raises WireError on a malformed frame."""
    header, payload = parse_header(data)
    header = {k: v for k, v in header.items() if k != SIGNATURE_FIELD}
    header[SIGNATURE_FIELD] = frame_signature(header, payload, secret)
    hjson = json.dumps(header, separators=(",", ":")).encode()
    return PREFIX.pack(MAGIC, FRAME_VERSION, len(hjson)) + hjson + bytes(payload)
