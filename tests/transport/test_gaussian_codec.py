"""The quantized Gaussian codec: round-trip bounds (the bound is half the step), order, smallest-three
edge cases, degenerate boxes, hostile input (every rule gives WireError with its reason), and a
decoded submap renders close to the original."""

from __future__ import annotations

import lzma
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cokoslam.transport import gaussian_codec as gc
from cokoslam.transport.gaussian_codec import CodecSettings, decode_gaussians, decode_quats, encode_gaussians, encode_quats, inspect
from cokoslam.transport.limits import WireError, WireLimits


def synthetic(n: int, seed: int = 0, extent: float = 5.0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "means": (rng.uniform(-1, 1, (n, 3)) * extent).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32),
        "log_scales": rng.uniform(-7, -2, (n, 3)).astype(np.float32),
        "opacity_logits": rng.uniform(-3, 12, n).astype(np.float32),
        "f_dc": rng.uniform(-2.5, 1.5, (n, 3)).astype(np.float32),
    }


def unit_canonical(q: np.ndarray) -> np.ndarray:
    q = q.astype(np.float64) / np.linalg.norm(q, axis=1, keepdims=True)
    idx = np.argmax(np.abs(q), axis=1)
    return q * np.where(q[np.arange(len(q)), idx] < 0, -1.0, 1.0)[:, None]


def check_bounds(raw: dict, s: CodecSettings = CodecSettings()) -> None:
    data, order = encode_gaussians(raw, s, return_order=True)
    out = decode_gaussians(data)
    steps = gc.step_sizes(inspect(data))
    n = len(raw["means"])
    assert sorted(order.tolist()) == list(range(n))
    for name, a in out.items():
        assert a.dtype == np.float32 and a.shape == np.asarray(raw[name]).shape and np.isfinite(a).all()
    f32 = 1e-6  # float32 rounding of the decoded value, relative
    ref = {k: np.asarray(v, np.float64)[order] for k, v in raw.items()}
    assert (np.abs(out["means"] - ref["means"]) <= steps["means"] / 2 + f32 * (1 + np.abs(ref["means"]))).all()
    assert (np.abs(out["log_scales"] - ref["log_scales"]) <= steps["log_scales"] / 2 + f32 * (1 + np.abs(ref["log_scales"]))).all()
    assert (np.abs(out["f_dc"] - ref["f_dc"]) <= steps["f_dc"] / 2 + f32 * (1 + np.abs(ref["f_dc"]))).all()
    alpha = 1 / (1 + np.exp(-ref["opacity_logits"]))
    alpha_out = 1 / (1 + np.exp(-out["opacity_logits"].astype(np.float64)))
    assert (np.abs(alpha_out - alpha) <= steps["opacity"] / 2 + 1e-6).all()
    if n:
        q_in, q_out = unit_canonical(ref["quats"]), out["quats"].astype(np.float64)
        assert np.allclose(np.linalg.norm(q_out, axis=1), 1, atol=1e-6)
        # each of the three sent components within half a step, the rebuilt one from the unit norm: |dq| <= 2 x 3 half-steps
        assert (np.abs(q_out - q_in).max(1) <= 3 * steps["quats"] + 1e-6).all()


# ---------------------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("s", [CodecSettings(), CodecSettings(position_bits=12, quat_bits=8, color_bits=6, scale_bits=6, opacity_bits=6),
                               CodecSettings(position_bits=21, quat_bits=15, scale_bits=16, opacity_bits=16, color_bits=16),
                               CodecSettings(position_bits=1, quat_bits=2, scale_bits=1, opacity_bits=1, color_bits=1), CodecSettings(morton=False)])
def test_round_trip_within_half_a_step(s):
    check_bounds(synthetic(3000, seed=1), s)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(0, 200), seed=st.integers(0, 2**31), extent=st.sampled_from([0.0, 1e-6, 0.01, 3.0, 1e3]),
       pbits=st.integers(1, 21), qbits=st.integers(2, 15), cbits=st.integers(1, 16), morton=st.booleans())
