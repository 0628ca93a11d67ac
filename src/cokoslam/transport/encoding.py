"""Encoding messages: numpy arrays into a safetensors payload, the rest into the header's `meta`.
No pickle, no torch.save. Submaps are encoded once by the agent; those bytes are signed, stored in
the run folder, sent and re-sent unchanged (`cokoslam.agent.run.SubmapWriter`)."""

from __future__ import annotations

import numpy as np
from safetensors.numpy import save as st_save

from cokoslam.transport.frame import pack_frame
from cokoslam.transport.gaussian_codec import WIRE_TENSOR, encode_gaussians
from cokoslam.transport.messages import (
    GAUSSIAN_FIELDS,
    AckMessage,
    DoneMessage,
    HeartbeatMessage,
    Message,
    PoseCorrectionMessage,
    SubmapMessage,
)

PRECISIONS = ("fp32", "fp16")
GAUSSIAN_CODECS = ("float", "quantized")  # float: five float tensors at `precision`; quantized: one U8 tensor (gaussian_codec.py)


def _float(a: np.ndarray, precision: str) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float16 if precision == "fp16" else np.float32)


def _payload_and_meta(msg: Message, precision: str, gaussian_codec: str = "float") -> tuple[dict[str, np.ndarray], dict]:
    if isinstance(msg, SubmapMessage):
        if gaussian_codec == "quantized":
            tensors = {WIRE_TENSOR: np.frombuffer(encode_gaussians(msg.gaussians), dtype=np.uint8).copy()}
        else:
            tensors = {f"gaussians.{k}": _float(msg.gaussians[k], precision) for k in GAUSSIAN_FIELDS}
        tensors["keyframe_ids"] = np.ascontiguousarray(msg.keyframe_ids, dtype=np.int64)
        tensors["keyframe_poses"] = np.ascontiguousarray(msg.keyframe_poses, dtype=np.float64)
        tensors["keyframe_features"] = _float(msg.keyframe_features, precision)
        if msg.depth_png is not None:
            tensors["depth_png"] = np.frombuffer(msg.depth_png, dtype=np.uint8).copy()
        if msg.point_cloud is not None:
            tensors["point_cloud"] = _float(msg.point_cloud, precision)
        meta = {"mode": msg.mode, "intrinsics": msg.intrinsics.to_dict(), "depth_scale": float(msg.depth_scale), "precision": precision}
        if gaussian_codec == "quantized":  # absent for float: those messages stay byte for byte as before
            meta["gaussian_codec"] = gaussian_codec
        return tensors, meta
    if isinstance(msg, PoseCorrectionMessage):
        tensors = {
            "submap_ids": np.ascontiguousarray(msg.submap_ids, dtype=np.int64),
            "poses": np.ascontiguousarray(msg.poses, dtype=np.float64),
        }
        return tensors, {"merged": bool(msg.merged), "version": int(msg.version)}
    if isinstance(msg, DoneMessage):
        return {}, {"n_submaps": int(msg.n_submaps), "frames": int(msg.frames)}
    if isinstance(msg, AckMessage):
        return {}, {"acked_hash": msg.content_hash}
    if isinstance(msg, HeartbeatMessage):
        return {}, {"sequence": int(msg.sequence), "status": str(msg.status), "poses_version": int(msg.poses_version)}
    raise TypeError(f"not a message: {type(msg).__name__}")



def encode(msg: Message, precision: str = "fp32", secret: bytes | None = None, *, gaussian_codec: str = "float") -> bytes:
    """Serialise a message. `precision` ("fp32" | "fp16") applies to Gaussians, features and clouds;
    with `secret`, the header carries an HMAC signature. `gaussian_codec="quantized"` sends a
    submap's Gaussians through `cokoslam.transport.gaussian_codec` (about 12 B a Gaussian instead of
    56 at fp32, in Morton order) and flags it in the header's meta."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be fp32 or fp16, got {precision!r}")
    if gaussian_codec not in GAUSSIAN_CODECS:
        raise ValueError(f"gaussian_codec must be float or quantized, got {gaussian_codec!r}")
    tensors, meta = _payload_and_meta(msg, precision, gaussian_codec)
    payload = st_save(tensors) if tensors else b""
    return pack_frame(msg.kind, msg.run_id, msg.agent_id, getattr(msg, "submap_id", -1), meta, payload, secret)
