"""Hostile inputs for the wire decoder, shared by tests/transport/test_wire_fuzz.py (driven by
hypothesis, so a failure shrinks) and scripts/fuzz_wire.py (driven by `random`, for long runs).

A `Chooser` makes every random choice: `int(lo, hi)` (inclusive) and `bytes(n)`. `make_case`
picks a valid encoded message of some kind (signed or not) and one mutator, and returns a `Case`:
the bytes to decode and the secret the receiver decodes them with. `decode_case` runs the decoder
under a clock and tracemalloc and returns what happened; any exception other than WireError
propagates, and an accepted message is checked to be a valid one (it re-encodes to an equal one).
"""

from __future__ import annotations

import importlib.util
import json
import math
import random
import struct
import time
import tracemalloc
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from cokoslam.transport import wire
from cokoslam.transport.messages import (
    GAUSSIAN_FIELDS,
    AckMessage,
    DoneMessage,
    HeartbeatMessage,
    Message,
    PoseCorrectionMessage,
    SubmapMessage,
)
from cokoslam.transport.wire import WireError, decode, encode

SECRET = b"fuzz-secret-0123456789abcdef"
OTHER_SECRET = b"another-secret-0123456789abc"
_PREFIX = struct.Struct("<4sBI")


class Chooser(Protocol):
    def int(self, lo: int, hi: int) -> int: ...

    def bytes(self, n: int) -> bytes: ...


class RandomChooser:
    """Choices from a seeded `random.Random` (scripts/fuzz_wire.py)."""

    def __init__(self, seed: int) -> None:
        self._rng = random.Random(seed)

    def int(self, lo: int, hi: int) -> int:
        return self._rng.randint(lo, hi)

    def bytes(self, n: int) -> bytes:
        return self._rng.randbytes(n)


def pick(choose: Chooser, items: list | tuple):
    return items[choose.int(0, len(items) - 1)]