def test_round_trip_property(n, seed, extent, pbits, qbits, cbits, morton):
    s = CodecSettings(position_bits=pbits, quat_bits=qbits, scale_bits=cbits, opacity_bits=cbits, color_bits=cbits, morton=morton)
    check_bounds(synthetic(n, seed, extent), s)


def test_order_is_one_permutation_for_every_attribute():
    raw = synthetic(500, seed=3)
    raw["f_dc"][:, 0] = np.arange(500, dtype=np.float32) / 100  # a tag per Gaussian, exact at 16 bits
    raw["log_scales"][:, 1] = -7 + np.arange(500, dtype=np.float32) / 100
    data, order = encode_gaussians(raw, CodecSettings(color_bits=16, scale_bits=16), return_order=True)
    out = decode_gaussians(data)
    assert not (order == np.arange(500)).all()  # Morton order moved them
    tag = np.rint(out["f_dc"][:, 0] * 100).astype(int)
    assert (tag == order).all()
    assert (np.rint((out["log_scales"][:, 1] + 7) * 100).astype(int) == order).all()
    assert np.abs(out["means"] - raw["means"][order]).max() < 1e-3


def test_morton_order_is_sorted_and_inverts():
    rng = np.random.default_rng(0)
    q = rng.integers(0, 1 << 21, (2000, 3)).astype(np.uint64)
    assert (gc.unmorton3(gc.morton3(q)) == q).all()
    assert int(gc.morton3(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], np.uint64))[2]) == 4


# ---------------------------------------------------------------------------------------------- smallest three
@pytest.mark.parametrize("q", [
    [1, 0, 0, 0], [-1, 0, 0, 0], [0, 0, 0, -1], [0, 0.6, -0.8, 0], [-0.1, -0.9, 0.3, 0.2],
    [0.5, 0.5, 0.5, 0.5], [-0.5, 0.5, -0.5, 0.5],  # every component the largest: ties
    [0.70710678, 0.70710677, 0, 0], [1e-8, 1, 1e-8, -1e-8], [3.0, 0, 0, 4.0],  # near-identical, unnormalised
])
@pytest.mark.parametrize("bits", [2, 10, 12, 15])
def test_smallest_three_edge_cases(q, bits):
    q = np.array([q], np.float64)
    idx, comp = encode_quats(q, bits)
    out = decode_quats(idx, comp, bits).astype(np.float64)
    ref = unit_canonical(q)
    step = 2 / math.sqrt(2) / ((1 << bits) - 2)
    assert abs(np.linalg.norm(out) - 1) < 1e-6
    assert np.abs(out - ref).max() <= 3 * step + 1e-6
    cos = abs(float((out @ ref.T)[0, 0]))  # the same rotation: 1 - |cos| <= |dq|^2 / 2
    assert cos >= 1 - 18 * step * step - 1e-6
    if np.count_nonzero(np.abs(ref) > 1e-6) == 1:  # axis-aligned: exact (0 is a level)
        assert np.allclose(out, ref, atol=1e-7)


def test_smallest_three_largest_is_positive_and_zero_norm_refused():
    q = np.array([[-0.9, 0.1, 0.3, 0.3]])
    idx, comp = encode_quats(q, 10)
    assert idx[0] == 0 and decode_quats(idx, comp, 10)[0, 0] > 0
    with pytest.raises(ValueError, match="zero norm"):
        encode_quats(np.zeros((1, 4)), 10)


# ---------------------------------------------------------------------------------------------- degenerate
@pytest.mark.parametrize("n", [0, 1, 2])
def test_tiny_and_empty(n):
    check_bounds(synthetic(n, seed=5))


def test_all_at_one_point_is_exact():
    raw = synthetic(50, seed=6)
    raw["means"][:] = np.float32([1.25, -3.5, 7.0])
    raw["log_scales"][:] = -4.0
    raw["f_dc"][:] = 0.3
    out = decode_gaussians(encode_gaussians(raw))
    assert (out["means"] == raw["means"]).all()
    assert (out["log_scales"] == np.float32(-4.0)).all() and (out["f_dc"] == np.float32(0.3)).all()


