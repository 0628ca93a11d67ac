"""Wire format: round trips, and every malformed input rejected with its reason before use."""

import json
import struct

import cv2
import numpy as np
import pytest
from safetensors.numpy import save as st_save

from cokoslam.transport import wire
from cokoslam.transport.messages import AckMessage, DoneMessage, HeartbeatMessage, PoseCorrectionMessage, SubmapMessage
from cokoslam.transport.wire import WireError, WireLimits, decode, encode, split_sizes
from cokoslam.types import Intrinsics

INTR = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)


def submap(mode="rd", n=50, k=3, seed=0) -> SubmapMessage:
    rng = np.random.default_rng(seed)
    poses = np.repeat(np.eye(4)[None], k, 0)
    poses[:, :3, 3] = rng.normal(size=(k, 3))
    depth_png = None
    cloud = None
    if mode == "cd":
        ok, buf = cv2.imencode(".png", (rng.random((48, 64)) * 5000).astype(np.uint16))
        depth_png = buf.tobytes()
    if mode == "pcd":
        cloud = rng.normal(size=(200, 6)).astype(np.float32)
    return SubmapMessage(
        run_id="run-1",
        agent_id=1,
        submap_id=4,
        mode=mode,
        intrinsics=INTR,
        gaussians={
            "means": rng.normal(size=(n, 3)).astype(np.float32),
            "quats": rng.normal(size=(n, 4)).astype(np.float32),
            "log_scales": rng.normal(size=(n, 3)).astype(np.float32) - 4,
            "opacity_logits": rng.normal(size=n).astype(np.float32),
            "f_dc": rng.normal(size=(n, 3)).astype(np.float32),
        },
        keyframe_ids=np.array([10, 12, 17][:k], dtype=np.int64),
        keyframe_poses=poses,
        keyframe_features=rng.normal(size=(k, 384)).astype(np.float32),
        depth_png=depth_png,
        depth_scale=1000.0,
        point_cloud=cloud,
    )


@pytest.mark.parametrize("mode", ["rd", "cd", "pcd"])
def test_submap_round_trip(mode):
    msg = submap(mode)
    out = decode(encode(msg))
    assert isinstance(out, SubmapMessage) and out.mode == mode and out.submap_id == 4 and out.agent_id == 1
    for k in msg.gaussians:
        assert np.array_equal(out.gaussians[k], msg.gaussians[k])
    assert np.array_equal(out.keyframe_poses, msg.keyframe_poses)
    assert np.array_equal(out.keyframe_ids, msg.keyframe_ids)
    assert out.intrinsics == INTR
    assert out.depth_png == msg.depth_png
    if mode == "pcd":
        assert np.array_equal(out.point_cloud, msg.point_cloud)


def test_fp16_halves_gaussian_bytes_and_stays_close():
    msg = submap(n=2000)
    b32, b16 = encode(msg, "fp32"), encode(msg, "fp16")
    assert len(b16) < 0.6 * len(b32)
    out = decode(b16)
    assert np.allclose(out.gaussians["means"], msg.gaussians["means"], atol=2e-3, rtol=1e-3)
    assert out.gaussians["means"].dtype == np.float32
    assert np.array_equal(out.keyframe_poses, msg.keyframe_poses)  # poses always float64


def test_small_messages_round_trip():
    for msg in [
        DoneMessage("r", 2, n_submaps=5, frames=300),
        AckMessage("r", 2, 3, "sha256:" + "0" * 64),
        HeartbeatMessage("r", 0, 17, "mapping"),
        PoseCorrectionMessage("r", 1, np.arange(3), np.repeat(np.eye(4)[None], 3, 0), merged=True),
    ]:
        out = decode(encode(msg))
        assert type(out) is type(msg) and out.run_id == "r"
    assert decode(encode(DoneMessage("r", 2, 5, 300))).n_submaps == 5


def test_split_sizes_adds_up():
    data = encode(submap())
    framing, payload = split_sizes(data)
    assert framing + payload == len(data) and framing < 1024 and payload > 50 * 56


def reframe(header: dict, payload: bytes, rehash: bool = True) -> bytes:
    if rehash:
        header["payload_bytes"] = len(payload)
        header["content_hash"] = wire.content_hash(header["meta"], payload)
    h = json.dumps(header).encode()
    return struct.pack("<4sBI", b"COKO", 1, len(h)) + h + payload


def unpack(data: bytes) -> tuple[dict, bytes]:
    _, _, n = struct.unpack_from("<4sBI", data, 0)
    return json.loads(data[9 : 9 + n]), data[9 + n :]


