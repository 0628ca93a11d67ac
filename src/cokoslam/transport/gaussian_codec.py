"""A compact codec for a submap's Gaussians: quantised attributes, Morton order, LZMA2. Pure numpy.

`encode_gaussians(raw)` turns the raw attribute dict a `SubmapMessage` carries
(means [N,3], quats [N,4] wxyz, log_scales [N,3], opacity_logits [N], f_dc [N,3]) into bytes;
`decode_gaussians(data)` turns them back, treating them as hostile like `cokoslam.transport.decoding`.

What each attribute becomes (the bounds are what tests/transport/test_gaussian_codec.py checks):

- means: the submap's axis-aligned bounding box [lo, hi] per axis is sent as float32; each axis is
  quantised to `position_bits` levels, step (hi - lo) / (2^b - 1), error <= step / 2. At 16 bits a
  submap of the demo (at most 9 m across) has a step of 0.14 mm; a room-sized 20 m one 0.31 mm.
- quats: normalised, sign-canonical (the largest component positive), smallest-three: the index of
  the largest component (2 bits) and the other three in [-1/sqrt(2), 1/sqrt(2)] on 2^b - 1 levels
  (odd, so that 0 is exact), step sqrt(2) / (2^b - 2); the largest is rebuilt from the unit norm.
  The norm itself is not sent: every consumer (renderer, merge, refinement) normalises.
- log_scales and f_dc: each a per-submap range [lo, hi] (the data's own min and max, sent as
  float32, so nothing is clamped), `scale_bits` / `color_bits` levels, error <= step / 2.
- opacity: in the sigmoid domain (what the renderer uses), 2^b bins of [0, 1], decoded to the bin
  centre, error <= 2^-(b+1) in opacity; logits therefore come back within +-ln(2^(b+1) - 1)
  (6.24 at 8 bits), which the renderer cannot tell from saturated (it caps alpha at 0.99).

The Gaussians are sent in Morton (Z-curve) order of their quantised positions, and the positions
as deltas of their Morton codes: sorted codes of points on surfaces differ little, and LZMA2 (one
stream over all columns, each column split into byte planes) pays for what is left. The order of
the decoded Gaussians therefore differs from the input's; every attribute is permuted alike, and
the permutation is returned by `encode_gaussians(..., return_order=True)` for callers that keep
per-Gaussian arrays of their own. The server treats a submap's Gaussians as an unordered set
(merge concatenates and masks them; no per-Gaussian array travels beside them).

LZMA2 (stdlib `lzma`) rather than zstd: on the demo's 9 submaps (BENCHMARKS.md "Gaussian codec") it
is 7 % smaller than zstd at level 19 (11.64 vs 12.52 B a Gaussian, 12.95 at level 9), encodes
faster than zstd 19 there (7.7 vs 9.7 s for 431k Gaussians), bounds its output natively
(`max_length`) and needs no new dependency.

Layout (little-endian):

    b"CKGC" | u8 version | u8 flags | u32 N | u8 position, quat, scale, opacity, colour bits | u8 0
    | f32 bbox lo[3], hi[3] | f32 log-scale lo, hi | f32 f_dc lo, hi | u32 raw bytes | LZMA2 stream

The LZMA2 stream (raw: the filter chain `_FILTERS` is fixed by the codec version) holds `raw bytes`
(fixed by N and the bit widths, checked before decompressing) of byte planes: Morton deltas, the quaternion index, three quaternion components, three log-scales,
opacity, three colours, each column as ceil(bits / 8) planes of N bytes.
"""

from __future__ import annotations

import lzma
import math
import struct
from dataclasses import dataclass

import numpy as np

from cokoslam.transport.limits import WireError, WireLimits, require