def test_encoder_refuses_bad_input():
    raw = synthetic(10)
    with pytest.raises(ValueError, match="shape"):
        encode_gaussians({**raw, "f_dc": raw["f_dc"][:5]})
    bad = {**raw, "means": raw["means"].copy()}
    bad["means"][0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        encode_gaussians(bad)
    with pytest.raises(ValueError, match="bits"):
        CodecSettings(position_bits=22)


# ---------------------------------------------------------------------------------------------- hostile input
def header_fields(data: bytes) -> list:
    return list(gc._HEADER.unpack_from(data, 0))


def with_header(data: bytes, **changes) -> bytes:
    f = header_fields(data)
    names = ["magic", "version", "flags", "n", "pbits", "qbits", "sbits", "obits", "cbits", "reserved"] + [f"f{i}" for i in range(10)] + ["raw"]
    for k, v in changes.items():
        f[names.index(k)] = v
    return gc._HEADER.pack(*f) + data[gc._HEADER.size :]


def reason(data, limits: WireLimits = WireLimits()) -> str:
    with pytest.raises(WireError) as e:
        decode_gaussians(data, limits)
    return e.value.reason


@pytest.fixture(scope="module")
def block() -> bytes:
    return encode_gaussians(synthetic(400, seed=7))


def test_hostile_header(block):
    assert reason(b"") == "truncated"
    assert reason(block[:20]) == "truncated"
    assert reason(b"XXXX" + block[4:]) == "bad_codec"
    assert reason(with_header(block, version=2)) == "bad_version"
    assert reason(with_header(block, flags=0x81)) == "bad_codec"
    assert reason(with_header(block, reserved=1)) == "bad_codec"
    assert reason(with_header(block, n=401)) == "bad_size"  # count does not match the declared raw size
    assert reason(with_header(block, raw=header_fields(block)[-1] + 1)) == "bad_size"
    assert reason(block, WireLimits(max_gaussians=399)) == "too_large"
    assert reason(block, WireLimits(max_message_bytes=len(block) - 1)) == "too_large"
    for field, bad in (("pbits", 0), ("pbits", 22), ("qbits", 1), ("qbits", 16), ("sbits", 17), ("obits", 0), ("cbits", 255)):
        assert reason(with_header(block, **{field: bad})) == "bad_codec", field
    assert reason(with_header(block, f0=float("nan"))) == "non_finite"
    assert reason(with_header(block, f7=float("inf"))) == "non_finite"
    assert reason(with_header(block, f0=10.0, f3=-10.0)) == "bad_codec"  # lo > hi
    assert reason(with_header(block, f0=-2e6)) == "bad_value"
    assert reason(with_header(block, f6=-60.0)) == "bad_value"  # log-scale range
    assert reason(with_header(block, f9=2e6)) == "bad_value"
    assert decode_gaussians(bytearray(block))["means"].shape == decode_gaussians(memoryview(block))["means"].shape == (400, 3)
    with pytest.raises(WireError):
        decode_gaussians("not bytes")  # type: ignore[arg-type]


def test_hostile_stream(block):
    h = gc._HEADER.size
    assert reason(block[:-1]) == "truncated"
    assert reason(block[: h + 10]) in ("truncated", "bad_codec")
    assert reason(block + b"\x00") == "bad_codec"  # bytes after the stream
    assert reason(block[:h] + bytes(len(block) - h)) in ("bad_codec", "truncated", "bad_size")
    # a stream of the right declared size whose values break the column widths
    n = 400
    s = CodecSettings()
    planes = bytearray(gc.raw_size(n, s))
    off = sum(gc._nbytes(b) for _, b in gc._columns(s)[:1]) * n
    planes[off] = 4  # quaternion index 4
    forged = block[:h] + lzma.compress(bytes(planes), format=lzma.FORMAT_RAW, filters=gc._FILTERS)
    assert reason(forged) == "bad_value"
    planes = bytearray(gc.raw_size(n, s))
    planes[off + 2 * n] = 0xFF  # quat0's high-byte plane, Gaussian 0: a 10-bit code must be <= 1022
    assert reason(block[:h] + lzma.compress(bytes(planes), format=lzma.FORMAT_RAW, filters=gc._FILTERS)) == "bad_value"
    planes = bytearray(gc.raw_size(n, s))
    planes[5 * n + 1 : 5 * n + 4] = b"\xff\xff\xff"  # Morton deltas of Gaussians 1-3, bits 40-47: each < 2^48, their sum is not
    assert reason(block[:h] + lzma.compress(bytes(planes), format=lzma.FORMAT_RAW, filters=gc._FILTERS)) == "bad_value"


def test_zip_bomb_is_bounded(block):
    """A stream inflating far past its declared size is refused without inflating it all."""
    import tracemalloc

    h = gc._HEADER.size
    bomb = lzma.compress(bytes(200 * 1024 * 1024), format=lzma.FORMAT_RAW, filters=gc._FILTERS)
    assert len(bomb) < 100_000
    tracemalloc.start()
    try:
        assert reason(block[:h] + bomb) == "too_large"
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 * 1024 * 1024


def test_decoded_values_always_finite_at_extreme_codes():
    """All-ones codes (the largest of every column) decode to finite values within the header's ranges."""
    n, s = 64, CodecSettings(morton=False, opacity_bits=16)
    raw = synthetic(n)
    raw["opacity_logits"][:] = 40.0  # saturated: sigmoid == 1 in float64
    data = encode_gaussians(raw, s)
    out = decode_gaussians(data)
    assert np.isfinite(out["opacity_logits"]).all() and out["opacity_logits"].max() < 12.0


# ---------------------------------------------------------------------------------------------- rendering
def test_decoded_submap_renders_close():
    """A tiny synthetic submap (4000 Gaussians, 160x120) against a target image (its fp32 render plus
    noise, 34.7 dB): the decoded map loses 0.0047 dB against fp32 (measured when written; the bound
    is 0.01 dB), and its render is 64.2 dB from the fp32 render (bound 58 dB); a coarse setting loses
    9.3 dB, so the test can tell."""
    torch = pytest.importorskip("torch")
    from cokoslam.agent.rendering import render_gaussians
    from cokoslam.rasterizer import RasterSettings
    from cokoslam.evaluation.image import psnr
    from cokoslam.gaussians.model import GaussianModel
    from cokoslam.types import Intrinsics

    rng = np.random.default_rng(11)
    n = 4000
    raw = {
        "means": np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n), rng.uniform(2.5, 4.0, n)]).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32),
        "log_scales": rng.uniform(-4.5, -2.5, (n, 3)).astype(np.float32),
        "opacity_logits": rng.uniform(-1, 4, n).astype(np.float32),
        "f_dc": rng.uniform(-1.7, 1.7, (n, 3)).astype(np.float32),
    }
    intr = Intrinsics(fx=120.0, fy=120.0, cx=80.0, cy=60.0, width=160, height=120)

    def render(r):
        m = GaussianModel.from_raw({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in r.items()})
        with torch.no_grad():
            return render_gaussians(m.means, m.quats, m.scales, m.opacities, m.colors, intr, torch.eye(4), RasterSettings()).rgb.clamp(0, 1)

    ref = render(raw)
    target = (ref + torch.from_numpy(np.random.default_rng(1).normal(0, 0.02, ref.shape).astype(np.float32))).clamp(0, 1)
    decoded = render(decode_gaussians(encode_gaussians(raw)))
    coarse = render(decode_gaussians(encode_gaussians(raw, CodecSettings(position_bits=6, quat_bits=4, scale_bits=3, opacity_bits=3, color_bits=3))))
    assert psnr(ref, target) - psnr(decoded, target) <= 0.01
    assert psnr(decoded, ref) >= 58.0
    assert psnr(ref, target) - psnr(coarse, target) >= 1.0