def tampered_tensors(mutate) -> bytes:
    """Re-encode a valid submap after mutating its tensor dict (and re-hash, as an attacker would)."""
    header, payload = unpack(encode(submap()))
    from safetensors.numpy import load

    tensors = dict(load(payload))
    mutate(tensors)
    return reframe(header, st_save(tensors))


def reason(data: bytes, limits: WireLimits = WireLimits()) -> str:
    with pytest.raises(WireError) as err:
        decode(data, limits)
    return err.value.reason


def test_rejects_truncated_and_garbage():
    data = encode(submap())
    assert reason(data[:5]) == "truncated"
    assert reason(data[:-10]) == "truncated"
    assert reason(b"XXXX" + data[4:]) == "bad_frame"
    assert reason(b"") == "truncated"
    assert reason(data[:9] + b"{not json" + data[18:]) in ("bad_header", "truncated")


def test_rejects_wrong_schema_and_kind():
    header, payload = unpack(encode(submap()))
    header["schema"] = 99
    assert reason(reframe(header, payload)) == "bad_version"
    header["schema"] = 1
    header["kind"] = "exec"
    assert reason(reframe(header, payload)) == "bad_header"
    header["kind"] = "submap"
    header["agent_id"] = True  # a bool is not an id
    assert reason(reframe(header, payload)) == "bad_header"


def test_rejects_bad_hash():
    data = bytearray(encode(submap()))
    data[-1] ^= 0xFF
    assert reason(bytes(data)) == "bad_hash"


def test_rejects_wrong_dtype_shape_nan_and_missing():
    assert reason(tampered_tensors(lambda t: t.__setitem__("gaussians.means", t["gaussians.means"].astype(np.float64)))) == "bad_dtype"
    assert reason(tampered_tensors(lambda t: t.__setitem__("gaussians.quats", t["gaussians.quats"][:, :3].copy()))) == "bad_shape"
    assert reason(tampered_tensors(lambda t: t.__setitem__("gaussians.means", t["gaussians.means"][:10].copy()))) == "bad_shape"

    def nan(t):
        t["gaussians.f_dc"][3, 1] = np.nan

    assert reason(tampered_tensors(nan)) == "non_finite"
    assert reason(tampered_tensors(lambda t: t.pop("keyframe_poses"))) == "missing_tensor"
    assert reason(tampered_tensors(lambda t: t.__setitem__("evil", np.zeros(3, np.float32)))) == "bad_payload"

    def shear(t):
        t["keyframe_poses"][0, 0, 1] = 0.5

    assert reason(tampered_tensors(shear)) == "bad_pose"


def test_rejects_huge_counts_before_allocating():
    limits = WireLimits(max_gaussians=10)
    assert reason(encode(submap(n=50)), limits) == "too_large"
    assert reason(encode(submap(n=50)), WireLimits(max_message_bytes=1000)) == "too_large"
    # A safetensors header claiming a gigantic tensor that the payload does not hold.
    header, payload = unpack(encode(submap()))
    (n,) = struct.unpack_from("<Q", payload, 0)
    st = json.loads(payload[8 : 8 + n])
    st["gaussians.means"]["shape"] = [2**40, 3]
    h = json.dumps(st).encode()
    assert reason(reframe(header, struct.pack("<Q", len(h)) + h + payload[8 + n :])) in ("bad_payload", "bad_shape")


def test_rejects_oversized_or_inconsistent_images():
    header, payload = unpack(encode(submap("cd")))
    header["meta"]["intrinsics"]["width"] = 40000
    header["meta"]["intrinsics"]["height"] = 40000
    assert reason(reframe(header, payload)) == "too_large"

    def wrong_png(t):
        ok, buf = cv2.imencode(".png", np.zeros((10, 10), np.uint8))
        t["depth_png"] = buf.ravel()

    header, payload = unpack(encode(submap("cd")))
    from safetensors.numpy import load

    tensors = dict(load(payload))
    wrong_png(tensors)
    assert reason(reframe(header, st_save(tensors))) == "bad_image"
    assert reason(tampered_tensors(lambda t: t.__setitem__("depth_png", np.zeros(40, np.uint8)))) == "bad_payload"  # rd with a png


def test_random_corruptions_never_crash():
    rng = np.random.default_rng(0)
    good = encode(submap("pcd", n=20))
    for _ in range(300):
        data = bytearray(good)
        for _ in range(rng.integers(1, 6)):
            data[rng.integers(0, len(data))] = rng.integers(0, 256)
        try:
            decode(bytes(data))
        except WireError:
            pass