MAGIC = b"CKGC"
WIRE_TENSOR = "gaussians.codec"  # the U8 tensor a submap message carries its block in (meta.gaussian_codec = "quantized")
CODEC_VERSION = 1
FIELDS = ("means", "quats", "log_scales", "opacity_logits", "f_dc")
_HEADER = struct.Struct("<4sBBI5BB6f2f2fI")
_FLAG_MORTON = 1
_KNOWN_FLAGS = _FLAG_MORTON
# (lowest, highest) bit width per attribute: Morton codes of 3 x 21 bits fill 63 bits of a uint64.
BIT_RANGES = {"position": (1, 21), "quat": (2, 15), "scale": (1, 16), "opacity": (1, 16), "color": (1, 16)}
_MAX_COORD_M = 1e6  # as the wire decoder: |coordinate| beyond which a value is corrupt
_LOG_SCALE_RANGE = (-50.0, 20.0)  # as the wire decoder
_MAX_ABS_F_DC = 1e6
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
# LZMA2 at preset 6 (8 MiB dictionary), raw: both ends know the chain, so no header is sent or trusted.
_FILTERS = ({"id": lzma.FILTER_LZMA2, "preset": 6},)


@dataclass(frozen=True)
class CodecSettings:
    """Bit widths per component and the Morton order. Defaults: see BENCHMARKS.md "Gaussian codec"."""

    position_bits: int = 16
    quat_bits: int = 10
    scale_bits: int = 8
    opacity_bits: int = 8
    color_bits: int = 8
    morton: bool = True

    def __post_init__(self) -> None:
        for name, (lo, hi) in BIT_RANGES.items():
            b = getattr(self, f"{name}_bits")
            if not (isinstance(b, int) and lo <= b <= hi):
                raise ValueError(f"{name}_bits must be an integer in [{lo}, {hi}], got {b!r}")


# ----------------------------------------------------------------------------------------------
# scalar quantisers
# ----------------------------------------------------------------------------------------------
def _levels(bits: int) -> int:
    return (1 << bits) - 1


def _quantize(x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float, bits: int) -> np.ndarray:
    """x in [lo, hi] -> integers in [0, 2^bits - 1], round to nearest (error <= step / 2)."""
    span = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    scale = np.where(span > 0, _levels(bits) / np.where(span > 0, span, 1.0), 0.0)
    q = np.rint((x.astype(np.float64) - lo) * scale)
    return np.clip(q, 0, _levels(bits)).astype(np.uint64)


def _dequantize(q: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float, bits: int) -> np.ndarray:
    step = (np.asarray(hi, np.float64) - np.asarray(lo, np.float64)) / _levels(bits)
    return (lo + q.astype(np.float64) * step).astype(np.float32)


def step_sizes(header: dict) -> dict[str, np.ndarray | float]:
    """The quantisation step of every attribute for a decoded header (`inspect`): the bound of the
    round trip is half of it (quats: of each smallest-three component; opacity: in sigmoid space)."""
    lo, hi = np.asarray(header["bbox_lo"], np.float64), np.asarray(header["bbox_hi"], np.float64)
    return {
        "means": (hi - lo) / _levels(header["position_bits"]),
        "quats": 2 * _INV_SQRT2 / (_levels(header["quat_bits"]) - 1),
        "log_scales": (header["log_scale_range"][1] - header["log_scale_range"][0]) / _levels(header["scale_bits"]),
        "opacity": 1.0 / (1 << header["opacity_bits"]),
        "f_dc": (header["f_dc_range"][1] - header["f_dc_range"][0]) / _levels(header["color_bits"]),
    }