# ---------------------------------------------------------------------------------------------- on the wire
def wire_submap(n: int = 300, mode: str = "rd"):
    from cokoslam.transport.messages import SubmapMessage
    from cokoslam.types import Intrinsics

    rng = np.random.default_rng(21)
    k = 2
    poses = np.repeat(np.eye(4)[None], k, 0)
    return SubmapMessage(run_id="run-1", agent_id=1, submap_id=3, mode=mode, intrinsics=Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48),
                         gaussians=synthetic(n, seed=22), keyframe_ids=np.array([4, 9]), keyframe_poses=poses,
                         keyframe_features=rng.normal(size=(k, 16)).astype(np.float32),
                         point_cloud=rng.normal(size=(20, 6)).astype(np.float32) if mode == "pcd" else None)


def reframed(data: bytes, meta_change=None, tensors_change=None) -> bytes:
    """Re-encode a message after changing its meta or tensors (re-hashed, as an attacker would)."""
    from safetensors.numpy import load, save

    from cokoslam.transport.frame import PREFIX, pack_frame, parse_header

    header, payload = parse_header(data)
    meta, tensors = dict(header["meta"]), dict(load(bytes(payload)))
    if meta_change:
        meta_change(meta)
    if tensors_change:
        tensors_change(tensors)
    return pack_frame(header["kind"], header["run_id"], header["agent_id"], header["submap_id"], meta, save(tensors))


