"""Wire format: a small versioned JSON header plus a safetensors payload. No pickle, no eval.

    b"COKO" | u8 frame version | u32 LE header length | header JSON (utf-8) | safetensors payload

One import point for the format, whose parts live in one module per job:

- `cokoslam.transport.frame`: the frame and header (`pack_frame`, `parse_header`, `split_sizes`,
  `content_hash`: sha256 over the canonical meta JSON and the payload);
- `cokoslam.transport.signing`: optional HMAC signatures (`frame_signature`, `resolve_secret`).
  A receiver with a secret checks the signature right after the header JSON is parsed, before any
  other field is interpreted or the payload is touched, and rejects with `unsigned` or
  `bad_signature`; a receiver without a secret ignores the field;
- `cokoslam.transport.encoding`: `encode` (messages to bytes);
- `cokoslam.transport.decoding`: `decode`, which treats its input as hostile (sizes checked against
  `WireLimits` before anything is allocated, the safetensors header checked by hand before the
  library reads the tensors, every tensor's dtype, shape, count and finiteness validated);
- `cokoslam.transport.limits`: `WireError` (every rejection, with a short `reason`) and `WireLimits`;
- `cokoslam.transport.gaussian_codec`: the quantized Gaussian block of `encode(..., gaussian_codec="quantized")`
  (config `transport.gaussian_codec`), flagged in the submap's meta and decoded under the same rules.
"""

from __future__ import annotations

from cokoslam.transport.decoding import decode
from cokoslam.transport.encoding import GAUSSIAN_CODECS, PRECISIONS, encode
from cokoslam.transport.frame import FRAME_VERSION, KINDS, MAGIC, content_hash, pack_frame, parse_header, sign_frame, split_sizes
from cokoslam.transport.limits import WireError, WireLimits
from cokoslam.transport.signing import MIN_SECRET_BYTES, SECRET_ENV, SIGNATURE_FIELD, frame_signature, read_secret_file, resolve_secret

__all__ = [
    "FRAME_VERSION", "GAUSSIAN_CODECS", "KINDS", "MAGIC", "MIN_SECRET_BYTES", "PRECISIONS", "SECRET_ENV", "SIGNATURE_FIELD",
    "WireError", "WireLimits", "content_hash", "decode", "encode", "frame_signature", "pack_frame",
    "parse_header", "read_secret_file", "resolve_secret", "sign_frame", "split_sizes",
]