# ----------------------------------------------------------------------------------------------
# quaternions: smallest three
# ----------------------------------------------------------------------------------------------
def encode_quats(quats: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """quats [N, 4] (any nonzero norm) -> (index of the largest |component| [N] uint8,
    the other three in order [N, 3] on 2^bits - 1 levels, the sign making the largest positive)."""
    q = quats.astype(np.float64)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if not (norm > 0).all():
        raise ValueError("a quaternion has zero norm")
    q = q / norm
    idx = np.argmax(np.abs(q), axis=1)
    rows = np.arange(len(q))
    q *= np.where(q[rows, idx] < 0, -1.0, 1.0)[:, None]
    others = np.stack([q[rows, (idx + k) % 4] for k in (1, 2, 3)], axis=1)  # cyclic: the same rule decodes
    half = (_levels(bits) - 1) // 2  # 2^(bits-1) - 1: levels -half..half, 0 exact
    comp = np.clip(np.rint(others / _INV_SQRT2 * half), -half, half) + half
    return idx.astype(np.uint8), comp.astype(np.uint64)


def decode_quats(idx: np.ndarray, comp: np.ndarray, bits: int) -> np.ndarray:
    """The inverse of `encode_quats`: unit quaternions [N, 4] float32 (wxyz). Any input in range
    gives a finite unit quaternion: the rebuilt largest component is sqrt(max(0, 1 - |others|^2))
    and the result is normalised again (the others alone have norm >= 1 when it is 0)."""
    half = (_levels(bits) - 1) // 2
    others = (comp.astype(np.float64) - half) * (_INV_SQRT2 / half)
    largest = np.sqrt(np.maximum(0.0, 1.0 - np.einsum("ij,ij->i", others, others)))
    q = np.empty((len(idx), 4), np.float64)
    rows = np.arange(len(idx))
    ii = idx.astype(np.int64)
    q[rows, ii] = largest
    for k in (1, 2, 3):
        q[rows, (ii + k) % 4] = others[:, k - 1]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Morton order
# ----------------------------------------------------------------------------------------------
_SPREAD = ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F), (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249))
_COMPACT = ((2, 0x10C30C30C30C30C3), (4, 0x100F00F00F00F00F), (8, 0x1F0000FF0000FF), (16, 0x1F00000000FFFF), (32, 0x1FFFFF))


def _spread3(v: np.ndarray) -> np.ndarray:
    """Bits b0 b1 b2 ... of v (< 2^21) to positions 0, 3, 6, ..."""
    x = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in _SPREAD:
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def _compact3(x: np.ndarray) -> np.ndarray:
    """The inverse of `_spread3`."""
    x = x.astype(np.uint64) & np.uint64(0x1249249249249249)
    for shift, mask in _COMPACT:
        x = (x | (x >> np.uint64(shift))) & np.uint64(mask)
    return x


def morton3(q: np.ndarray) -> np.ndarray:
    """q [N, 3] integers < 2^21 -> Morton codes [N] uint64 (x in bit 0)."""
    return _spread3(q[:, 0]) | (_spread3(q[:, 1]) << np.uint64(1)) | (_spread3(q[:, 2]) << np.uint64(2))


def unmorton3(codes: np.ndarray) -> np.ndarray:
    return np.stack([_compact3(codes >> np.uint64(k)) for k in range(3)], axis=1)


# ----------------------------------------------------------------------------------------------
# byte planes
# ----------------------------------------------------------------------------------------------
def _nbytes(bits: int) -> int:
    return (bits + 7) // 8


def _columns(settings: CodecSettings) -> list[tuple[str, int]]:
    """(column, bits) in payload order; each column is ceil(bits / 8) planes of N bytes."""
    s = settings
    morton_bits = 3 * s.position_bits
    cols = [("morton", morton_bits)] if s.morton else [(f"pos{k}", s.position_bits) for k in range(3)]
    cols += [("qidx", 2)] + [(f"quat{k}", s.quat_bits) for k in range(3)]
    cols += [(f"scale{k}", s.scale_bits) for k in range(3)] + [("opacity", s.opacity_bits)]
    cols += [(f"color{k}", s.color_bits) for k in range(3)]
    return cols


def raw_size(n: int, settings: CodecSettings) -> int:
    """Bytes of the uncompressed planes for n Gaussians."""
    return n * sum(_nbytes(b) for _, b in _columns(settings))


def _planes(v: np.ndarray, bits: int) -> bytes:
    """Integers [N] -> ceil(bits/8) planes of N bytes, least significant first."""
    le = v.astype("<u8").view(np.uint8).reshape(-1, 8)
    return np.ascontiguousarray(le[:, : _nbytes(bits)].T).tobytes()


def _unplanes(buf: memoryview, n: int, bits: int) -> np.ndarray:
    w = _nbytes(bits)
    planes = np.frombuffer(buf, dtype=np.uint8, count=w * n).reshape(w, n)
    out = np.zeros(n, np.uint64)
    for k in range(w):
        out |= planes[k].astype(np.uint64) << np.uint64(8 * k)
    return out