@pytest.mark.parametrize("mode", ["rd", "pcd"])
def test_wire_option_round_trip(mode):
    from cokoslam.transport.frame import parse_header
    from cokoslam.transport.wire import decode, encode

    msg = wire_submap(mode=mode)
    data = encode(msg, gaussian_codec="quantized")
    assert parse_header(data)[0]["meta"]["gaussian_codec"] == "quantized"
    assert "gaussian_codec" not in parse_header(encode(msg))[0]["meta"]  # float messages unchanged
    out = decode(data)
    assert out.n_gaussians == msg.n_gaussians and (out.keyframe_ids == msg.keyframe_ids).all()
    _, order = encode_gaussians(msg.gaussians, return_order=True)
    assert np.abs(out.gaussians["means"] - msg.gaussians["means"][order]).max() < 1e-3
    assert len(data) < len(encode(msg)) - 30 * msg.n_gaussians
    with pytest.raises(ValueError, match="gaussian_codec"):
        encode(msg, gaussian_codec="zip")


def test_wire_option_hostile():
    from cokoslam.transport.wire import WireError, decode, encode

    data = encode(wire_submap(), gaussian_codec="quantized")
    float_data = encode(wire_submap())

    def wire_reason(d, limits=WireLimits()):
        with pytest.raises(WireError) as e:
            decode(d, limits)
        return e.value.reason

    assert wire_reason(reframed(data, meta_change=lambda m: m.update(gaussian_codec="lzma"))) == "bad_header"
    assert wire_reason(reframed(data, meta_change=lambda m: m.update(gaussian_codec=["quantized"]))) == "bad_header"
    assert wire_reason(reframed(float_data, meta_change=lambda m: m.update(gaussian_codec="quantized"))) == "missing_tensor"
    assert wire_reason(reframed(data, meta_change=lambda m: m.pop("gaussian_codec"))) == "missing_tensor"
    assert wire_reason(reframed(data, tensors_change=lambda t: t.update({"gaussians.means": np.zeros((300, 3), np.float32)}))) == "bad_payload"
    assert wire_reason(reframed(data, tensors_change=lambda t: t.update({gc.WIRE_TENSOR: t[gc.WIRE_TENSOR].astype(np.float32)}))) == "bad_dtype"
    assert wire_reason(reframed(data, tensors_change=lambda t: t.update({gc.WIRE_TENSOR: t[gc.WIRE_TENSOR][:-3]}))) == "truncated"
    assert wire_reason(data, WireLimits(max_gaussians=299)) == "too_large"


def test_agent_writer_and_config_pass_the_codec_down(tmp_path):
    from cokoslam.agent.run import SubmapWriter
    from cokoslam.config.loader import load_config
    from cokoslam.transport.wire import decode

    cfg = load_config()  # the default
    assert cfg.transport.gaussian_codec == "quantized"
    assert load_config(overrides=["transport.gaussian_codec=float"]).transport.gaussian_codec == "float"
    writer = SubmapWriter(tmp_path, cfg.transport.precision, None, cfg.transport.gaussian_codec)
    msg = wire_submap()
    data = writer(msg)
    assert decode((tmp_path / "submap_0003.coko").read_bytes()).n_gaussians == msg.n_gaussians
    assert writer.bytes["payload"] + writer.bytes["framing"] == len(data) < 20 * msg.n_gaussians + 2000