# ----------------------------------------------------------------------------------------------
# valid messages of every kind
# ----------------------------------------------------------------------------------------------
def _wire_tests():
    spec = importlib.util.spec_from_file_location("_coko_test_wire_helpers", Path(__file__).with_name("test_wire.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def valid_messages() -> dict[str, bytes]:
    """name -> encoded message: submaps in every mode and precision, and every small kind."""
    tw = _wire_tests()
    out = {f"submap_{mode}": encode(tw.submap(mode, n=24, k=2)) for mode in ("rd", "cd", "pcd")}
    out["submap_rd_fp16"] = encode(tw.submap("rd", n=24, k=3), "fp16")
    out["submap_empty"] = encode(tw.submap("rd", n=0, k=1))
    out["done"] = encode(DoneMessage("run-1", 1, n_submaps=5, frames=300))
    out["ack"] = encode(AckMessage("run-1", 1, 4, "sha256:" + "ab" * 32))
    out["ack_done"] = encode(AckMessage("run-1", 1, -1, "sha256:" + "cd" * 32))
    out["heartbeat"] = encode(HeartbeatMessage("run-1", 1, 17, "mapping"))
    out["poses"] = encode(PoseCorrectionMessage("run-1", 1, np.arange(3), np.repeat(np.eye(4)[None], 3, 0), merged=True))
    return out


@dataclass(frozen=True)
class Corpus:
    plain: dict[str, bytes]  # unsigned
    signed: dict[str, bytes]  # the same messages signed with SECRET

    @staticmethod
    def build() -> Corpus:
        plain = valid_messages()
        return Corpus(plain, {name: resign(data, SECRET) for name, data in plain.items()})


# ----------------------------------------------------------------------------------------------
# framing helpers (an attacker who knows the format)
# ----------------------------------------------------------------------------------------------
def unpack(data: bytes) -> tuple[dict, bytes]:
    _, _, n = _PREFIX.unpack_from(data, 0)
    return json.loads(data[_PREFIX.size : _PREFIX.size + n]), data[_PREFIX.size + n :]


def frame(header: dict, payload: bytes, *, rehash: bool = True, secret: bytes | None = None) -> bytes:
    """Re-frame: `rehash` recomputes payload_bytes and the content hash, `secret` re-signs."""
    header = dict(header)
    if rehash:
        header["payload_bytes"] = len(payload)
        try:
            header["content_hash"] = wire.content_hash(header["meta"], payload)
        except (KeyError, ValueError, RecursionError):  # meta removed or unserialisable: leave the hash as it was
            pass
    if secret is not None:
        header[wire.SIGNATURE_FIELD] = wire.frame_signature(header, payload, secret)
    h = json.dumps(header).encode()
    return _PREFIX.pack(wire.MAGIC, wire.FRAME_VERSION, len(h)) + h + payload


def resign(data: bytes, secret: bytes) -> bytes:
    header, payload = unpack(data)
    return frame(header, payload, rehash=False, secret=secret)


def split_safetensors(payload: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack_from("<Q", payload, 0)
    return json.loads(payload[8 : 8 + n]), payload[8 + n :]


def join_safetensors(st_header: dict, data: bytes) -> bytes:
    h = json.dumps(st_header).encode()
    return struct.pack("<Q", len(h)) + h + data


# ----------------------------------------------------------------------------------------------
# mutators: (data, choose) -> bytes
# ----------------------------------------------------------------------------------------------
INTERESTING_INTS = [0, 1, -1, 2, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32, 2**40, 2**53 + 1, 2**63, 2**64, 10**30, -(2**63)]
ODD_VALUES = [None, True, False, "", "1", "x" * 300, [], {}, [1, 2], {"a": 1}, 1.5, -0.0, 1e308]
NON_FINITE = [math.nan, math.inf, -math.inf]


def odd_value(choose: Chooser):
    group = choose.int(0, 2)
    if group == 0:
        return pick(choose, INTERESTING_INTS)
    if group == 1:
        return pick(choose, ODD_VALUES)
    return pick(choose, NON_FINITE)  # json.dumps writes NaN / Infinity, which Python's json reads back


def random_bytes(data: bytes, choose: Chooser) -> bytes:
    """Garbage of any length, sometimes behind a valid magic and version."""
    body = choose.bytes(choose.int(0, 512))
    if choose.int(0, 1):
        return _PREFIX.pack(wire.MAGIC, wire.FRAME_VERSION, choose.int(0, 2**32 - 1)) + body
    return body


def bit_flips(data: bytes, choose: Chooser) -> bytes:
    out = bytearray(data)
    for _ in range(choose.int(1, 8)):
        i = choose.int(0, len(out) - 1)
        out[i] ^= 1 << choose.int(0, 7)
    return bytes(out)


def byte_stamps(data: bytes, choose: Chooser) -> bytes:
    """A few bytes set to boundary values, in the header region more often than not."""
    out = bytearray(data)
    _, _, hlen = _PREFIX.unpack_from(data, 0)
    for _ in range(choose.int(1, 4)):
        end = min(len(out), _PREFIX.size + hlen + 64) if choose.int(0, 1) else len(out)
        out[choose.int(0, end - 1)] = pick(choose, [0x00, 0xFF, 0x7F, 0x80, ord("{"), ord("}"), ord('"'), ord("9")])
    return bytes(out)


def truncate(data: bytes, choose: Chooser) -> bytes:
    return data[: choose.int(0, len(data) - 1)]


def extend(data: bytes, choose: Chooser) -> bytes:
    return data + choose.bytes(choose.int(1, 64))


def chunk_edit(data: bytes, choose: Chooser) -> bytes:
    """Delete, duplicate or move a chunk."""
    a = choose.int(0, len(data) - 1)
    b = choose.int(a, min(len(data), a + 256))
    chunk = data[a:b]
    op = choose.int(0, 2)
    if op == 0:
        return data[:a] + data[b:]
    if op == 1:
        return data[:b] + chunk + data[b:]
    rest = data[:a] + data[b:]
    at = choose.int(0, len(rest))
    return rest[:at] + chunk + rest[at:]


def prefix_edit(data: bytes, choose: Chooser) -> bytes:
    """Wrong magic, frame version or declared header length (huge, zero, off by a few)."""
    magic, version, hlen = _PREFIX.unpack_from(data, 0)
    field = choose.int(0, 2)
    if field == 0:
        magic = pick(choose, [b"COKP", b"\x00\x00\x00\x00", b"coko", b"OKOC"])
    elif field == 1:
        version = pick(choose, [0, 2, 255])
    else:
        hlen = pick(choose, [0, 1, hlen - 1, hlen + 1, hlen + 7, 2**16, 2**31, 2**32 - 1, len(data)])
    return _PREFIX.pack(magic, version, hlen) + data[_PREFIX.size :]


HEADER_KEYS = ["schema", "kind", "run_id", "agent_id", "submap_id", "content_hash", "payload_bytes", "meta", wire.SIGNATURE_FIELD]
META_EDITS = {
    "mode": ["xd", "", "RD", None, 1],
    "precision": ["fp8", None],
    "depth_scale": [0, -1.0, 1e-300, None, "1000"],
    "n_submaps": [-1, 10**7, 2**63, 1.0],
    "frames": [-1, 10**10, "5"],
    "sequence": [-1, 2**63, None],
    "status": ["", "x" * 40, 3],
    "acked_hash": ["", "x" * 200, None],
    "merged": [1, "true", None],
}
INTRINSICS_EDITS = {
    "width": [0, -64, 40000, 2**16 + 1, 2**31, 64.0, "64"],
    "height": [0, -48, 40000, 2**16 + 1, 2**31],
    "fx": [0, -100.0, 10**400, "100"],
    "fy": [0, -1e-9],
    "cx": [None],
    "cy": ["23.5"],
}


def _repaired(header: dict, payload: bytes, choose: Chooser, secret: bytes | None) -> bytes:
    """Frame an edited message as-is (1 in 4), with payload_bytes and the content hash repaired (what
    anyone who knows the format can do, 1 in 2), or also re-signed (a holder of the secret, 1 in 4)."""
    repair = choose.int(0, 3)
    return frame(header, payload, rehash=repair >= 1, secret=secret if repair == 3 else None)


def header_edit(data: bytes, choose: Chooser, secret: bytes | None) -> bytes:
    """One edit of the JSON header: wrong schema versions, ids, counts, types, NaN, sizes, keys."""
    header, payload = unpack(data)
    meta = header.get("meta") if isinstance(header.get("meta"), dict) else {}
    op = choose.int(0, 6)
    if op == 0:
        header["schema"] = pick(choose, [0, 2, -1, 999, "1", None, 1.5, True, 2**64])
    elif op == 1:
        header["kind"] = pick(choose, ["submap", "done", "ack", "poses", "heartbeat", "exec", "", None, 7])
    elif op == 2:
        header[pick(choose, ["agent_id", "submap_id", "payload_bytes"])] = odd_value(choose)
    elif op == 3:
        key = pick(choose, sorted(META_EDITS))
        meta[key] = pick(choose, META_EDITS[key]) if choose.int(0, 1) else odd_value(choose)
        header["meta"] = meta
    elif op == 4:
        intr = meta.get("intrinsics")
        if isinstance(intr, dict):
            key = pick(choose, sorted(INTRINSICS_EDITS))
            intr[key] = pick(choose, INTRINSICS_EDITS[key]) if choose.int(0, 1) else odd_value(choose)
        else:
            header["meta"] = odd_value(choose)
    elif op == 5:
        header.pop(pick(choose, HEADER_KEYS), None)
    elif choose.int(0, 3) == 0:  # a signature of the right length that is not hex (é is not ASCII)
        header[wire.SIGNATURE_FIELD] = pick(choose, ["é" * 64, "G" * 64, "A" * 64, "\u0000" * 64, " " * 64])
    else:
        header[pick(choose, HEADER_KEYS + ["extra", "__proto__"])] = odd_value(choose)
    return _repaired(header, payload, choose, secret)


ST_DTYPES = ["F16", "F32", "F64", "BF16", "I8", "I16", "I32", "I64", "U8", "U16", "U64", "BOOL", "F8_E4M3", "X", None, 3]


def safetensors_edit(data: bytes, choose: Chooser, secret: bytes | None) -> bytes:
    """One edit of the safetensors header inside the payload: dtypes, shapes, offsets, names,
    `__metadata__`, or its declared length."""
    header, payload = unpack(data)
    if len(payload) < 8:
        return header_edit(data, choose, secret)
    st_header, body = split_safetensors(payload)
    names = [k for k in st_header if k != "__metadata__"] or ["gaussians.means"]
    name = pick(choose, names)
    entry = st_header.setdefault(name, {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]})
    op = choose.int(0, 9)
    if op == 8:  # bytes after the last tensor
        body = body + choose.bytes(choose.int(1, 16))
    elif op == 9:  # a gap: every tensor moved 4 bytes on, the first 4 covered by none
        body = bytes(4) + body
        for key, other in st_header.items():
            if key != "__metadata__" and isinstance(other.get("data_offsets"), list):
                other["data_offsets"] = [o + 4 for o in other["data_offsets"]]
    elif op == 0:
        entry["dtype"] = pick(choose, ST_DTYPES)
    elif op == 1:  # huge or negative declared counts
        shape = list(entry.get("shape") or [1])
        shape[choose.int(0, len(shape) - 1)] = pick(choose, [0, -1, 2**31, 2**40, 2**40 + 1, 2**64, 10**30, 1.5, None])
        entry["shape"] = shape
    elif op == 2:
        entry["shape"] = pick(choose, [[], [1], [1, 1, 1, 1, 1], [2**20, 2**20], None, "3"])
    elif op == 3:
        a, b = (entry.get("data_offsets") or [0, 0])[:2]
        entry["data_offsets"] = pick(choose, [[b, a], [0, 2**62], [-8, b], [a + 1, b + 1], [a, b, 0], [a], None, [a, 2**64]])
    elif op == 4:
        st_header[pick(choose, ["evil", "gaussians.means", "keyframe_ids", "depth_png", "point_cloud"])] = st_header.pop(name)
    elif op == 5:
        st_header.pop(name, None)
    elif op == 6:
        st_header["__metadata__"] = pick(choose, [{"a": "b"}, {"a": 1}, [1], "x", None, {"format": "np"}])
    else:  # a declared header length that lies
        n = len(json.dumps(st_header).encode())
        fake = pick(choose, [0, 1, n - 1, n + 1, 2**32, 2**63, 2**64 - 1])
        new_payload = struct.pack("<Q", fake) + join_safetensors(st_header, body)[8:]
        return frame(header, new_payload, rehash=choose.int(0, 1) == 1, secret=secret if choose.int(0, 1) else None)
    return _repaired(header, join_safetensors(st_header, body), choose, secret)


def raw_header_edit(data: bytes, choose: Chooser) -> bytes:
    """Edits of the header's JSON text that json.dumps cannot write: an integer of 5000 digits,
    nesting thousands deep, invalid UTF-8, a duplicated key, trailing garbage; prefix length fixed."""
    _, _, hlen = _PREFIX.unpack_from(data, 0)
    text = data[_PREFIX.size : _PREFIX.size + hlen]
    payload = data[_PREFIX.size + hlen :]
    op = choose.int(0, 4)
    if op == 0:
        text = text.replace(b'"agent_id":', b'"agent_id":' + b"9" * choose.int(4000, 6000) + b",\"x\":", 1)
    elif op == 1:
        depth = choose.int(10, 20000)
        text = text[:-1] + b',"deep":' + b"[" * depth + b"]" * depth + b"}"
    elif op == 2:
        at = choose.int(0, len(text))
        text = text[:at] + pick(choose, [b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x00"]) + text[at:]
    elif op == 3:
        text = text[:-1] + b',"agent_id":' + pick(choose, [b"2", b"-1", b"1", b"NaN", b"1e999"]) + b"}"
    else:
        text = text + pick(choose, [b" ", b"x", b"{}", b"\n\n"])
    return _PREFIX.pack(wire.MAGIC, wire.FRAME_VERSION, len(text)) + text + payload


def _png_with_size(png: bytes, width: int, height: int, bit_depth: int, colour_type: int) -> bytes:
    """The same PNG with its IHDR rewritten (CRC fixed, so only the declared size and format lie)."""
    ihdr = struct.pack(">IIBB", width, height, bit_depth, colour_type) + png[26:29]
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF)
    return png[:16] + ihdr + crc + png[33:]


def tensor_edit(data: bytes, choose: Chooser, secret: bytes | None) -> bytes:
    """Valid framing and tensor layout, bad values: NaN/Inf, non-rigid poses, negative ids, zero
    quaternions, huge scales, PNGs whose IHDR declares an oversized or different image."""
    header, payload = unpack(data)
    if not payload:
        return header_edit(data, choose, secret)
    tensors = {k: np.array(v) for k, v in st_load(payload).items()}
    name = pick(choose, sorted(tensors))
    t = tensors[name]
    op = choose.int(0, 4)
    if name == "depth_png" and op < 3:
        png = t.tobytes()
        if len(png) >= 33:
            w = pick(choose, [0, 1, 63, 64, 65, 40000, 2**31 - 1, 2**32 - 1])
            h = pick(choose, [0, 1, 47, 48, 49, 40000, 2**31 - 1])
            png = _png_with_size(png, w, h, pick(choose, [8, 16, 1]), pick(choose, [0, 2, 4]))
        if op == 2:  # a valid IHDR over a corrupt body
            png = png[:33] + bytes(b ^ 0x5A for b in png[33:])
        tensors[name] = np.frombuffer(png, np.uint8).copy()
    elif t.dtype.kind == "f" and t.size:
        flat = t.reshape(-1)
        with np.errstate(over="ignore"):  # 1e30 becomes inf in a float16 tensor, which is the point
            flat[choose.int(0, flat.size - 1)] = pick(choose, NON_FINITE + [1e30, -1e30, 0.0, 65504.0])
        if name == "gaussians.quats" and op == 4:
            t[choose.int(0, len(t) - 1)] = 0.0
    elif t.dtype.kind == "i" and t.size:
        t.reshape(-1)[choose.int(0, t.size - 1)] = pick(choose, [-1, -(2**63), 2**62])
    else:
        tensors[name] = t.astype(pick(choose, [np.float64, np.int32, np.uint8, np.float16]))
    return _repaired(header, st_save(tensors), choose, secret)


def splice(data: bytes, choose: Chooser, other: bytes) -> bytes:
    """The start of one message and the end of another (header of one kind, payload of another)."""
    if choose.int(0, 1):
        h1, _ = unpack(data)
        _, p2 = unpack(other)
        return frame(h1, p2, rehash=choose.int(0, 1) == 1)
    return data[: choose.int(0, len(data))] + other[choose.int(0, len(other)) :]


# ----------------------------------------------------------------------------------------------
# cases
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    mutator: str
    base: str  # which valid message it started from
    data: bytes
    secret: bytes | None  # what the receiver decodes with


BYTE_MUTATORS: dict[str, Callable[[bytes, Chooser], bytes]] = {
    "random_bytes": random_bytes,
    "bit_flips": bit_flips,
    "byte_stamps": byte_stamps,
    "truncate": truncate,
    "extend": extend,
    "chunk_edit": chunk_edit,
    "prefix_edit": prefix_edit,
    "raw_header_edit": raw_header_edit,
}
STRUCTURED_MUTATORS = {"header_edit": header_edit, "safetensors_edit": safetensors_edit, "tensor_edit": tensor_edit}
# Structured mutators are listed three times: they reach the deep checks that random damage cannot.
MUTATORS = [*BYTE_MUTATORS, *STRUCTURED_MUTATORS, *STRUCTURED_MUTATORS, *STRUCTURED_MUTATORS, "splice", "valid"]


def make_case(corpus: Corpus, choose: Chooser) -> Case:
    """One hostile input: one mutator, or a structured one followed by a byte-level one. A third
    of the cases are signed messages decoded with a secret (the right one mostly, sometimes
    another), the rest unsigned ones decoded without."""
    signed = choose.int(0, 2) == 0
    pool = corpus.signed if signed else corpus.plain
    base = pick(choose, sorted(pool))
    data = pool[base]
    secret = (SECRET if choose.int(0, 5) else OTHER_SECRET) if signed else None
    mutator = pick(choose, MUTATORS)
    if mutator in BYTE_MUTATORS:
        out = BYTE_MUTATORS[mutator](data, choose)
    elif mutator in STRUCTURED_MUTATORS:
        out = STRUCTURED_MUTATORS[mutator](data, choose, SECRET if signed else None)
        if choose.int(0, 3) == 0:  # then damage the bytes as well
            then = pick(choose, sorted(BYTE_MUTATORS))
            out, mutator = BYTE_MUTATORS[then](out, choose), f"{mutator}+{then}"
    elif mutator == "splice":
        out = splice(data, choose, pool[pick(choose, sorted(pool))])
    else:
        out = data
    return Case(mutator, base, out, secret)


# ----------------------------------------------------------------------------------------------
# running one case
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Outcome:
    result: str  # "accepted" or the WireError reason
    seconds: float
    peak_bytes: int  # tracemalloc peak above the level before decoding (0 when not tracing)


def check_valid(msg: Message, secret: bytes | None) -> None:
    """An accepted message is one of ours, internally consistent: it re-encodes and decodes equal."""
    assert isinstance(msg, (SubmapMessage, DoneMessage, AckMessage, PoseCorrectionMessage, HeartbeatMessage)), type(msg)
    again = decode(encode(msg, secret=secret), secret=secret)
    assert type(again) is type(msg) and again.run_id == msg.run_id and again.agent_id == msg.agent_id
    if isinstance(msg, SubmapMessage):
        n = msg.n_gaussians
        for f in GAUSSIAN_FIELDS:
            assert msg.gaussians[f].dtype == np.float32 and len(msg.gaussians[f]) == n and np.isfinite(msg.gaussians[f]).all()
            assert np.array_equal(again.gaussians[f], msg.gaussians[f])
        assert msg.keyframe_poses.shape == (len(msg.keyframe_ids), 4, 4)
    if isinstance(msg, PoseCorrectionMessage):
        assert msg.poses.shape == (len(msg.submap_ids), 4, 4) and np.isfinite(msg.poses).all()


def decode_case(case: Case, trace_memory: bool = True) -> Outcome:
    """Decode under a clock and, when `trace_memory`, under tracemalloc (started for this call only:
    tracing everything else, hypothesis included, would slow a run several times over). WireError
    is an outcome; any other exception propagates to the caller. The time includes tracing."""
    if trace_memory:
        tracemalloc.start()
    try:
        t0 = time.perf_counter()
        try:
            msg = decode(case.data, secret=case.secret)
            result = "accepted"
        except WireError as exc:
            msg, result = None, exc.reason
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1] if trace_memory else 0
    finally:
        if trace_memory:
            tracemalloc.stop()
    if msg is not None:
        check_valid(msg, case.secret)
    return Outcome(result, seconds, peak)


def memory_bound(n_bytes: int) -> int:
    """What decoding an input of n_bytes may allocate at peak: a few copies of it plus a constant
    (parsed JSON headers, numpy and safetensors bookkeeping). Nothing sized by a declared count."""
    return 6 * n_bytes + 512 * 1024