# ----------------------------------------------------------------------------------------------
# encode
# ----------------------------------------------------------------------------------------------
def _check_raw(raw: dict[str, np.ndarray]) -> int:
    missing = [f for f in FIELDS if f not in raw]
    if missing:
        raise ValueError(f"Gaussian attributes lack {missing}")
    n = int(np.asarray(raw["means"]).shape[0])
    for name, shape in (("means", (n, 3)), ("quats", (n, 4)), ("log_scales", (n, 3)), ("opacity_logits", (n,)), ("f_dc", (n, 3))):
        a = np.asarray(raw[name])
        if a.shape != shape:
            raise ValueError(f"{name} has shape {list(a.shape)}, expected {list(shape)}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name} holds NaN or Inf")
    return n


def _f32_bounds(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 bounds that still contain [lo, hi] (float64 input may round inwards)."""
    lo32, hi32 = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    lo32 = np.where(lo32 > lo, np.nextafter(lo32, np.float32(-np.inf)), lo32).astype(np.float32)
    hi32 = np.where(hi32 < hi, np.nextafter(hi32, np.float32(np.inf)), hi32).astype(np.float32)
    return lo32, hi32


def _range(a: np.ndarray) -> tuple[float, float]:
    """[lo, hi] as float32 that still contain every value of a."""
    if a.size == 0:
        return 0.0, 0.0
    lo, hi = _f32_bounds(np.float64(a.min()), np.float64(a.max()))
    return float(lo), float(hi)


def encode_gaussians(raw: dict[str, np.ndarray], settings: CodecSettings = CodecSettings(), *, return_order: bool = False):
    """Encode raw Gaussian attributes (module docstring); with `return_order`, also the permutation
    `order` [N] int64 such that decoded[i] approximates raw[order[i]]."""
    n = _check_raw(raw)
    s = settings
    means = np.asarray(raw["means"], np.float64)
    lo, hi = _f32_bounds(means.min(0), means.max(0)) if n else (np.zeros(3, np.float32), np.zeros(3, np.float32))
    if (np.abs(np.concatenate([lo, hi])) > _MAX_COORD_M).any():
        raise ValueError(f"Gaussian means beyond {_MAX_COORD_M:g} m")
    qpos = _quantize(means, lo.astype(np.float64), hi.astype(np.float64), s.position_bits)
    if s.morton:
        codes = morton3(qpos)
        order = np.argsort(codes, kind="stable")
        codes = codes[order]
        qpos = qpos[order]
    else:
        order = np.arange(n)
    ls_lo, ls_hi = _range(np.asarray(raw["log_scales"]))
    if n and not (_LOG_SCALE_RANGE[0] <= ls_lo and ls_hi <= _LOG_SCALE_RANGE[1]):
        raise ValueError(f"log_scales outside {_LOG_SCALE_RANGE}")
    fd_lo, fd_hi = _range(np.asarray(raw["f_dc"]))
    if max(abs(fd_lo), abs(fd_hi)) > _MAX_ABS_F_DC:
        raise ValueError(f"|f_dc| beyond {_MAX_ABS_F_DC:g}")
    qidx, qcomp = encode_quats(np.asarray(raw["quats"])[order], s.quat_bits) if n else (np.zeros(0, np.uint8), np.zeros((0, 3), np.uint64))
    qscale = _quantize(np.asarray(raw["log_scales"])[order], ls_lo, ls_hi, s.scale_bits)
    alpha = 1.0 / (1.0 + np.exp(-np.asarray(raw["opacity_logits"], np.float64)[order]))
    qop = np.clip(np.floor(alpha * (1 << s.opacity_bits)), 0, _levels(s.opacity_bits)).astype(np.uint64)
    qcol = _quantize(np.asarray(raw["f_dc"])[order], fd_lo, fd_hi, s.color_bits)

    if s.morton:
        deltas = np.diff(codes, prepend=np.uint64(0)) if n else codes
        streams = [(deltas, 3 * s.position_bits)]
    else:
        streams = [(qpos[:, k], s.position_bits) for k in range(3)]
    streams += [(qidx, 2)] + [(qcomp[:, k], s.quat_bits) for k in range(3)]
    streams += [(qscale[:, k], s.scale_bits) for k in range(3)] + [(qop, s.opacity_bits)]
    streams += [(qcol[:, k], s.color_bits) for k in range(3)]
    body = b"".join(_planes(v, b) for v, b in streams)
    assert len(body) == raw_size(n, s)
    compressed = lzma.compress(body, format=lzma.FORMAT_RAW, filters=_FILTERS)
    header = _HEADER.pack(MAGIC, CODEC_VERSION, _FLAG_MORTON if s.morton else 0, n, s.position_bits, s.quat_bits, s.scale_bits,
                          s.opacity_bits, s.color_bits, 0, *lo, *hi, ls_lo, ls_hi, fd_lo, fd_hi, len(body))
    data = header + compressed
    return (data, order.astype(np.int64)) if return_order else data


# ----------------------------------------------------------------------------------------------
# decode (hostile input)
# ----------------------------------------------------------------------------------------------
def inspect(data: bytes | memoryview, limits: WireLimits = WireLimits()) -> dict:
    """Parse and check the fixed header; no decompression. Raises WireError."""
    require(isinstance(data, (bytes, bytearray, memoryview)), "bad_codec", "Gaussian block is not bytes")
    require(len(data) <= limits.max_message_bytes, "too_large", f"Gaussian block of {len(data)} bytes exceeds {limits.max_message_bytes}")
    require(len(data) >= _HEADER.size, "truncated", f"Gaussian block of {len(data)} bytes is shorter than its {_HEADER.size}-byte header")
    f = _HEADER.unpack_from(data, 0)
    magic, version, flags, n = f[0], f[1], f[2], f[3]
    require(magic == MAGIC, "bad_codec", "Gaussian block has the wrong magic bytes")
    require(version == CODEC_VERSION, "bad_version", f"Gaussian codec version {version}, expected {CODEC_VERSION}")
    require(flags & ~_KNOWN_FLAGS == 0, "bad_codec", f"unknown Gaussian codec flags {flags:#x}")
    require(n <= limits.max_gaussians, "too_large", f"{n} Gaussians exceed the cap of {limits.max_gaussians}")
    bits = dict(zip(("position", "quat", "scale", "opacity", "color"), f[4:9]))
    for name, b in bits.items():
        lo_b, hi_b = BIT_RANGES[name]
        require(lo_b <= b <= hi_b, "bad_codec", f"{name} bit width {b} outside [{lo_b}, {hi_b}]")
    require(f[9] == 0, "bad_codec", "reserved header byte is not 0")
    floats = np.array(f[10:20], np.float64)
    require(bool(np.isfinite(floats).all()), "non_finite", "Gaussian block header holds NaN or Inf")
    lo, hi, ls, fd = floats[0:3], floats[3:6], floats[6:8], floats[8:10]
    require(bool((lo <= hi).all()) and ls[0] <= ls[1] and fd[0] <= fd[1], "bad_codec", "a range of the Gaussian block has lo > hi")
    require(bool((np.abs(floats[:6]) <= _MAX_COORD_M).all()), "bad_value", f"Gaussian bounding box beyond {_MAX_COORD_M:g} m")
    require(_LOG_SCALE_RANGE[0] <= ls[0] and ls[1] <= _LOG_SCALE_RANGE[1], "bad_value", f"log-scale range outside {list(_LOG_SCALE_RANGE)}")
    require(bool((np.abs(fd) <= _MAX_ABS_F_DC).all()), "bad_value", f"f_dc range beyond {_MAX_ABS_F_DC:g}")
    settings = CodecSettings(bits["position"], bits["quat"], bits["scale"], bits["opacity"], bits["color"], bool(flags & _FLAG_MORTON))
    expected = raw_size(n, settings)
    require(f[20] == expected, "bad_size", f"Gaussian block declares {f[20]} raw bytes, {n} Gaussians at these widths make {expected}")
    return {"n": n, "settings": settings, "raw_bytes": expected, "bbox_lo": lo, "bbox_hi": hi, "log_scale_range": tuple(ls),
            "f_dc_range": tuple(fd), **{f"{k}_bits": v for k, v in bits.items()}}


def _inflate(blob: memoryview, expected: int) -> bytes:
    """Decompress the LZMA2 stream into exactly `expected` bytes. The filter chain is ours, not the
    sender's (raw format: no header that could ask for a larger dictionary), so the decoder holds
    its 8 MiB dictionary plus at most `expected` bytes of output, whatever the input."""
    dec = lzma.LZMADecompressor(format=lzma.FORMAT_RAW, filters=_FILTERS)
    try:
        out = dec.decompress(bytes(blob), max_length=expected)
        if not dec.eof and len(out) == expected:  # full: is there more output, or only the end marker?
            require(not dec.decompress(b"", max_length=1), "too_large", f"Gaussian block inflates past its declared {expected} bytes")
    except lzma.LZMAError as exc:
        raise WireError("bad_codec", f"Gaussian block does not decompress ({str(exc)[:80]})") from None
    require(dec.eof, "truncated", "Gaussian block's LZMA2 stream is truncated")
    require(not dec.unused_data, "bad_codec", f"{len(dec.unused_data)} bytes after the Gaussian block's LZMA2 stream")
    require(len(out) == expected, "bad_size", f"Gaussian block inflates to {len(out)} bytes, expected {expected}")
    return out


def decode_gaussians(data: bytes | memoryview, limits: WireLimits = WireLimits()) -> dict[str, np.ndarray]:
    """Validate and decode a Gaussian block into raw float32 attributes (FIELDS); raises WireError."""
    h = inspect(data, limits)
    n, s = h["n"], h["settings"]
    body = memoryview(_inflate(memoryview(data)[_HEADER.size :], h["raw_bytes"]))
    cols, off = {}, 0
    for name, bits in _columns(s):
        v = _unplanes(body[off:], n, bits)
        off += _nbytes(bits) * n
        require(not n or int(v.max()) <= (1 << bits) - 1, "bad_value", f"Gaussian column {name} exceeds {bits} bits")
        cols[name] = v
    if s.morton:
        codes = np.cumsum(cols["morton"], dtype=np.uint64)
        ordered = bool((codes[1:] >= codes[:-1]).all()) if n > 1 else True  # a wrap past 2^64 breaks the order
        require(ordered and (not n or int(codes[-1]) < 1 << (3 * s.position_bits)), "bad_value", "Morton codes overflow the position grid")
        qpos = unmorton3(codes)
    else:
        qpos = np.stack([cols[f"pos{k}"] for k in range(3)], axis=1)
    half = (_levels(s.quat_bits) - 1) // 2
    qcomp = np.stack([cols[f"quat{k}"] for k in range(3)], axis=1)
    require(bool((cols["qidx"] <= 3).all()) and bool((qcomp <= 2 * half).all()), "bad_value", "a smallest-three quaternion code is out of range")
    alpha = (cols["opacity"].astype(np.float64) + 0.5) / (1 << s.opacity_bits)
    out = {
        "means": _dequantize(qpos, h["bbox_lo"], h["bbox_hi"], s.position_bits).reshape(n, 3),
        "quats": decode_quats(cols["qidx"], qcomp, s.quat_bits).reshape(n, 4),
        "log_scales": _dequantize(np.stack([cols[f"scale{k}"] for k in range(3)], axis=1), *h["log_scale_range"], s.scale_bits).reshape(n, 3),
        "opacity_logits": (np.log(alpha) - np.log1p(-alpha)).astype(np.float32),
        "f_dc": _dequantize(np.stack([cols[f"color{k}"] for k in range(3)], axis=1), *h["f_dc_range"], s.color_bits).reshape(n, 3),
    }
    assert all(np.isfinite(a).all() for a in out.values())  # every code in range decodes to finite values
    return out
